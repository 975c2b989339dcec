"""The decision rules under analysis.reach, each against its definition computed by brute force
(issue 26: the mutation run's survivors in reach.py's rounding_delta, margins, certified and the
witness search). prove's verdicts are only as sound as these:

* rounding_delta is the largest E_k + E_j over two different sub-policies (E_k alone with one);
* margins: m_k = z_k - max_{j != k} z_j, ties included (both tied leaders get 0), inf with one;
* certified: every gap z_k - z_j strictly exceeds E_k + E_j (a gap equal to its bound is not);
* try_witness returns the physical row of largest margin that certifies (never a non-physical
  one, never one of margin <= 0), and the best margin among physical rows; none physical gives
  (None, -inf).
"""

from __future__ import annotations

import numpy as np
import pytest

from hcexport.analysis import domain as dm
from hcexport.analysis import reach
from hcexport.formats import checkpoint
from hcexport.reference import GateForward, gate_error_over_box
from hcexport.sim import contract

from conftest import REPO
from factories import boundary_observations, random_checkpoint

CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"


@pytest.fixture(scope="module")
def cartpole():
    return checkpoint.to_policy(checkpoint.load(CARTPOLE))


@pytest.fixture(scope="module")
def domain(cartpole):
    return dm.training_domain(cartpole, contract.circles(cartpole.env))


def test_rounding_delta_is_the_largest_sum_of_two_different_bounds(cartpole, domain):
    e = gate_error_over_box(cartpole, domain.low, domain.high)
    brute = max(e[k] + e[j] for k in range(len(e)) for j in range(len(e)) if j != k)
    assert reach.rounding_delta(cartpole, domain) == brute
    assert brute > 2 * np.min(e)  # the bounds differ, so the pair matters


def test_rounding_delta_of_a_single_sub_policy_is_its_bound(tmp_path):
    p = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "one.pt", obs_dim=5, act_dim=1,
                                                               num_subpolicies=1, gate_hidden=(8,), seed=2)))
    d = dm.Domain(low=np.full(5, -1.0), high=np.full(5, 1.0), circles=(), source="test")
    e = gate_error_over_box(p, d.low, d.high)
    assert e.shape == (1,) and reach.rounding_delta(p, d) == float(e[0]) > 0


def test_margins_are_each_logit_against_the_best_other_ties_included():
    rng = np.random.default_rng(0)
    z = rng.standard_normal((200, 5)).round(1)  # rounded: many ties
    z[0] = [1.0, 1.0, 0.0, -1.0, 0.5]  # two tied leaders
    z[1] = [2.0, 2.0, 2.0, 2.0, 2.0]
    brute = np.array([[row[k] - max(row[j] for j in range(5) if j != k) for k in range(5)] for row in z])
    assert np.array_equal(reach.margins(z), brute)
    assert list(reach.margins(z)[0]) == [0.0, 0.0, -1.0, -2.0, -0.5] and not reach.margins(z)[1].any()
    assert np.array_equal(reach.margins(np.array([[3.0], [-1.0]])), np.full((2, 1), np.inf))


def test_certified_needs_every_gap_strictly_above_its_bound(cartpole, monkeypatch):
    logits = np.array([[3.0, 1.0, 0.0],   # gaps 2, 3 against needs 2, 2: not strictly above for j = 1
                       [3.0, 0.9, 0.0],   # gaps 2.1, 3: certified
                       [3.0, 3.5, 0.0],   # j = 1 leads
                       [0.0, 2.5, 1.0]])
    bound = np.array([[1.0, 1.0, 1.0]] * 4)
    fake = GateForward(logits=logits, error_bound=bound)
    monkeypatch.setattr(reach, "gate_forward", lambda policy, x: fake)
    x = np.zeros((4, cartpole.obs_dim), np.float32)
    assert list(reach.certified(cartpole, x, 0)) == [False, True, False, False]
    assert list(reach.certified(cartpole, x, 1)) == [False, False, False, False]  # 0.5 > 2 fails at row 2
    bound[3] = [0.1, 0.1, 0.1]
    assert list(reach.certified(cartpole, x, 1)) == [False, False, False, True]


def test_certified_agrees_with_its_definition_on_real_observations(cartpole, domain):
    from hcexport.reference import gate_forward

    x = np.concatenate([domain.sample(2000, np.random.default_rng(1)),
                        boundary_observations(cartpole, 200, seed=1)]).astype(np.float32)  # ties within rounding
    g = gate_forward(cartpole, x)
    for k in range(cartpole.num_subpolicies):
        brute = np.array([all(g.logits[i, k] - g.logits[i, j] > g.error_bound[i, k] + g.error_bound[i, j]
                              for j in range(cartpole.num_subpolicies) if j != k) for i in range(len(x))])
        assert np.array_equal(reach.certified(cartpole, x, k), brute), k
    assert 0 < sum(reach.certified(cartpole, x, k).sum() for k in range(8)) < len(x)


def test_try_witness_takes_the_best_certified_physical_row_only(cartpole, domain):
    search = reach._Search(cartpole, domain, reach.rounding_delta(cartpole, domain))
    x = domain.sample(4000, np.random.default_rng(2)).astype(np.float32)
    k = int(np.bincount(reach.margins(search.gate.forward(x.astype(np.float64))).argmax(1)).argmax())
    m = search.margin(x, k)
    ok = reach.certified(cartpole, x, k) & (m > 0)
    order = np.argsort(-m)
    best_certified = order[np.flatnonzero(ok[order])[0]]
    w, best = search.try_witness(x, k)
    assert np.array_equal(w, x[best_certified]) and best == float(m.max())
    # a non-physical copy of a better row is never the witness
    c = next(circle for circle in domain.circles)
    fake = x[order[:1]].copy()
    fake[0, c.cos] *= 1.5
    assert not domain.physical32(fake).any()
    w2, best2 = search.try_witness(np.concatenate([fake, x]), k)
    assert np.array_equal(w2, w) and best2 == best
    # only rows of positive margin count: the rows where k loses give none
    losing = x[m <= 0]
    w3, best3 = search.try_witness(losing, k)
    assert w3 is None and best3 == float(m[m <= 0].max()) <= 0
    w4, best4 = search.try_witness(fake, k)
    assert w4 is None and best4 == -np.inf


# -- decide: what it reports, and how it spends its time ------------------------------------------

@pytest.fixture(scope="module")
def proof(cartpole, domain):
    calls = []
    return reach.decide(cartpole, domain, time_limit=120.0, samples=20_000, progress=calls.append), calls


def test_decide_reports_each_verdict_with_its_method_witness_margins_and_time(cartpole, domain, proof):
    r, calls = proof
    assert [v.k for v in r.verdicts] == list(range(8)) and sorted(calls, key=lambda v: v.k) == list(r.verdicts)
    x = domain.sample(20_000, np.random.default_rng(0))
    assert r.samples == len(x) and r.delta == reach.rounding_delta(cartpole, domain)
    m_all = reach.margins(reach._Search(cartpole, domain, r.delta).gate.forward(x.astype(np.float64)))
    search = reach._Search(cartpole, domain, r.delta)
    assert 0 <= sum(v.seconds for v in r.verdicts) <= r.seconds
    for v in r.verdicts:
        assert v.seconds >= 0 and v.best_margin >= float(m_all[:, v.k].max()), v
        if v.verdict == "reachable":
            assert v.method in ("sampling", "ascent") and reach.certified(cartpole, v.witness[None], v.k)[0]
            assert domain.physical32(v.witness[None])[0]
            assert v.witness_margin == float(search.margin(v.witness[None], v.k)[0])
            assert v.witness_margin <= v.best_margin * (1 + 1e-12)  # one row against a batch's matmul
            if v.method == "sampling":
                assert v.best_margin == float(m_all[:, v.k].max())
        else:
            assert v.verdict == "unreachable" and v.method == "branch-and-bound" and v.witness is None, v
            assert v.witness_margin is None and v.upper_bound < -r.delta and v.regions >= 1
    assert r.count("unreachable") == 1 and r.count("reachable") == 7
    assert np.array_equal(r.witnesses(), np.array([v.witness for v in r.verdicts if v.verdict == "reachable"]))
    other = reach.decide(cartpole, domain, time_limit=120.0, samples=20_000, seed=1, subpolicies=(6, 2))
    assert [v.k for v in other.verdicts] == [2, 6] and other.samples == len(domain.sample(20_000,
                                                                                         np.random.default_rng(1)))
    for bad in ((8,), (-1,)):
        with pytest.raises(ValueError, match=rf"sub-policies \[{bad[0]}\] outside 0 \.\. 7"):
            reach.decide(cartpole, domain, time_limit=1.0, subpolicies=bad)


def test_the_time_is_shared_and_a_search_out_of_time_goes_to_the_milp(cartpole, domain, monkeypatch):
    """With branch and bound stubbed out of time: each undecided sub-policy gets an equal share of
    what is left (all of it to the search up to LOW_DIMENSIONS parameters, half above, the MILP up
    to the whole share), the MILP's verdict is the verdict, and without the fallback it is unknown."""
    import time

    seen = []
    real_milp = reach._Search.by_milp

    def out_of_time(self, k, deadline, tie, best):
        seen.append(("bnb", k, time.monotonic(), deadline))
        return "unknown", None, None, best, 0

    def milp(self, k, deadline, best):
        seen.append(("milp", k, time.monotonic(), deadline))
        if k != 3:  # 6 is too hard for the solver in a test's time: it answers unknown, as out of time
            return "unknown", None, best
        return real_milp(self, k, time.monotonic() + 60.0, best)

    monkeypatch.setattr(reach._Search, "branch_and_bound", out_of_time)
    monkeypatch.setattr(reach._Search, "by_milp", milp)
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[3], b[3] = w[4], b[4] - 0.25  # dominated by 4 everywhere: the MILP proves it unreachable
    import dataclasses

    from hcexport.policy import DenseLayer

    planted = dataclasses.replace(cartpole, gate=(*cartpole.gate[:-1], DenseLayer(w, b)))
    t0 = time.monotonic()
    r = reach.decide(planted, domain, time_limit=90.0, samples=5_000, subpolicies=(3, 6))
    assert [(v.k, v.verdict, v.method) for v in r.verdicts] == [(3, "unreachable", "milp"), (6, "unknown", "time limit")]
    (b3, k3, t3, d3), (m3, _, tm3, dm3), (b6, _, t6, d6), (m6, _, tm6, dm6) = seen
    assert (b3, k3, m3, b6, m6) == ("bnb", 3, "milp", "bnb", "milp")
    left = 90.0 - (t3 - t0)
    assert d3 - t3 == pytest.approx(left / 2, rel=0.02) and dm3 - t3 == pytest.approx(left / 2, rel=0.02)
    assert d6 == pytest.approx(t0 + 90.0, abs=0.5) and dm6 == pytest.approx(t0 + 90.0, abs=0.5)
    seen.clear()
    monkeypatch.setattr(reach, "LOW_DIMENSIONS", domain.n_params - 1)  # above it: half to the search
    t0 = time.monotonic()
    reach.decide(planted, domain, time_limit=90.0, samples=5_000, subpolicies=(6,))
    (_, _, t, d), (_, _, _, dm) = seen
    assert d - t == pytest.approx((90.0 - (t - t0)) / 2, rel=0.02) and dm - t == pytest.approx(90.0 - (t - t0), rel=0.02)
    r = reach.decide(planted, domain, time_limit=90.0, samples=5_000, subpolicies=(3,), milp_fallback=False)
    assert (r.verdicts[0].verdict, r.verdicts[0].method) == ("unknown", "time limit")


# -- the edges the first mutation run found unread ------------------------------------------------

def test_two_sub_policies_have_a_pair_and_margins(tmp_path):
    p = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "two.pt", obs_dim=5, act_dim=1,
                                                               num_subpolicies=2, gate_hidden=(8,), seed=3)))
    d = dm.Domain(low=np.full(5, -1.0), high=np.full(5, 1.0), circles=(), source="test")
    e = gate_error_over_box(p, d.low, d.high)
    assert reach.rounding_delta(p, d) == float(e[0] + e[1])
    z = np.array([[1.0, 0.25], [-2.0, 3.0]])
    assert np.array_equal(reach.margins(z), np.array([[0.75, -0.75], [-5.0, 5.0]]))


def test_try_witness_casts_to_float32_and_takes_the_first_row_that_certifies(cartpole, domain, monkeypatch):
    search = reach._Search(cartpole, domain, reach.rounding_delta(cartpole, domain))
    x = domain.sample(2000, np.random.default_rng(4))
    k = int(np.bincount(reach.margins(search.gate.forward(x.astype(np.float32).astype(np.float64))).argmax(1)).argmax())
    w, _ = search.try_witness(x, k)  # float64 rows: the witness is the float32 row that certified
    assert w.dtype == np.float32 and reach.certified(cartpole, w[None], k)[0]
    assert any(np.array_equal(w, row) for row in x.astype(np.float32))
    m = search.margin(x.astype(np.float32), k)
    order = np.argsort(-m)
    calls = []

    def second_only(policy, rows, kk):  # only the second best row certifies
        calls.append(len(rows))
        ok = np.zeros(len(rows), bool)
        ok[1] = True
        return ok

    monkeypatch.setattr(reach, "certified", second_only)
    w2, _ = search.try_witness(x, k)
    assert np.array_equal(w2, x.astype(np.float32)[order[1]]) and calls == [min(64, int((m > 0).sum()))]


def test_a_witness_of_small_margin_is_still_found(cartpole, domain):
    """All logits scaled down 1000 times: margins well below 1, still certified."""
    import dataclasses

    from hcexport.policy import DenseLayer

    last = cartpole.gate[-1]
    small = dataclasses.replace(cartpole, gate=(*cartpole.gate[:-1], DenseLayer((last.weight * np.float32(1e-3)),
                                                                                 (last.bias * np.float32(1e-3)))))
    search = reach._Search(small, domain, reach.rounding_delta(small, domain))
    x = domain.sample(2000, np.random.default_rng(5)).astype(np.float32)
    m = reach.margins(search.gate.forward(x.astype(np.float64)))
    k = int(np.bincount(m.argmax(1)).argmax())
    assert 0 < m[:, k].max() < 1
    w, best = search.try_witness(x, k)
    assert w is not None and reach.certified(small, w[None], k)[0] and best == float(m[:, k].max())


def test_branch_and_bound_with_a_tie_in_hand_still_finds_the_corner_witness(cartpole, domain):
    """The corner sub-policy of test_prove, searched with a tie point already known: the search must
    not stop at boundary-only while a region's bound is above delta (its heap is a max-heap of
    bounds), and it returns the certified witness in the corner."""
    import time

    from test_prove import corner_policy

    planted, (row, bias) = corner_policy(cartpole)
    search = reach._Search(planted, domain, reach.rounding_delta(planted, domain))
    verdict, w, ub, best, regions = search.branch_and_bound(6, time.monotonic() + 120.0,
                                                            np.zeros(cartpole.obs_dim, np.float32), -np.inf)
    assert verdict == "reachable" and reach.certified(planted, w[None], 6)[0] and regions > 1
    assert float(row @ w.astype(np.float64) + bias) > 0 and ub is None
    assert best >= float(search.margin(w[None], 6)[0]) * (1 - 1e-12)  # one row against a batch's matmul


def test_an_unreachable_verdict_reports_a_sound_bound(cartpole, domain, proof):
    """Sub-policy 6 of the bundled cartpole, decided by branch and bound: its reported upper bound
    is below -delta and above every margin seen in a million physical points."""
    r, _ = proof
    v = r.verdicts[6]
    assert v.verdict == "unreachable" and v.regions > 1
    x = domain.sample(1_000_000, np.random.default_rng(6))
    seen = float(reach.margins(reach._Search(cartpole, domain, r.delta).gate.forward(x))[:, 6].max())
    assert seen <= v.upper_bound < -r.delta and np.isfinite(v.upper_bound)


def test_a_bound_proven_at_the_root_is_reported_and_sound(cartpole, domain):
    """Sub-policy 3 made 4's minus 1.5 delta: unreachable at the root already (the margin against 4
    is exact there); the bound reported is that root bound, -1.5 delta, not -inf or a child's."""
    import time

    from test_trust_mutants import shadow

    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, 1.5 * delta)
    search = reach._Search(planted, domain, reach.rounding_delta(planted, domain))
    verdict, _, ub, _, regions = search.branch_and_bound(3, time.monotonic() + 60.0, None, -np.inf)
    b = planted.gate[-1].bias
    assert (verdict, regions) == ("unreachable", 1)
    assert float(b[3]) - float(b[4]) <= ub < -search.delta  # at least the exact margin where 4 leads
