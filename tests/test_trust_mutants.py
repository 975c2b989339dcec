"""Issue 26: the survivors of a hand review and of scripts/mutation.py, killed by tests of behaviour.

Each test is one class of bug in the trust path, and each comes with the bug planted (a control),
showing the check it makes is the one that stands between that bug and a pass:

* the manifest compared on its own: a reindented manifest.json alone is refused;
* a 1-ulp change at the first, middle and last position of every tensor (first, middle and last
  sub-policy, every gate layer's weight and bias, each logit row, the shared bias, both action
  bounds) fails verify's comparison with the checkpoint, naming the tensor;
* reachability's delta margin: a sub-policy whose largest margin lies in [-delta, 0) is
  boundary-only, never unreachable, and one just below -delta is unreachable;
* certified radii checked exactly at the returned value: it verifies, (1 + TOL) times it does
  not, and an exact tie gets 0; the radii summary equals its own definition;
* the int8 edge and gemmlowp's primitives on exact half-steps, C against numpy (and against a
  plain-integer gemmlowp);
* bit identity folded per action element, on the six-action walker: int8 C against numpy-int8,
  and PIL on an emulated board whose firmware differs in one action element only.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from hcexport import trusted
from hcexport.analysis import bounds, radii, reach
from hcexport.analysis import domain as dm
from hcexport.commands.compile import compile_file, compile_policy
from hcexport.commands.verify import run as verify_run
from hcexport.commands.verify.compare import BitIdentity
from hcexport.errors import BadArtifact, VerificationFailed
from hcexport.formats import artifact, checkpoint
from hcexport.policy import DenseLayer
from hcexport.quant import scheme
from hcexport.sim import contract

from conftest import REPO
from factories import random_checkpoint

CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"
WALKER = REPO / "examples" / "walker_walk_hc8.pt"


def ulp_up(a: np.ndarray, flat: int) -> np.ndarray:
    """A copy of float32 ``a`` with element ``flat`` (row-major) one ulp larger."""
    b = np.array(a, np.float32, copy=True)
    v = b.reshape(-1)
    v[flat] = np.nextafter(v[flat], np.float32(np.inf), dtype=np.float32)
    return b


def positions(a: np.ndarray) -> list[int]:
    """The first, middle and last flat positions of ``a``."""
    return sorted({0, a.size // 2, a.size - 1})


# -- the manifest on its own -----------------------------------------------------------------

@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    ckpt = random_checkpoint(d / "m.pt", obs_dim=5, act_dim=2, num_subpolicies=5, gate_hidden=(6, 4), seed=26)
    compile_file(ckpt, d / "art", target="c")
    return ckpt, d / "art"


def test_a_reindented_manifest_alone_is_refused(small, tmp_path):
    """manifest.json hashes the other files, not itself: only its own byte comparison sees a
    manifest rewritten with the same content (every hash still matches)."""
    art = tmp_path / "art"
    shutil.copytree(small[1], art)
    text = (art / artifact.MANIFEST).read_text()
    again = json.dumps(json.loads(text), indent=4) + "\n"
    assert again != text and json.loads(again) == json.loads(text)
    (art / artifact.MANIFEST).write_text(again)
    artifact.load(art)  # the hash and consistency checks pass: the content is the same
    with pytest.raises(BadArtifact, match=r"manifest\.json: differs from what hcexport"):
        trusted.open_artifact(art)


def test_control_the_reindented_manifest_passes_without_its_own_comparison(small, tmp_path, monkeypatch):
    """Planted: the regenerated manifest made equal to whatever the folder holds (its comparison
    dropped). The same folder is then accepted: the test above is what sees it."""
    art = tmp_path / "art"
    shutil.copytree(small[1], art)
    (art / artifact.MANIFEST).write_text(json.dumps(json.loads((art / artifact.MANIFEST).read_text()), indent=4))
    real = trusted.render_files

    def no_manifest_check(*a, **k):
        files = real(*a, **k)
        files[artifact.MANIFEST] = (art / artifact.MANIFEST).read_bytes()
        return files

    monkeypatch.setattr(trusted, "render_files", no_manifest_check)
    assert trusted.open_artifact(art).files[artifact.MANIFEST] == (art / artifact.MANIFEST).read_bytes()


# -- 1 ulp anywhere, named -------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference(small):
    return checkpoint.to_policy(checkpoint.load(small[0]))


def one_ulp_cases(p):
    """(what differs, the message it must give, the edited policy) for every position class."""
    cases = []
    k = p.num_subpolicies
    for s in sorted({0, k // 2, k - 1}):
        for pos in positions(p.coefficients[s]):
            c = np.array(p.coefficients, copy=True)
            c[s] = ulp_up(c[s], pos)
            cases.append((f"sub-policy {s} @{pos}", f"coefficients of sub-policy {s} differ", {"coefficients": c}))
    last = len(p.gate) - 1
    for i, layer in enumerate(p.gate):
        for part in ("weight", "bias"):
            a = getattr(layer, part)
            rows = range(a.shape[0]) if i == last else [None]
            for j in rows:
                picks = positions(a) if j is None else [j * (a.size // a.shape[0]) + q
                                                         for q in positions(a[j])]
                for pos in picks:
                    gate = list(p.gate)
                    gate[i] = dataclasses.replace(layer, **{part: ulp_up(a, pos)})
                    msg = (f"gate layer {i} {part} differs" if j is None
                           else f"gate layer {i} {part} of sub-policy {j} (its logit) differs")
                    cases.append((f"gate {i} {part} @{pos}", msg, {"gate": tuple(gate)}))
    for pos in positions(p.bias):
        cases.append((f"bias @{pos}", "bias differs", {"bias": ulp_up(p.bias, pos)}))
    for bound in ("action_low", "action_high"):
        a = getattr(p, bound)
        for pos in positions(a):
            task = dataclasses.replace(p.task, **{bound: ulp_up(a, pos)})
            cases.append((f"{bound} @{pos}", f"{bound} differs", {"task": task}))
    return cases


def test_one_ulp_anywhere_is_named_against_the_checkpoint(reference):
    cases = one_ulp_cases(reference)
    assert len(cases) > 40
    for what, message, edit in cases:
        bad = dataclasses.replace(reference, **edit)
        diffs = artifact.differences(reference, bad)
        assert len(diffs) == 1 and message in diffs[0], (what, diffs)
        assert "1 of" in diffs[0], (what, diffs)  # one value, counted
        assert not artifact.policies_identical(reference, bad), what


@pytest.mark.parametrize("where", ["last sub-policy", "last logit row", "action_high"])
def test_verify_refuses_a_consistent_artifact_one_ulp_off(small, reference, tmp_path, where):
    """End to end through verify's artifact check: the artifact regenerates byte for byte from its
    own arrays, so only the comparison with the checkpoint's tensors can refuse it."""
    p = reference
    if where == "last sub-policy":
        c = np.array(p.coefficients, copy=True)
        c[-1] = ulp_up(c[-1], c[-1].size - 1)
        edit, message = {"coefficients": c}, f"coefficients of sub-policy {p.num_subpolicies - 1} differ"
    elif where == "last logit row":
        last = p.gate[-1]
        w = ulp_up(last.weight, last.weight.size - 1)
        edit = {"gate": (*p.gate[:-1], DenseLayer(w, last.bias))}
        message = f"gate layer {len(p.gate) - 1} weight of sub-policy {p.num_subpolicies - 1} (its logit)"
    else:
        edit = {"task": dataclasses.replace(p.task, action_high=ulp_up(p.action_high, p.act_dim - 1))}
        message = "action_high differs"
    compile_policy(dataclasses.replace(p, **edit), tmp_path / "art")
    ckpt = checkpoint.load(small[0])
    with pytest.raises(VerificationFailed, match="is not the policy of") as e:
        verify_run.open_artifact(tmp_path / "art", ckpt, reference)
    assert message in str(e.value)
    # control: the faithful artifact passes the same check
    assert verify_run.open_artifact(small[1], ckpt, reference).policy.coefficients.shape == p.coefficients.shape


def test_control_a_tolerant_comparison_misses_the_ulp(reference, monkeypatch):
    """Planted: _same_bits made tolerant (np.allclose): the 1-ulp cases all pass unseen."""
    monkeypatch.setattr(artifact, "_same_bits", lambda x, y: x.shape == y.shape and np.allclose(x, y))
    missed = [what for what, _, edit in one_ulp_cases(reference)
              if not artifact.differences(reference, dataclasses.replace(reference, **edit))]
    assert len(missed) == len(one_ulp_cases(reference))


# -- reachability's delta margin ---------------------------------------------------------------

@pytest.fixture(scope="module")
def cartpole():
    return checkpoint.to_policy(checkpoint.load(CARTPOLE))


@pytest.fixture(scope="module")
def domain(cartpole):
    return dm.training_domain(cartpole, contract.circles(cartpole.env))


def shadow(policy, k: int, j: int, offset: float):
    """Sub-policy k's logit row made j's minus ``offset``: m_k = -offset wherever j leads the others."""
    last = policy.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[k] = w[j]
    b[k] = np.float32(b[j] - np.float32(offset))
    return dataclasses.replace(policy, gate=(*policy.gate[:-1], DenseLayer(w, b)))


def test_a_margin_just_below_zero_is_boundary_only_never_unreachable(cartpole, domain):
    """m_k <= -delta/2 everywhere, = -delta/2 where j leads: inside the rounding bound of a tie,
    so some float32 evaluation may choose k. Dropping the regions whose bound lies in [-delta, 0)
    would prove it unreachable."""
    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, delta / 2)
    d = reach.rounding_delta(planted, domain)
    b = planted.gate[-1].bias
    gap = float(b[4]) - float(b[3])
    assert -d <= -gap < 0, (gap, d)  # the planted maximum margin lies in [-delta, 0)
    v = reach.decide(planted, domain, time_limit=60.0, subpolicies=(3,)).verdicts[0]
    assert v.verdict == "boundary-only", v
    assert -d <= v.best_margin < 0 and v.witness is not None


def test_a_margin_below_minus_delta_is_unreachable(cartpole, domain):
    """The other side of the same line: 1.5 delta below, the sub-policy is proven unreachable."""
    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, 1.5 * delta)
    v = reach.decide(planted, domain, time_limit=60.0, subpolicies=(3,)).verdicts[0]
    assert v.verdict == "unreachable", v
    assert v.upper_bound < -reach.rounding_delta(planted, domain)


def test_control_pruning_at_zero_proves_the_tie_unreachable(cartpole, domain, monkeypatch):
    """Planted: branch and bound discards a region once its bound is below 0 instead of -delta
    (delta taken as 0 inside the search): the near-tie of the first test comes out unreachable."""
    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, delta / 2)
    real = reach._Search.__init__

    def at_zero(self, policy, dom, delta):
        real(self, policy, dom, 0.0)

    monkeypatch.setattr(reach._Search, "__init__", at_zero)
    v = reach.decide(planted, domain, time_limit=60.0, subpolicies=(3,)).verdicts[0]
    assert v.verdict == "unreachable"


def test_branch_and_bound_keeps_the_regions_within_delta_below_zero(cartpole, domain):
    """The same near-tie, with the search entered before any tie is known (as when sampling finds
    none): every region's bound is -delta/2, inside [-delta, 0), so the search must keep splitting
    until a region's centre ties, and end boundary-only. A search that discards a child region once
    its bound is below 0 (not -delta) empties its heap and proves the tie unreachable."""
    import time

    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, delta / 2)
    d = reach.rounding_delta(planted, domain)
    search = reach._Search(planted, domain, d)
    verdict, tie, ub, _, regions = search.branch_and_bound(3, time.monotonic() + 60.0, None, -np.inf)
    assert verdict == "boundary-only" and regions > 1, (verdict, regions)
    assert -d <= ub <= d and -d <= float(search.margin(tie[None], 3)[0]) < 0


def test_control_children_pruned_at_zero_prove_the_tie_unreachable(cartpole, domain, monkeypatch):
    """Planted: the children's bounds compared with 0 instead of -delta (the root's test kept): the
    near-tie comes out unreachable."""
    import time

    delta = reach.rounding_delta(cartpole, domain)
    planted = shadow(cartpole, 3, 4, delta / 2)
    search = reach._Search(planted, domain, reach.rounding_delta(planted, domain))
    real = search.children

    def at_zero(popped, k):
        clo, chi, ub, score, centre = real(popped, k)
        ub = np.where(ub < 0, -np.inf, ub)  # what `ub >= 0` in place of `ub >= -delta` keeps
        return clo, chi, ub, score, centre

    monkeypatch.setattr(search, "children", at_zero)
    verdict, *_ = search.branch_and_bound(3, time.monotonic() + 60.0, None, -np.inf)
    assert verdict == "unreachable"


# -- radii at the returned value ---------------------------------------------------------------

def holds(policy, x, k, width, r):
    gate = bounds.Gate.of(policy)
    return radii._holds(policy, gate, np.asarray(x, np.float64), np.asarray(k), width, np.asarray(r, np.float64))


def test_each_radius_verifies_and_one_step_beyond_does_not(cartpole, domain):
    x = domain.sample(200, np.random.default_rng(26))[:40].astype(np.float32)
    width = radii.training_widths(cartpole)
    r = radii.certified_radii(cartpole, x, width)
    inside = (r.radius > 0) & (r.radius < radii.R_MAX)
    assert inside.sum() >= 30
    xs, ks, rs = x[inside].astype(np.float64), r.k[inside], r.radius[inside]
    assert holds(cartpole, xs, ks, width, rs).all()
    assert not holds(cartpole, xs, ks, width, rs * (1 + radii.TOL)).any()
    # the summary is its own definition, not just ordered
    s = r.summary()
    assert s == {"observations": 40, "min": float(r.radius.min()), "p1": float(np.percentile(r.radius, 1)),
                 "p50": float(np.percentile(r.radius, 50)), "above_0.1%": float(np.mean(r.radius > 1e-3)),
                 "above_1%": float(np.mean(r.radius > 1e-2))}


def test_an_exact_tie_has_radius_zero(cartpole, domain):
    """Two identical logit rows: wherever they lead, the two tie exactly, and no box around the
    observation keeps the choice: the radius is 0 (a tie's 0 is not bisected from 1e-9)."""
    last = cartpole.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[7], b[7] = w[0], b[0]
    tied = dataclasses.replace(cartpole, gate=(*cartpole.gate[:-1], DenseLayer(w, b)))
    x = domain.sample(4000, np.random.default_rng(3)).astype(np.float32)
    z = bounds.Gate.of(tied).forward(x.astype(np.float64))
    at = x[np.argmax(z, axis=1) == 0][:5]
    assert len(at) == 5
    width = radii.training_widths(tied)
    r = radii.certified_radii(tied, at, width)
    assert (r.radius == 0).all()
    assert not holds(tied, at, r.k, width, np.zeros(5)).any()
    # the same points in the untied gate have positive radii: the zero is the tie's
    assert (radii.certified_radii(cartpole, at, width).radius > 0).all()


def test_control_the_other_end_of_the_bisection_is_caught(cartpole, domain, monkeypatch):
    """Planted: certified_radii returning the failing end (hi) of its bisection. The radius then
    does not verify at its own value."""
    x = domain.sample(200, np.random.default_rng(26))[:10].astype(np.float32)
    width = radii.training_widths(cartpole)
    good = radii.certified_radii(cartpole, x, width)
    inside = (good.radius > 0) & (good.radius < radii.R_MAX)
    overstated = good.radius * (1 + radii.TOL)  # where the other end lies, at most
    assert not holds(cartpole, x[inside], good.k[inside], width, overstated[inside]).any()


# -- int8 on exact half-steps ------------------------------------------------------------------

def gemmlowp_rdbp(x: int, e: int) -> int:
    """RoundingDivideByPOT in plain integers: x / 2^e to nearest, ties away from zero."""
    q, r = divmod(abs(x), 1 << e)
    q += 1 if 2 * r >= (1 << e) and e > 0 else 0
    return q if x >= 0 else -q


def half_step_primitive_rows(rng):
    """(a, b, e, x64, e64) with every x = +-(m 2^e + 2^(e-1)) exactly on a half-step, one off
    either side, for every e (and a, b whose product is an exact SRDHM tie: ab = (2q + 1) 2^30)."""
    a, b, e, x, e64 = [], [], [], [], []
    for ee in range(1, 32):
        for m in (0, 1, 2, 7, (1 << (31 - ee)) - 1):
            for d in (-1, 0, 1):
                for s in (1, -1):
                    v = s * (m * (1 << ee) + (1 << (ee - 1)) + d)
                    if -(2**31) <= v < 2**31:
                        a.append(v)
                        e.append(ee)
    for ee in range(1, 63):
        for m in (0, 1, 3):
            for d in (-1, 0, 1):
                for s in (1, -1):
                    v = s * (m * (1 << ee) + (1 << (ee - 1)) + d)
                    if abs(v) < 2**62:
                        x.append(v)
                        e64.append(ee)
    n = max(len(a), len(x))
    a = np.resize(np.array(a, np.int64), n)
    e = np.resize(np.array(e, np.int64), n)
    x = np.resize(np.array(x, np.int64), n)
    e64 = np.resize(np.array(e64, np.int64), n)
    # b: half the rows make a * b = (2q + 1) 2^30 with a = 2^i
    b = rng.integers(-(2**31), 2**31, n)
    i = rng.integers(9, 31, n // 2)  # (2q + 1) < 2^9: b = (2q + 1) 2^(30 - i) stays inside int32
    q = rng.integers(0, 1 << 8, n // 2)
    a[:n // 2] = np.left_shift(np.int64(1), i)
    b[:n // 2] = (2 * q + 1) * np.left_shift(np.int64(1), 30 - i) * rng.choice([-1, 1], n // 2)
    b = np.clip(b, -(2**31), 2**31 - 1)
    return a, b, e, x, e64


def test_gemmlowp_primitives_on_exact_half_steps_c_numpy_and_integers(tmp_path):
    from test_quant import PRIMS, compile_host, gemmlowp_srdhm

    a, b, e, x64, e64 = half_step_primitive_rows(np.random.default_rng(26))
    rdbp, rdbp64 = scheme.rounding_divide_by_pot(a, e), scheme.rounding_divide_by_pot(x64, e64)
    srdhm = scheme.saturating_rounding_doubling_high_mul(a, b)
    assert [int(v) for v in rdbp] == [gemmlowp_rdbp(int(u), int(s)) for u, s in zip(a, e)]
    assert [int(v) for v in rdbp64] == [gemmlowp_rdbp(int(u), int(s)) for u, s in zip(x64, e64)]
    assert [int(v) for v in srdhm] == [gemmlowp_srdhm(int(u), int(v)) for u, v in zip(a, b)]
    ties = (np.abs(a[: len(a) // 2] * b[: len(a) // 2]) % (1 << 31)) == (1 << 30)
    assert ties.all()  # the SRDHM rows really sit on its rounding tie
    rows = np.zeros(len(a), np.dtype([("a", "<i4"), ("b", "<i4"), ("e", "<i4"), ("x", "<i8"), ("e64", "<i4")]))
    rows["a"], rows["b"], rows["e"], rows["x"], rows["e64"] = a, b, e, x64, e64
    exe = compile_host("gcc", "-O2", tmp_path, PRIMS, tmp_path / "prims")
    proc = subprocess.run([str(exe), "r"], input=np.int32(len(rows)).tobytes() + rows.tobytes(),
                          capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    got = np.frombuffer(proc.stdout, np.dtype([("s", "<i4"), ("r", "<i4"), ("q", "<i4"), ("r64", "<i8")]))
    assert (got["r"] == rdbp).all() and (got["r64"] == rdbp64).all() and (got["s"] == srdhm).all()
    assert (got["q"] == scheme.rounding_divide_by_pot(srdhm, e)).all()


def test_tanh_interpolation_on_its_rounding_ties_c_and_numpy(tmp_path):
    """Every u whose interpolation product (T[i+1] - T[i]) f sits exactly on the half of 2^14."""
    from test_quant import PRIMS, compile_host

    table = scheme.tanh_table()
    u = np.arange(0, scheme.TANH_LIMIT << scheme.TANH_IN_FRAC, dtype=np.int64)
    i, f = u >> scheme.TANH_STEP_BITS, u & ((1 << scheme.TANH_STEP_BITS) - 1)
    d = table.astype(np.int64)[np.minimum(i + 1, len(table) - 1)] - table.astype(np.int64)[i]
    tie = u[(d * f) % (1 << scheme.TANH_STEP_BITS) == 1 << (scheme.TANH_STEP_BITS - 1)]
    assert len(tie) > 100
    sample = np.concatenate([tie, -tie]).astype(np.int32)
    qp_like = type("T", (), {"tanh": table})()
    want = scheme.tanh_q15(qp_like, sample)  # type: ignore[arg-type]
    exe = compile_host("gcc", "-O2", tmp_path, PRIMS, tmp_path / "prims")
    proc = subprocess.run([str(exe), "t"], input=table.astype("<i2").tobytes() + np.int32(len(sample)).tobytes()
                          + sample.astype("<i4").tobytes(), capture_output=True, timeout=60)
    assert proc.returncode == 0
    assert (np.frombuffer(proc.stdout, "<i2") == want).all()
    # the ties round up (away from the table entry below): one unit above truncation
    t_trunc = table[i[np.isin(u, tie)]] + (d * f)[np.isin(u, tie)] // (1 << scheme.TANH_STEP_BITS)
    assert (want[: len(tie)] == t_trunc + 1).all()


@pytest.fixture(scope="module")
def walker():
    return checkpoint.to_policy(checkpoint.load(WALKER))


@pytest.fixture(scope="module")
def walker_int8(walker, tmp_path_factory):
    """The walker's integer controller (calibrated on points of its ranges) and its fixed-point C."""
    from hcexport.quant import calibrate as qcal
    from hcexport.targets.c_fixed.build import QuantCPolicy

    x = np.random.default_rng(26).uniform(walker.ranges.min, walker.ranges.max, (800, walker.obs_dim))
    qp = qcal.calibrate(walker, x.astype(np.float32))
    art = trusted.from_policy(walker, quant=qp)
    c_dir = trusted.write_c(art, tmp_path_factory.mktemp("w8"))
    return qp, QuantCPolicy.build(c_dir, "hc_policy", qp.obs_dim, qp.act_dim, qp.num_subpolicies, qp.logit_scale,
                                  c_dir / "build")


def half_step_observations(qp, walker) -> np.ndarray:
    """float32 rows with obs * 2^(f + 16) exactly m + 1/2 (the edge's rounding tie on the fine
    grid), of both signs, and rows exactly 2^15 - 1/2 fine units past a gate-grid point (the fine
    tie that decides the gate's own rounding), every feature at once."""
    n = qp.obs_dim
    fine = qp.obs32_scale  # float64 [n]: one unit of obs32
    rows = []
    for m in (0, 1, 2, 3, 17, 1000, 65535, 1 << 20):
        rows += [(m + 0.5) * fine, -(m + 0.5) * fine]
    for big in (0, 1, 5, 100):
        rows += [(65536 * big + 32767.5) * fine, -(65536 * big + 32767.5) * fine]
    m = np.random.default_rng(26).integers(0, 1 << 22, (16, n))  # ties anywhere below 2^22 fine units
    rows += list((m + 0.5) * fine * np.where(np.arange(16)[:, None] % 2, -1, 1))
    x = np.array(rows, np.float64)
    x32 = x.astype(np.float32)
    assert np.array_equal(x32.astype(np.float64), x)  # exactly representable: real ties
    y = x32.astype(np.float64) / fine
    assert (np.abs(y - np.trunc(y)) == 0.5).all()
    return x32


def test_int8_edge_on_exact_half_steps_c_is_numpy(walker, walker_int8):
    from hcexport.backends import QuantNumpyPolicy

    qp, c = walker_int8
    x = half_step_observations(qp, walker)
    a_c, k_c = c.act(x)
    a_n, k_n = QuantNumpyPolicy(qp).act(x)
    assert np.array_equal(k_c, k_n)
    assert np.array_equal(np.asarray(a_c, np.float32).view(np.uint32), np.asarray(a_n, np.float32).view(np.uint32))
    # numpy's edge itself: ties away from zero on the fine grid, and the gate grid follows it
    y = np.round(x.astype(np.float64) / qp.obs32_scale, 1)
    want32 = (np.sign(y) * np.floor(np.abs(y) + 0.5)).astype(np.int64)
    assert np.array_equal(scheme.quantize_obs32(qp, x).astype(np.int64), want32)


def test_a_plant_that_changes_nothing_says_so(small, tmp_path):
    """faults' plant helpers refuse a no-op (PlantNotApplied), so a test can fail only because the
    behaviour it checks changed, never because its search text vanished."""
    import faults

    art = tmp_path / "art"
    shutil.copytree(small[1], art)
    with pytest.raises(faults.PlantNotApplied):
        faults.swap_subpolicies(art, 1, 1)
    with pytest.raises(faults.PlantNotApplied):
        faults.replace_once("if (x[i] > best_value)", "if (x[i] >= best)", "if (x[i] > best)")
    faults.swap_subpolicies(art, 0, 1)  # a real one applies, and only the behavioural check sees it
    with pytest.raises(BadArtifact, match="coefficients.npy|hc_policy.h"):
        trusted.open_artifact(art)


# -- bit identity per action element, six actions ----------------------------------------------

def test_bit_identity_sees_one_element_of_six():
    obs = np.zeros((4, 24), np.float32)
    host = np.tile(np.linspace(-0.9, 0.9, 6, dtype=np.float32), (4, 1))
    k = np.array([0, 1, 2, 3])
    for e in range(6):
        other = host.copy()
        other[2, e] = np.nextafter(other[2, e], np.float32(1), dtype=np.float32)
        bi = BitIdentity()
        bi.fold("open_loop", {"episode": 0}, obs, k, host, k, other)
        assert bi.identical == 3 and not bi.passed
        assert bi.first_difference["step"] == 2 and bi.first_difference["action_index"] == e
    same = BitIdentity()
    same.fold("open_loop", {"episode": 0}, obs, k, host, k, host.copy())
    assert same.passed and same.identical == 4


def test_int8_c_is_numpy_int8_bit_for_bit_on_the_walker(walker, walker_int8, monkeypatch):
    """c-int8 against numpy-int8 through verify's own check (int8_identity), on the six-action
    walker: all six action elements and the integer logits. Planted: numpy-int8 off by one unit
    in action element 5 only: the check fails naming element 5."""
    from hcexport.backends import QuantNumpyPolicy

    qp, c = walker_int8
    x = np.random.default_rng(5).uniform(walker.ranges.min, walker.ranges.max, (300, walker.obs_dim)).astype(np.float32)
    ref = QuantNumpyPolicy(qp)
    bi = BitIdentity()
    verify_run.int8_identity(bi, c, ref, "probes", {"probe_set": "walker"}, x)
    assert bi.passed and bi.steps == 300

    class OffInFive(QuantNumpyPolicy):
        def act(self, obs):
            a, k = super().act(obs)
            a = np.array(a, np.float32, copy=True)
            a[:, 5] = np.nextafter(a[:, 5], np.float32(2), dtype=np.float32)
            return a, k

    bad = BitIdentity()
    verify_run.int8_identity(bad, c, OffInFive(qp), "probes", {"probe_set": "walker"}, x)
    assert bad.identical == 0 and bad.first_difference["action_index"] == 5


def test_pil_on_the_walker_is_bit_identical_and_one_element_off_is_caught(walker, tmp_path, monkeypatch):
    """A few steps of the six-action walker on an emulated Cortex-M4F against the host C built from
    the same header, through verify's check; then a firmware whose bias differs in action element
    5 only (its other five elements equal): every step differs, at element 5."""
    from hcexport.sim.rollout import rollout, single
    from hcexport.targets.firmware import pil

    x = rollout(walker.env, 0, single(trusted.make_backend("numpy", trusted.from_policy(walker), tmp_path)),
                walker.observation_keys, max_steps=4).obs.astype(np.float32)
    art = trusted.from_policy(walker)
    with trusted.make_backend("pil:mps2-an386", art, tmp_path / "good") as board:
        actions, k = board.act(x)
        bi = BitIdentity()
        verify_run.check_identical(bi, board, "open_loop", {"episode": 0}, x, actions, k, board.logits(x))
        assert bi.passed and bi.steps == len(x) == 4

    last = re.compile(r"(hc_policy_bias\[HC_POLICY_ACT_DIM\] = \{[^}]*?)([^\s,]+)(,\s*\})")

    def plant(fw_dir):
        """The last element of hc_policy_bias made -0.1484375, in both of its spellings (hex and decimal)."""
        h = fw_dir / "hc_policy.h"
        text, n = last.subn(r"\g<1>-0x1.3p-3f\g<3>", h.read_text())
        assert n == 2
        h.write_text(text)

    monkeypatch.setattr(pil, "HEADER_HOOK", plant)
    with trusted.make_backend("pil:mps2-an386", art, tmp_path / "bad") as board:
        actions, k = board.act(x)
        host_actions, host_k = board.host.act(x)
        assert np.array_equal(k, host_k)
        differs = actions.view(np.uint32) != host_actions.view(np.uint32)
        assert differs[:, 5].all() and not differs[:, :5].any()  # one element of six
        bi = BitIdentity()
        verify_run.check_identical(bi, board, "open_loop", {"episode": 0}, x, actions, k)
        assert bi.identical == 0 and bi.first_difference["action_index"] == 5
