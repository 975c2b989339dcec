"""hcexport prove: reachability verdicts, their planted faults, and checks that do not trust them.

Each verdict kind is planted and must be found:
  * a sub-policy dominated everywhere by the last layer  -> unreachable
  * a sub-policy that wins only in a corner sampling misses -> reachable, found by branch and bound
  * two identical logit rows                           -> boundary-only
  * a time limit too short                             -> unknown, never unreachable
and the bundled cartpole's proof is checked against a million random physical observations.
Issue 31: the outer polygons hold the whole band of the on-circle tolerance (planted: the circle's
polygon alone misses it); the widening margin is bracketed on a planted gate whose sub-policy 6
turns reachable at a known box scale, never counts an "unknown" scale as holding, and its witness
is held to every backend; --box episodes:5 agrees with a brute-force sample of its box; a union
is the smallest box holding its parts; a tree gate's margins are exact.
"""

import dataclasses

import numpy as np
import pytest

from hcexport.analysis import bounds, milp, radii, reach, tree_reach
from hcexport.analysis import domain as dm
from hcexport.backends import NumpyPolicy
from hcexport.commands.prove.run import check_witnesses
from hcexport.errors import VerificationFailed
from hcexport.policy import DenseLayer
from hcexport.sim import contract
from hcexport.targets.c.build import CPolicy
from hcexport.trusted import from_policy, open_source, write_c

from conftest import REPO

CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"


@pytest.fixture(scope="module")
def cartpole():
    return open_source(CARTPOLE).policy


@pytest.fixture(scope="module")
def domain(cartpole):
    return dm.training_domain(cartpole, contract.circles(cartpole.env))


@pytest.fixture(scope="module")
def proof(cartpole, domain):
    return reach.decide(cartpole, domain, time_limit=120.0)


def with_last_layer(policy, weight, bias):
    gate = policy.gate[:-1] + (DenseLayer(np.asarray(weight, np.float32), np.asarray(bias, np.float32)),)
    return dataclasses.replace(policy, gate=gate)


def test_circles_are_found_by_experiment():
    assert contract.circles("cartpole_swingup") == ((1, 2),)
    assert contract.circles("walker_walk") == tuple((2 * i, 2 * i + 1) for i in range(7))
    assert contract.circles("cheetah_run") == ()  # cheetah observes raw joint angles


def test_bundled_cartpole_all_decided(proof):
    verdicts = [v.verdict for v in proof.verdicts]
    assert "unknown" not in verdicts
    assert verdicts == ["reachable"] * 6 + ["unreachable", "reachable"]
    assert -proof.delta > proof.verdicts[6].upper_bound > -proof.delta - 10  # the bound reached, not the threshold
    for v in proof.verdicts:
        if v.verdict == "reachable":
            assert v.witness.dtype == np.float32 and v.witness_margin > proof.delta
            assert abs(float(v.witness[1]) ** 2 + float(v.witness[2]) ** 2 - 1) <= dm.ON_CIRCLE


def test_visited_subpolicies_are_proven_reachable(cartpole, proof):
    from hcexport.sim.rollout import rollout, single

    ep = rollout(cartpole.env, 0, single(NumpyPolicy(cartpole)), cartpole.observation_keys)
    visited = set(np.unique(ep.k).tolist())
    assert len(visited) >= 4
    assert all(proof.verdicts[k].verdict == "reachable" for k in visited)


def test_witnesses_choose_their_subpolicy_on_every_float32_backend(cartpole, proof, tmp_path):
    w = proof.witnesses()
    ks = [v.k for v in proof.verdicts if v.verdict == "reachable"]
    c = CPolicy.build(write_c(from_policy(cartpole), tmp_path), "hc_policy", 5, 1, 8, tmp_path / "b")
    assert c.act(w)[1].tolist() == ks
    logits32 = NumpyPolicy(cartpole).logits(w).astype(np.float32)
    assert np.argmax(logits32, axis=1).tolist() == ks


def test_a_million_physical_observations_never_choose_an_unreachable_one(cartpole, domain, proof, tmp_path):
    """The proof checked independently: a million random physical observations, through the
    float64 reference and the compiled C, never choose a sub-policy proven unreachable."""
    dead = [v.k for v in proof.verdicts if v.verdict == "unreachable"]
    assert dead == [6]
    x = domain.sample(1_100_000, np.random.default_rng(7))[:1_000_000]
    assert len(x) == 1_000_000 and domain.physical32(x).all()
    ref_k = np.argmax(bounds.Gate.of(cartpole).forward(x.astype(np.float64)), axis=1)
    c = CPolicy.build(write_c(from_policy(cartpole), tmp_path), "hc_policy", 5, 1, 8, tmp_path / "b")
    c_k = c.act(x)[1]
    for k in dead:
        assert not (ref_k == k).any() and not (c_k == k).any()


def test_the_circle_matters(cartpole):
    """Over the box alone (cos and sin independent), sub-policy 6 has a witness, and it is not
    physical: the study's MILP found the same."""
    box = dm.Domain(cartpole.ranges.min, cartpole.ranges.max, (), "box")
    v = reach.decide(cartpole, box, time_limit=60.0).verdicts[6]
    assert v.verdict == "reachable"
    assert float(v.witness[1]) ** 2 + float(v.witness[2]) ** 2 < 0.9


def test_planted_dominated_subpolicy_is_unreachable(cartpole, domain):
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[3], b[3] = w[4], b[4] - 0.25  # sub-policy 3 is sub-policy 4 minus 0.25, everywhere
    planted = with_last_layer(cartpole, w, b)
    r = reach.decide(planted, domain, time_limit=60.0)
    assert r.verdicts[3].verdict == "unreachable"
    x = domain.sample(200_000, np.random.default_rng(3))
    assert not (np.argmax(NumpyPolicy(planted).logits(x), axis=1) == 3).any()
    # control: the same search on the unplanted gate finds 3 reachable
    assert reach.decide(cartpole, domain, time_limit=60.0).verdicts[3].verdict == "reachable"


def corner_policy(policy, eps=1e-3, lift=60.0):
    """Sub-policy 6 (unreachable in the bundled gate) gets +lift * v, with v > 0 only where
    (x0 - hi0)/w0 + (x4 - hi4)/w4 > -eps: a corner of about eps^2 / 2 of the box."""
    lo, hi = policy.ranges.min.astype(np.float64), policy.ranges.max.astype(np.float64)
    width = hi - lo
    g0, g1, g2 = policy.gate
    row = np.zeros(5)
    row[0], row[4] = 1 / width[0] / eps, 1 / width[4] / eps
    bias = 1.0 - (hi[0] / width[0] + hi[4] / width[4]) / eps
    w0 = np.vstack([g0.weight, row[None].astype(np.float32)])
    b0 = np.append(g0.bias, np.float32(bias))
    w1 = np.zeros((g1.out_dim + 1, g1.in_dim + 1), np.float32)
    w1[:-1, :-1] = g1.weight
    w1[-1, -1] = 1.0
    b1 = np.append(g1.bias, np.float32(0.0))
    w2 = np.hstack([g2.weight, np.zeros((g2.out_dim, 1), np.float32)])
    w2[6, -1] = lift
    gate = (DenseLayer(w0.astype(np.float32), b0.astype(np.float32)), DenseLayer(w1, b1.astype(np.float32)),
            DenseLayer(w2.astype(np.float32), g2.bias))
    return dataclasses.replace(policy, gate=gate), (row, bias)


def test_planted_corner_subpolicy_is_found_by_branch_and_bound(cartpole, domain):
    planted, (row, bias) = corner_policy(cartpole)
    x = domain.sample(100_000, np.random.default_rng(0))
    assert not (np.argmax(NumpyPolicy(planted).logits(x), axis=1) == 6).any()  # sampling misses it
    v = reach.decide(planted, domain, time_limit=120.0).verdicts[6]
    assert v.verdict == "reachable" and v.method == "branch-and-bound"
    assert float(row @ v.witness.astype(np.float64) + bias) > 0  # in the corner
    assert np.argmax(NumpyPolicy(planted).logits(v.witness[None]), axis=1)[0] == 6


def test_identical_rows_are_boundary_only(cartpole, domain):
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[7], b[7] = w[0], b[0]
    r = reach.decide(with_last_layer(cartpole, w, b), domain, time_limit=60.0)
    assert r.verdicts[7].verdict == "boundary-only" and r.verdicts[0].verdict == "boundary-only"
    assert r.verdicts[7].upper_bound <= r.delta
    assert not len(r.witnesses()) or 7 not in [v.k for v in r.verdicts if v.verdict == "reachable"]


def test_time_limit_gives_unknown_never_unreachable(cartpole, domain):
    planted, _ = corner_policy(cartpole)
    r = reach.decide(planted, domain, time_limit=1e-3, milp_fallback=False)
    assert r.verdicts[6].verdict == "unknown"


def test_crown_bounds_hold_on_random_boxes(cartpole):
    g = bounds.Gate.of(cartpole)
    rng = np.random.default_rng(5)
    lo, hi = cartpole.ranges.min.astype(np.float64), cartpole.ranges.max.astype(np.float64)
    centre = rng.uniform(lo, hi, size=(64, 5))
    half = rng.uniform(0, 0.5, size=(64, 5)) * (hi - lo) * rng.choice([0.01, 0.1, 1.0], size=(64, 1))
    region = dm.boxes(centre - half, centre + half)
    ph = bounds.phases(g, region)
    spec = np.broadcast_to(bounds.margin_specs(8, 2), (64, 7, 8))
    ub, _ = bounds.spec_upper(g, ph, region, spec)
    for r in range(64):
        x = rng.uniform(region.low[r], region.high[r], size=(3000, 5))
        z = g.forward(x)
        m = z[:, 2:3] - np.delete(z, 2, axis=1)
        assert (m.max(0) <= ub[r]).all()
        y0 = x @ g.weights[0].T + g.biases[0]
        y1 = np.maximum(y0, 0) @ g.weights[1].T + g.biases[1]
        for y, lo_i, hi_i in zip((y0, y1), ph.lower, ph.upper):
            assert (y >= lo_i[r]).all() and (y <= hi_i[r]).all()


def test_the_gate_pass_in_row_blocks_is_the_one_pass_to_float64_rounding(cartpole, monkeypatch):
    """Gate.forward runs FORWARD_ROWS rows at a time; the logits are those of one pass over all
    rows, a partial last block included, to float64 rounding (OpenBLAS's summation order
    depends on a block's row count: a 7-row block differs in the last bits). Planted, through
    the same check: a blocking that drops the tail, and one logit off by 1e-9 relative."""
    x = np.random.default_rng(11).standard_normal((10_007, 5)) * 3
    g = bounds.Gate.of(cartpole)
    monkeypatch.setattr(bounds, "FORWARD_ROWS", 10**9)
    whole = g.forward(x)

    def same_logits(got: np.ndarray) -> bool:
        return got.shape == whole.shape and float(np.abs(got - whole).max()) <= 1e-12 * (1.0 + np.abs(whole).max())

    monkeypatch.setattr(bounds, "FORWARD_ROWS", 1000)
    assert same_logits(g.forward(x))
    assert not same_logits(np.concatenate([g.forward(x[i:i + 1000]) for i in range(0, 10_000, 1000)]))
    off = whole.copy()
    off[10_003, 4] *= 1 + 1e-9
    assert not same_logits(off)


def test_a_wrong_bound_is_caught():
    """Control for the test above: a relaxation with the upper ReLU line dropped (relu <= 0) is
    not sound, and the sampled check sees it."""
    policy = open_source(CARTPOLE).policy
    g = bounds.Gate.of(policy)
    lo, hi = policy.ranges.min.astype(np.float64), policy.ranges.max.astype(np.float64)
    region = dm.boxes(lo[None], hi[None])
    ph = bounds.phases(g, region)
    broken = bounds.Phases(ph.lower, tuple(np.minimum(u, 0.0) for u in ph.upper))
    ub, _ = bounds.spec_upper(g, broken, region, bounds.margin_specs(8, 4)[None])
    x = np.random.default_rng(0).uniform(lo, hi, size=(20000, 5))
    z = g.forward(x)
    assert ((z[:, 4:5] - np.delete(z, 4, axis=1)).max(0) > ub[0]).any()


def test_arc_polygons_hold_their_arc():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.uniform(-np.pi, np.pi)
        b = a + rng.uniform(1e-6, 2 * np.pi)
        box = tuple(sorted(rng.uniform(-1.2, 1.2, 2))) + tuple(sorted(rng.uniform(-1.2, 1.2, 2)))
        poly = dm.arc_polygon(a, b, box)
        t = np.linspace(a, b, 2000)
        pts = np.c_[np.cos(t), np.sin(t)]
        pts = pts[(pts[:, 0] >= box[0]) & (pts[:, 0] <= box[1]) & (pts[:, 1] >= box[2]) & (pts[:, 1] <= box[3])]
        if not len(pts):
            continue
        assert len(poly) >= 3
        centre = poly.mean(0)
        order = np.argsort(np.arctan2(*(poly - centre).T[::-1]))
        v = poly[order]
        for p, q in zip(v, np.roll(v, -1, axis=0)):
            cross = (q[0] - p[0]) * (pts[:, 1] - p[1]) - (q[1] - p[1]) * (pts[:, 0] - p[0])
            assert (cross >= -1e-12).all()


def test_milp_is_exact_and_decides(cartpole, domain):
    g = bounds.Gate.of(cartpole)
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[3], b[3] = w[4], b[4] - 0.25
    gd = bounds.Gate.of(with_last_layer(cartpole, w, b))
    x0 = domain.sample(10, np.random.default_rng(2))[0].astype(np.float64)
    region = dm.boxes((x0 - 0.01)[None], (x0 + 0.01)[None])
    # dominated everywhere: infeasible; sub-policy k0 at x0 itself: feasible, and the point found
    # really has the margin asked for
    assert milp.margin_at_least(milp.encode(gd, region), 3, -1e-3, 30).status == "infeasible"
    k0 = int(np.argmax(g.forward(x0[None])))
    enc = milp.encode(g, region)
    sol = milp.margin_at_least(enc, k0, 0.0, 30)
    assert sol.status == "feasible"
    z = g.forward(sol.x[enc.x][None])[0]
    assert all(z[k0] - z[j] >= -1e-6 for j in range(8))
    # a solver stopped by its limit is unknown, never infeasible
    whole, _ = dm.relax(domain, *domain.root())
    assert milp.margin_at_least(milp.encode(g, whole), 6, -0.0077, 0.2).status == "unknown"


def test_certified_radii_are_sound_and_below_the_attack(cartpole, domain):
    x = domain.sample(300, np.random.default_rng(4))[:60]
    width = cartpole.ranges.max.astype(np.float64) - cartpole.ranges.min.astype(np.float64)
    r = radii.certified_radii(cartpole, x, width)
    g = bounds.Gate.of(cartpole)
    rng = np.random.default_rng(0)
    for i in range(len(x)):
        noisy = x[i] + rng.uniform(-1, 1, size=(4000, 5)) * r.radius[i] * width
        corners = x[i] + np.sign(rng.uniform(-1, 1, size=(500, 5))) * r.radius[i] * width
        z = g.forward(np.concatenate([noisy, corners]))
        assert (np.argmax(z, axis=1) == r.k[i]).all()
        up = radii.attack_radius(g, x[i].astype(np.float64), int(r.k[i]), width)
        if up is not None:
            assert r.radius[i] <= up
    s = r.summary()
    assert s["observations"] == 60 and s["min"] == float(r.radius.min()) \
        and s["p50"] == float(np.percentile(r.radius, 50)) and s["above_1%"] == float(np.mean(r.radius > 1e-2))


def test_witness_check_catches_a_backend_that_chooses_otherwise(cartpole, proof, tmp_path):
    """A C build of the gate with sub-policies 1 and 5 swapped in the last layer: at their
    witnesses it chooses the other one, and the witness check fails."""
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[[1, 5]], b[[1, 5]] = w[[5, 1]], b[[5, 1]]
    bad = with_last_layer(cartpole, w, b)
    c = CPolicy.build(write_c(from_policy(bad), tmp_path), "hc_policy", 5, 1, 8, tmp_path / "b")
    checks = {"c": [int(k) for k in c.act(proof.witnesses())[1]]}
    with pytest.raises(VerificationFailed, match="backend c chose sub-policy 5 at the witness of sub-policy 1"):
        check_witnesses(proof, checks)
    good = CPolicy.build(write_c(from_policy(cartpole), tmp_path / "g"), "hc_policy", 5, 1, 8, tmp_path / "g" / "b")
    check_witnesses(proof, {"c": [int(k) for k in good.act(proof.witnesses())[1]]})


def test_prove_command_end_to_end(tmp_path, capsys):
    import json

    from hcexport.cli import main

    rc = main(["prove", str(CARTPOLE), "--episodes", "1", "--max-steps", "100", "--exact-sample", "1",
               "--json", str(tmp_path / "p.json"), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    r = json.loads((tmp_path / "p.json").read_text())
    assert r["counts"] == {"reachable": 7, "unreachable": 1, "boundary-only": 0, "unknown": 0}
    assert set(r["witness_backends"]) == {"torch", "onnx", "c"}
    assert all(ks == [0, 1, 2, 3, 4, 5, 7] for ks in r["witness_backends"].values())
    assert r["radii"]["observations"] == 100 and len(r["radii"]["exact_sample"]) == 1
    e = r["radii"]["exact_sample"][0]
    assert e["status"] != "exact" or e["certified"] <= e["exact"] + 1e-9
    assert "   6  unreachable   branch-and-bound" in out and "the proof rests on:" in out
    # issue 31: every verdict names its box and says how much wider it still holds; sub-policy 6 of
    # the bundled cartpole becomes reachable between 0 % and 5 % wider (the audit: at 5 %), with a
    # witness at the first scale it is reachable, run on every backend
    assert r["domain"]["name"] == "the training box" and r["domain"]["on_circle_tolerance"] == dm.ON_CIRCLE
    assert all(v["widening"]["kind"] == "monotone" for v in r["verdicts"] if v["verdict"] == "reachable")
    w = r["verdicts"][6]["widening"]
    assert w["kind"] == "bisected" and w["broken_by"] == "reachable" and w["bracketed"] and not w["undecided"]
    assert 0 <= w["holds_up_to"] < w["breaks_at"] <= 0.05 and w["breaks_at"] - w["holds_up_to"] <= w["resolution"] + 1e-12
    assert w["chosen_by"] == {"torch": 6, "onnx": 6, "c": 6}
    x = np.array([w["witness"]], np.float32)
    training = dm.training_domain(open_source(CARTPOLE).policy, ((1, 2),))
    assert dm.grow(training, w["breaks_at"]).physical32(x)[0] and not training.physical32(x)[0]
    assert not dm.grow(training, w["holds_up_to"]).physical32(x)[0]  # above the margin, as it must be
    assert reach.certified(open_source(CARTPOLE).policy, x, 6)[0] and w["witness_margin"] > w["delta_at_break"]
    assert (f"      unreachable over the training box, and up to {100 * w['holds_up_to']:.3g} % wider; reachable at "
            f"{100 * w['breaks_at']:.3g} % (witness cart_position") in out
    assert out.count("reachable over the training box, and so over every wider box") == 7
    assert "cos/sin pairs (1, 2) on the unit circle within 1e-06" in out


def test_explain_card_shows_the_verdicts_and_radii(tmp_path):
    import json

    from hcexport.commands.explain import run as explain

    explain.run(CARTPOLE, tmp_path / "ex", episodes=1, max_steps=60)
    u = json.loads((tmp_path / "ex" / "usage.json").read_text())
    assert u["reachability"]["verdicts"][6] == "unreachable" and u["reachability"]["counts"]["reachable"] == 7
    assert u["noise_radii"]["observations"] == 60
    card = " ".join((tmp_path / "ex" / "card.html").read_text().split())
    assert "reachable 7, unreachable 1, boundary-only 0, unknown 0" in card
    assert "Noise radius of a visited step" in card
    # issue 31: the widening margins, computed within explain's short time limit
    text = u["reachability"]["widening_text"]
    assert text[:6] == ["every wider box"] * 6 and text[7] == "every wider box"
    w = u["reachability"]["widening"][6]
    assert w["breaks_at"] is not None and 0 < w["breaks_at"] <= 0.05 and text[6] in card
    assert text[6].startswith("up to ") and "reachable at" in text[6]
    assert "each cos/sin pair on the unit circle within 1e-06" in card


def test_explain_without_ranges_says_why(tmp_path):
    import json

    from hcexport.commands.explain import run as explain

    policy = open_source(CARTPOLE).policy
    summary = explain.prove_summary(dataclasses.replace(policy, ranges=None), np.zeros((3, 5), np.float32))
    assert "needs the training ranges" in summary["reachability"]["absent"]
    json.dumps(summary)


def test_a_box_that_misses_the_circle_is_refused():
    from hcexport.errors import BadInput

    low, high = np.array([-1.0, 0.5, 0.5]), np.array([1.0, 0.6, 0.6])  # |(c, s)| <= 0.85 < 1
    with pytest.raises(BadInput, match="features 1 and 2 are cos/sin of one angle"):
        dm.Domain(low, high, (dm.Circle(1, 2),), "test")
    dm.Domain(low, np.array([1.0, 0.6, 0.9]), (dm.Circle(1, 2),), "test")  # (0.6, 0.8) is on it


def test_milp_fallback_decides_both_ways(cartpole, domain, proof):
    """The fallback path of decide (used above 6 parameters): infeasible over the relaxation is a
    proof; a feasible point counts only once moved onto the circle and certified; a solver out of
    time says unknown."""
    import time

    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[3], b[3] = w[4], b[4] - 0.25
    planted = with_last_layer(cartpole, w, b)
    search = reach._Search(planted, domain, reach.rounding_delta(planted, domain))
    verdict, witness, _ = search.by_milp(3, time.monotonic() + 60, -np.inf)
    assert verdict == "unreachable" and witness is None
    # near sub-policy 4's witness (1 % of each range around it), the MILP finds a point at once
    x4 = proof.verdicts[4].witness.astype(np.float64)
    half = 0.01 * (domain.high - domain.low)
    near = dm.Domain(np.maximum(x4 - half, domain.low), np.minimum(x4 + half, domain.high), domain.circles, "near")
    search = reach._Search(cartpole, near, reach.rounding_delta(cartpole, near))
    verdict, witness, best = search.by_milp(4, time.monotonic() + 60, -np.inf)
    assert verdict == "reachable" and reach.certified(cartpole, witness[None], 4)[0] and best > 0
    assert near.physical32(witness[None])[0]
    # over the whole domain the same question is too hard for HiGHS in a second: unknown
    search = reach._Search(cartpole, domain, reach.rounding_delta(cartpole, domain))
    assert search.by_milp(4, time.monotonic() + 1.0, -np.inf)[0] == "unknown"


def test_a_box_as_wide_as_float32_is_proved_not_refused(tmp_path, capsys):
    """The control for the corpus cases flag-prove-box-* (issue 24, N16), which refuse bounds
    beyond float32's range: the widest float32 box is still an input prove decides, exit 0,
    with every witness run on the backends."""
    import json

    from hcexport.cli import main

    from factories import random_checkpoint

    ckpt = random_checkpoint(tmp_path / "m.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=7)
    top = float(np.finfo(np.float32).max)
    (tmp_path / "box.json").write_text(json.dumps([[-top, top], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]))
    rc = main(["prove", str(ckpt), "--box", str(tmp_path / "box.json"), "--episodes", "0", "--time-limit", "5",
               "--quiet", "--json", str(tmp_path / "r.json")])
    assert rc == 0, capsys.readouterr().err
    verdicts = json.loads((tmp_path / "r.json").read_text())["verdicts"]
    assert len(verdicts) == 4 and all(v["verdict"] != "unknown" for v in verdicts), verdicts


# -- the circle's tolerance, the widening margin, boxes from episodes (issue 31) ----------------

def _inside(poly, pts):
    """bool [N]: points inside the convex polygon (any vertex order)."""
    centre = poly.mean(0)
    v = poly[np.argsort(np.arctan2(*(poly - centre).T[::-1]))]
    ok = np.ones(len(pts), bool)
    for p, q in zip(v, np.roll(v, -1, axis=0)):
        ok &= (q[0] - p[0]) * (pts[:, 1] - p[1]) - (q[1] - p[1]) * (pts[:, 0] - p[0]) >= -1e-15
    return ok


def _band_points(rng, a, b, tol, count=4000):
    """float64 points r (cos t, sin t), a <= t <= b, with r^2 = 1 +- tol and uniform in between,
    half of them on the band's two edges."""
    t = rng.uniform(a, b, count)
    r2 = np.concatenate([1 + tol * rng.choice([-1.0, 1.0], count // 2), 1 + tol * rng.uniform(-1, 1, count - count // 2)])
    return np.sqrt(r2)[:, None] * np.c_[np.cos(t), np.sin(t)]


def test_arc_polygons_hold_the_band_that_counts_as_physical():
    """Every point within the on-circle tolerance, |c^2 + s^2 - 1| <= ON_CIRCLE, over the arc, is in
    its outer polygon: the band's edges, and float32 pairs that physical32 accepts (each a float32
    cos/sin moved by up to 8 ulps). Planted: the polygon of the circle alone (tolerance 0) misses
    points of the same band, so the check can fail."""
    rng = np.random.default_rng(31)
    missed_without_band = 0
    d = dm.Domain(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), (dm.Circle(0, 1),), "circle")
    for i in range(150):
        a = rng.uniform(-np.pi, np.pi)
        b = a + (rng.uniform(1e-6, 2 * np.pi) if i % 3 else rng.uniform(1e-7, 1e-3))
        box = (-1.5, 1.5, -1.5, 1.5) if i % 2 else tuple(sorted(rng.uniform(-1.2, 1.2, 2))) + tuple(
            sorted(rng.uniform(-1.2, 1.2, 2)))
        pts = _band_points(rng, a, b, dm.ON_CIRCLE)
        t = rng.uniform(a, b, 2000)
        f32 = np.c_[np.cos(t), np.sin(t)].astype(np.float32)
        steps = rng.integers(-8, 9, size=f32.shape).astype(np.float32)
        f32 = (f32 + steps * np.spacing(np.abs(f32))).astype(np.float32)
        f32 = f32[d.physical32(f32)].astype(np.float64)
        f32 = f32[np.abs(np.angle(np.exp(1j * (np.arctan2(f32[:, 1], f32[:, 0]) - (a + b) / 2)))) <= (b - a) / 2]
        pts = np.concatenate([pts, f32])
        pts = pts[(pts[:, 0] >= box[0]) & (pts[:, 0] <= box[1]) & (pts[:, 1] >= box[2]) & (pts[:, 1] <= box[3])]
        if not len(pts):
            continue
        poly = dm.arc_polygon(a, b, box)
        assert len(poly) >= 3 and _inside(poly, pts).all(), (a, b, box)
        missed_without_band += int((~_inside(dm.arc_polygon(a, b, box, tolerance=0.0), pts)).sum())
    assert missed_without_band > 100


def linear_gate(policy, s0, k=6, feature=4):
    """The bundled gate's shape (8 logits over the 5 features) replaced by one whose sub-policy k's
    margin over the training box grown by s is, at its maximum, exactly s - s0: z_k = (x_f - hi_f)
    / w_f - s0 against z_0 = 0, every other logit -10, through a ReLU layer that is the identity
    shifted (x - lo + 3 w > 0 on every box grown by up to 100 %)."""
    lo, hi = policy.ranges.min.astype(np.float64), policy.ranges.max.astype(np.float64)
    w = hi - lo
    shift = lo - 3 * w
    first = DenseLayer(np.eye(5, dtype=np.float32), (-shift).astype(np.float32))
    weight = np.zeros((8, 5))
    bias = np.full(8, -10.0)
    bias[0] = 0.0
    weight[k, feature] = 1 / w[feature]
    bias[k] = -(hi[feature] - shift[feature]) / w[feature] - s0
    return dataclasses.replace(policy, gate=(first, DenseLayer(weight.astype(np.float32), bias.astype(np.float32))))


@pytest.mark.parametrize("s0", [0.3013, 0.0731])
def test_a_planted_margin_is_bracketed_within_the_resolution(cartpole, domain, s0):
    """Sub-policy 6 of the planted gate becomes reachable exactly at box scale s0: the bisection
    brackets it, proven below, a witness above, within the stated resolution; the witness lies in
    the grown box, outside the training box, and the reference chooses 6 there."""
    planted = linear_gate(cartpole, s0)
    base = reach.decide(planted, domain, 30.0, samples=20_000, subpolicies=(6,)).verdicts[0]
    assert base.verdict == "unreachable"
    w = reach.widen(planted, domain, base, 60.0, samples=20_000)
    assert w.kind == "bisected" and w.broken_by == "reachable" and not w.undecided, w
    assert w.holds_up_to <= s0 <= w.breaks_at and w.breaks_at - w.holds_up_to <= w.resolution + 1e-12, w
    assert w.bracketed and w.resolution == reach.WIDEN_RESOLUTION
    grown = dm.grow(domain, w.breaks_at)
    assert grown.physical32(w.witness[None])[0] and not domain.physical32(w.witness[None])[0]
    assert reach.certified(planted, w.witness[None], 6)[0]
    assert np.argmax(NumpyPolicy(planted).logits(w.witness[None]), axis=1)[0] == 6
    # a proven verdict is proven at every scale it claims: decided again at holds_up_to
    again = reach.decide(planted, dm.grow(domain, w.holds_up_to), 30.0, samples=20_000, subpolicies=(6,))
    assert again.verdicts[0].verdict == "unreachable"


def _fake(hold_below, unknown_below):
    """A decider for bisect_scale: unreachable below hold_below, unknown up to unknown_below,
    reachable above, and the scales it was asked about."""
    asked = []

    def at(scale, seconds):
        asked.append(scale)
        v = "unreachable" if scale < hold_below else "unknown" if scale < unknown_below else "reachable"
        return reach.Verdict(6, v, "fake", 0.0, witness=np.zeros(5, np.float32) if v == "reachable" else None,
                             witness_margin=1.0 if v == "reachable" else None), 0.01
    return at, asked


def test_the_bisection_never_reads_unknown_as_holding():
    """The bisection alone, on deciders whose answers are known: the bracket is exact on a clean
    crossing; a band of "unknown" is never counted as holding (holds_up_to stays below it, and the
    margin is not called bracketed); unknown everywhere above 0 proves nothing beyond the box; no
    time, no tries; a reachable verdict is not bisected."""
    base = reach.Verdict(6, "unreachable", "branch-and-bound", 0.0)
    at, asked = _fake(0.3013, 0.3013)
    w = reach.bisect_scale(at, base, 10.0)
    assert (w.holds_up_to, w.breaks_at) == (0.3, 0.305) and w.bracketed and asked[0] == 1.0 and len(asked) <= 9
    at, asked = _fake(0.2, 0.4)
    w = reach.bisect_scale(at, base, 10.0)
    assert w.holds_up_to < 0.2 and (w.breaks_at is None or w.breaks_at >= 0.4) and not w.bracketed
    assert w.undecided and all(0.2 <= u < 0.4 for u in w.undecided)
    assert all(s.scale < 0.2 for s in w.steps if s.verdict == "unreachable")
    at, _ = _fake(0.0, 2.0)
    w = reach.bisect_scale(at, base, 10.0)
    assert w.holds_up_to == 0.0 and w.breaks_at is None and w.undecided and not w.bracketed
    at, asked = _fake(0.5, 0.5)
    w = reach.bisect_scale(at, base, 0.0)
    assert w.holds_up_to == 0.0 and w.breaks_at is None and not asked
    at, _ = _fake(2.0, 2.0)
    assert reach.bisect_scale(at, base, 10.0).holds_up_to == 1.0  # holds over the widest box tried
    assert reach.bisect_scale(None, dataclasses.replace(base, verdict="reachable"), 10.0).kind == "monotone"
    assert reach.bisect_scale(None, dataclasses.replace(base, verdict="unknown"), 10.0).kind == "not sought"


def test_grown_domains_hold_the_box_and_keep_cosines_physical(domain):
    g = dm.grow(domain, 0.25)
    width = domain.high - domain.low
    assert (g.low <= domain.low).all() and (g.high >= domain.high).all()
    assert np.allclose(g.low[[0, 3, 4]], (domain.low - 0.25 * width)[[0, 3, 4]])
    assert g.low[1] == -1.0 and g.high[1] == 1.0 and g.low[2] == -1.0 and g.high[2] == 1.0
    assert g.circles == domain.circles and "grown by 25 %" in g.source
    top = float(np.finfo(np.float32).max)  # no observation lies beyond float32's range
    huge = dm.grow(dm.Domain(np.array([-top, -1, -1, 0, top / 2]), np.array([top, 1, 1, 0, top]), domain.circles, "f"), 1)
    assert (huge.low == [-top, -1, -1, 0, 0]).all() and (huge.high == [top, 1, 1, 0, top]).all()


def test_a_widening_witness_a_backend_does_not_choose_fails(proof):
    """check_witnesses also holds every backend to the reachable witness above each margin."""
    w = reach.Widening(6, "unreachable", "bisected", 0.005, 1.0, holds_up_to=0.02, breaks_at=0.025,
                       broken_by="reachable", witness=np.zeros(5, np.float32), witness_margin=0.05)
    plain = {"c": [0, 1, 2, 3, 4, 5, 7]}
    check_witnesses(proof, plain, (w,), {"c": [6]})
    with pytest.raises(VerificationFailed, match=r"backend c chose sub-policy 7 at the widening witness \(box 2\.5 % "
                                                 r"wider\) of sub-policy 6"):
        check_witnesses(proof, plain, (w,), {"c": [7]})


def test_a_box_of_episodes_agrees_with_a_brute_force_sample_of_it(cartpole):
    """--box episodes:5: the range of 5 episodes (the compile --ranges-from-episodes recipe),
    proved; 10^5 physical observations of that box never choose a sub-policy proven unreachable,
    and every reachable one's witness lies in the box."""
    from hcexport.commands.prove.run import ProveOptions, run
    from hcexport.sim import ranges

    r = run(ProveOptions(CARTPOLE, box="episodes:5", episodes=0, time_limit=60.0, backends=("numpy",), widen=False))
    m = ranges.measure(cartpole, 5, 0)
    assert r["domain"]["low"] == m.min.astype(np.float64).tolist() and r["domain"]["high"] == m.max.astype(
        np.float64).tolist()
    assert r["domain"]["name"] == "the box of episodes:5" and "task seeds 0 .. 4: 3 deterministic, 2 with action noise" \
        in r["domain"]["source"]
    assert r["counts"]["unknown"] == 0
    box = dm.Domain(np.array(r["domain"]["low"]), np.array(r["domain"]["high"]), (dm.Circle(1, 2),), "episodes:5")
    x = box.sample(110_000, np.random.default_rng(5))[:100_000]
    assert len(x) == 100_000
    chosen = set(np.unique(np.argmax(bounds.Gate.of(cartpole).forward(x.astype(np.float64)), axis=1)).tolist())
    dead = {v["k"] for v in r["verdicts"] if v["verdict"] == "unreachable"}
    assert dead and not chosen & dead
    for v in r["verdicts"]:
        if v["verdict"] == "reachable":
            assert box.physical32(np.array([v["witness"]], np.float32))[0]


def test_a_union_is_the_smallest_box_holding_its_parts(cartpole, tmp_path):
    import json

    from hcexport.commands.prove import box as box_spec

    lo, hi = cartpole.ranges.min.astype(np.float64), cartpole.ranges.max.astype(np.float64)
    wide = [[float(a), float(b)] for a, b in zip(lo, hi)]
    wide[4] = [-9.0, 0.0]
    (tmp_path / "b.json").write_text(json.dumps(wide))
    spec = box_spec.parse(f"union:training,{tmp_path / 'b.json'}", cartpole)
    d, parts = box_spec.domain(spec, cartpole, ((1, 2),))
    assert d.low[4] == -9.0 and d.high[4] == hi[4] and (d.low[:4] == lo[:4]).all()
    assert [p["box"] for p in parts] == ["training", str(tmp_path / "b.json")]
    assert d.source == "the smallest box holding training ranges (episodes:20); box file b.json"
    assert box_spec.name(spec) == f"the box union:training,{tmp_path / 'b.json'}"[:len("the box ") + 80]


def test_a_tree_gate_widening_is_exact_and_bracketed():
    """A tree gate's verdicts over grown boxes are exact (leaf boxes), so its margins are bracketed
    with nothing undecided; the tree itself chooses k at each witness above a margin."""
    tree = open_source(REPO / "examples" / "cartpole_swingup_hc8_tree.pt").policy
    d = dm.training_domain(tree, ((1, 2),))
    result, _ = tree_reach.decide(tree, d)
    wide = reach.widen_all(tree, d, result, 30.0, exact=lambda dom: tree_reach.decide(tree, dom)[0])
    bisected = [w for w in wide if w.kind == "bisected"]
    assert bisected and all(w.kind == "monotone" for w, v in zip(wide, result.verdicts) if v.verdict == "reachable")
    for w in bisected:
        assert not w.undecided and (w.breaks_at is None and w.holds_up_to == 1.0 or w.bracketed)
        if w.breaks_at is not None:
            assert dm.grow(d, w.breaks_at).physical32(w.witness[None])[0] and not d.physical32(w.witness[None])[0]
            assert tree.tree.choose(w.witness[None])[0] == w.k
        else:  # holds over the widest box: 10^5 physical points of it never choose k
            x = dm.grow(d, w.max_scale).sample(100_000, np.random.default_rng(w.k))
            assert len(x) > 90_000 and not (tree.tree.choose(x) == w.k).any()
