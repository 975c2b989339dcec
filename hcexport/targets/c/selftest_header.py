"""NAME_selftest.h: test vectors the firmware can run at start-up (`--target c` writes it).

Each vector is checked twice over:

* against the float64 reference (hcexport.reference.act): the sub-policy exactly, the action
  within TOLERANCE. Only observations whose top-2 logit margin is at least MARGIN_FACTOR times
  the certified rounding bound (hcexport.reference) are kept, so every correct float32 build,
  whatever its order of operations, must choose the same sub-policy;
* against the exact float32 bits of hcexport's own build (the build verify certifies): every
  action (with the built-in tanh) and every gate logit, bit for bit. The C's operations are
  fixed (hc_runtime.h: each sum in one order, no product ever fused), so ``c_bits`` below
  replays them in numpy float32, operation for operation (hc_tanhf included), and
  tests/test_build_matrix.py holds it to the compiled C, bit for bit, on every output of
  10,000 observations; verify's run of the self-test on hcexport's build checks it again.

Of the COUNT vectors, the first are seeded observations drawn per feature around the policy's
scale and picked round-robin over the sub-policies; the next SENSITIVE are chosen, from
candidates in the training ranges where there are ranges, so that a build that does other
arithmetic changes their bits: a multiply-add fused into an FMA in the gate, in the sub-policy's
dot product or in the action map, a sum in another order, or the C library's tanhf in place of
hc_tanhf (each found by replaying that variant here, ``VARIANTS``). The last two hold +Inf
(middle element) and NaN (last element) and expect the error code and the safe action. With the
range guard on, half the candidates are drawn inside the training ranges, and the others, mostly
outside them, expect NAME_ERR_OUT_OF_RANGE and the safe action (PiecewiseLinearPolicy.guard).
"""

from __future__ import annotations

import hashlib
import textwrap
from collections.abc import Callable

import numpy as np

from hcexport import __version__
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import act, gate_forward
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.names import CNames

COUNT = 32
MARGIN_FACTOR = 10.0
TOLERANCE = 1e-5
"""Largest |action - reference| accepted; backends measured here stay below 2.4e-7 (C) and 1.1e-6 (onnx)."""
ERR_NONFINITE_INPUT = -1
ERR_NONFINITE_LOGITS = -2
ERR_NONFINITE_ACTION = -5
NONFINITE = 2
"""The last vectors: +Inf in the middle element, then NaN in the last one."""
SENSITIVE = 14
"""The vectors before the non-finite ones that are chosen to catch other arithmetic (``VARIANTS``)."""
SENSITIVE_CANDIDATES = 256
"""Candidates searched for them (in the training ranges where there are ranges): a fused or
reordered gate changes some logit's bits on nearly every observation."""
TANH_CANDIDATES = 65536
"""Candidates searched for observations whose tanh a correctly rounded tanhf gives otherwise:
hc_tanhf is 1 ulp off on 0.18% of its inputs, and fewer of those survive the action map."""

F32, F64, U32 = np.float32, np.float64, np.uint32


# -- the C's arithmetic, operation for operation -------------------------------------------------

def fma32(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """float32 a * b + c rounded once (an FMA instruction's result), elementwise. a * b is
    exact in float64; their sum with c is rounded to float64 and then to float32, which is the
    correct rounding unless the float64 sum lies exactly halfway between two floats: there the
    sum's exact error (TwoSum) says which way the true value lies."""
    a, b, c = (np.asarray(v, F32).astype(F64) for v in (a, b, c))
    p = a * b
    s = p + c
    bb = s - p
    e = (p - (s - bb)) + (c - bb)
    r = s.astype(F32)
    r64 = r.astype(F64)
    toward = np.nextafter(r, np.where(s > r64, F32(np.inf), F32(-np.inf)).astype(F32))
    halfway = (r64 + toward.astype(F64)) / 2.0 == s
    fix = halfway & (s != r64) & (e != 0)
    up = np.maximum(r, toward)
    down = np.minimum(r, toward)
    return np.where(fix, np.where(e > 0, up, down), r).astype(F32)


def _add(a, b):
    return np.add(a, b, dtype=F32)


def _mul(a, b):
    return np.multiply(a, b, dtype=F32)


def _sub(a, b):
    return np.subtract(a, b, dtype=F32)


def hc_tanhf(x: np.ndarray) -> np.ndarray:
    """hc_runtime.h's hc_tanhf in numpy float32, operation for operation: the same bits."""
    x = np.ascontiguousarray(x, F32)
    bits = x.view(U32)
    abs_bits = bits & U32(0x7FFFFFFF)
    tiny = abs_bits < U32(0x39800000)
    one = abs_bits >= U32(0x41102CB4)
    a = np.where(tiny | one, F32(0), abs_bits.view(F32)).astype(F32)
    use_small = a < F32(0.3)
    with np.errstate(all="ignore"):
        s = _mul(a, a)
        p = _mul(s, F32(-0.00810066052))
        for c in (0.0218105558, -0.0539663769, 0.13333331):
            p = _mul(s, _add(p, F32(c)))
        p = _add(p, F32(-0.333333343))
        small = _add(a, _mul(a, _mul(s, p)))
        y = _add(a, a)
        z = _add(_mul(y, F32(1.44269502)), F32(0.5))
        k = z.astype(np.int32)  # (int)z: truncation, 0 <= k <= 26
        kf = k.astype(F32)
        rh = _sub(y, _mul(kf, F32(0.693145752)))
        rl = _mul(kf, F32(-1.42860677e-6))
        h = _mul(rh, rh)
        p = _mul(rh, F32(0.000198909882))
        for c in (0.00139336474, 0.00833331048, 0.0416664667, 0.166666672):
            p = _mul(rh, _add(p, F32(c)))
        p = _add(p, F32(0.5))
        pt = _mul(h, p)
        tau = _add(rh, pt)
        tau = _mul(rl, tau)
        tau = _add(rl, tau)
        tau = _add(pt, tau)
        scale = ((k + 127).astype(U32) << U32(23)).view(F32)
        A = _add(scale, F32(1))
        B = _mul(scale, rh)
        C = _mul(scale, tau)
        Sh = _add(A, B)
        Sl = _sub(B, _sub(Sh, A))
        Dh = _add(Sh, C)
        Dl = _sub(C, _sub(Dh, Sh))
        Dl = _add(Sl, Dl)
        qf = np.divide(F32(2), Dh, dtype=F32)
        q0 = _sub(_add(qf, F32(2048)), F32(2048))
        D12 = (Dh.view(U32) & U32(0xFFFFF000)).view(F32)
        D12l = _sub(Dh, D12)
        rho = _sub(F32(2), _mul(q0, D12))
        num = _sub(rho, _mul(q0, D12l))
        num = _sub(num, _mul(q0, Dl))
        corr = _mul(num, _mul(qf, F32(0.5)))
        large = _sub(_sub(F32(1), q0), corr)
    out = np.where(use_small, small, large).astype(F32).view(U32)
    out = np.where(tiny, abs_bits, np.where(one, U32(0x3F800000), out))
    out = out | (bits & U32(0x80000000))
    return np.where(abs_bits > U32(0x7F800000), bits | U32(0x00400000), out).astype(U32).view(F32)


def tanh_correctly_rounded(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tanh(x) rounded once to float32, whether that rounding is certain): from float64 tanh,
    taken as certain only where it is more than 1e-9 relative away from halfway between two
    floats, so that no float64 tanhf of any platform could round the other way."""
    x64 = np.asarray(x, F32).astype(F64)
    t = np.tanh(x64)
    r = t.astype(F32)
    other = np.nextafter(r, np.where(t > r.astype(F64), F32(np.inf), F32(-np.inf)).astype(F32))
    mid = (r.astype(F64) + other.astype(F64)) / 2.0
    sure = np.abs(t - mid) > 1e-9 * np.abs(t)
    return r, sure


def action_map(t: np.ndarray, low: np.ndarray, high: np.ndarray, fma: bool = False) -> np.ndarray:
    """hc_action_map: low + ((t + 1) / 2) * (high - low), one rounding each (``fma``: the last
    product and add fused, as a contracting compiler would)."""
    u = np.divide(_add(t, F32(1)), F32(2), dtype=F32)
    d = _sub(np.asarray(high, F32), np.asarray(low, F32))
    return fma32(u, d, low) if fma else _add(low, _mul(u, d))


def dense(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, relu: bool, fma: bool = False,
          reverse: bool = False) -> np.ndarray:
    """hc_dense: each output from its bias, inputs in ascending order, one multiply and one add
    each, then ReLU as (y < 0) ? +0 : y (``fma``: fused; ``reverse``: inputs in descending order)."""
    w = np.asarray(weight, F32)
    y = np.repeat(np.asarray(bias, F32)[None], len(x), axis=0)
    order = range(w.shape[1] - 1, -1, -1) if reverse else range(w.shape[1])
    with np.errstate(all="ignore"):
        for i in order:
            y = fma32(w[:, i][None], x[:, i:i + 1], y) if fma else _add(y, _mul(w[:, i][None], x[:, i:i + 1]))
    return np.where(y < 0, F32(0), y).astype(F32) if relu else y


def dot_pre(coefficients: np.ndarray, bias: np.ndarray, obs: np.ndarray, fma: bool = False,
            reverse: bool = False) -> np.ndarray:
    """hc_dot(coefficients[a], obs) + bias[a] for each row's [A, n] coefficients: summed from
    0.0f in feature order, one multiply and one add each, then the bias (``fma``, ``reverse``:
    the variants, as in ``dense``). coefficients [N, A, n], obs [N, n]; float32 [N, A]."""
    s = np.zeros(coefficients.shape[:2], F32)
    n = coefficients.shape[2]
    with np.errstate(all="ignore"):
        for i in (range(n - 1, -1, -1) if reverse else range(n)):
            c, x = coefficients[:, :, i], obs[:, i:i + 1]
            s = fma32(c, x, s) if fma else _add(s, _mul(c, x))
        return _add(s, np.asarray(bias, F32)[None])


def c_bits(policy: PiecewiseLinearPolicy, obs: np.ndarray, fma_gate: bool | None = None, fma_dot: bool | None = None,
           fma_map: bool | None = None, reverse_gate: bool = False, reverse_dot: bool = False,
           tanh: Callable[[np.ndarray], np.ndarray] = hc_tanhf,
           fused: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(actions float32 [N, A], k int64 [N], logits float32 [N, d_G]): what NAME_act and
    NAME_logits of hcexport's C return for float32 observations, bit for bit (the keyword
    arguments replay the variants a build could run instead: ``VARIANTS``). ``fused``: the C of
    compile --fma (hc_runtime_fma.h), every multiply-add of the gate, the dot product and the
    action map one fmaf; ``fma_*`` left at None follow it."""
    fma_gate = fused if fma_gate is None else fma_gate
    fma_dot = fused if fma_dot is None else fma_dot
    fma_map = fused if fma_map is None else fma_map
    x = np.ascontiguousarray(np.asarray(obs, F32).reshape(-1, policy.obs_dim))
    n = len(x)
    finite = np.asarray(np.isfinite(x).all(axis=1))
    xs = np.where(finite[:, None], x, F32(0)).astype(F32)  # non-finite rows never reach the arithmetic
    if policy.tree is not None:
        k = policy.tree.choose(xs)
        logits = np.zeros((n, policy.num_subpolicies), F32)
        logits[np.arange(n), k] = 1.0
    else:
        h = xs
        for i, layer in enumerate(policy.gate):
            h = dense(h, layer.weight, layer.bias, relu=i < len(policy.gate) - 1, fma=fma_gate, reverse=reverse_gate)
        logits = h
        with np.errstate(invalid="ignore"):
            k = np.where(np.isfinite(logits).all(axis=1), np.argmax(logits, axis=1), ERR_NONFINITE_LOGITS)
    k = np.where(finite, k, ERR_NONFINITE_INPUT).astype(np.int64)
    logits = np.where(finite[:, None], logits, F32(0)).astype(F32)
    if policy.range_guard:
        r = policy.need_ranges("the range guard")
        outside = ~np.asarray(((xs >= r.min) & (xs <= r.max)).all(axis=1))
        k = np.where((k >= 0) & outside, np.int64(-6), k)
    kk = np.clip(k, 0, None)
    pre = dot_pre(np.asarray(policy.coefficients, F32)[kk], policy.bias, xs, fma=fma_dot, reverse=reverse_dot)
    with np.errstate(all="ignore"):
        actions = action_map(tanh(pre), policy.action_low, policy.action_high, fma=fma_map)
    bad_action = ~np.isfinite(actions).all(axis=1)
    k = np.where((k >= 0) & bad_action, np.int64(ERR_NONFINITE_ACTION), k)
    safe = cgen.safe_action(policy).astype(F32)
    actions = np.where((k >= 0)[:, None], actions, safe[None]).astype(F32)
    return actions, k, logits


def _libm_tanh(pre: np.ndarray) -> np.ndarray:
    """A correctly rounded tanhf, where its rounding is certain; hc_tanhf's bits elsewhere (so
    an uncertain input never counts as one a libm tanhf would change)."""
    r, sure = tanh_correctly_rounded(pre)
    return np.where(sure, r, hc_tanhf(pre)).astype(F32)


VARIANTS_FUSED: dict[str, dict] = {
    "gate not fused": {"fma_gate": False},
    "dot product not fused": {"fma_dot": False},
    "action map not fused": {"fma_map": False},
    "no multiply-add fused": {"fma_gate": False, "fma_dot": False, "fma_map": False},
    "gate summed in reverse": {"reverse_gate": True},
    "dot product in reverse": {"reverse_dot": True},
    "libm tanhf (correctly rounded)": {"tanh": _libm_tanh},
}
"""The variants of an --fma header's arithmetic (``c_bits(..., fused=True)``): the unfused
operations of the default header among them, so its self-test fails a build that splits an fmaf."""


def variants(fused: bool) -> dict[str, dict]:
    return VARIANTS_FUSED if fused else VARIANTS


VARIANTS: dict[str, dict] = {
    "FMA in the gate": {"fma_gate": True},
    "FMA in the dot product": {"fma_dot": True},
    "FMA in the action map": {"fma_map": True},
    "every multiply-add fused": {"fma_gate": True, "fma_dot": True, "fma_map": True},
    "gate summed in reverse": {"reverse_gate": True},
    "dot product in reverse": {"reverse_dot": True},
    "libm tanhf (correctly rounded)": {"tanh": _libm_tanh},
}
"""Arithmetic a build could run instead of hcexport's, replayed by ``c_bits``: the self-test's
sensitive vectors are chosen so that each changes the bits of at least two of them."""


def _changed(policy: PiecewiseLinearPolicy, obs: np.ndarray, fused: bool = False) -> np.ndarray:
    """bool [N, len(variants(fused))]: whether each variant changes any action or logit bit."""
    actions, k, logits = c_bits(policy, obs, fused=fused)
    out = np.zeros((len(obs), len(variants(fused))), bool)
    for j, kw in enumerate(variants(fused).values()):
        a2, k2, l2 = c_bits(policy, obs, fused=fused, **kw)
        out[:, j] = ((a2.view(U32) != actions.view(U32)).any(axis=1) | (k2 != k)
                     | (l2.view(U32) != logits.view(U32)).any(axis=1))
    return out


def _tanh_sensitive(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> np.ndarray:
    """bool [N, d_G]: whether a correctly rounded tanhf changes the action of sub-policy k (the
    pre-tanh sums of every sub-policy at once, in hc_dot's order; the action map only where the
    two tanh differ)."""
    coef = np.asarray(policy.coefficients, F32)  # [d_G, A, n]
    s = np.zeros((len(obs), *coef.shape[:2]), F32)
    with np.errstate(all="ignore"):
        for i in range(policy.obs_dim):
            s = _add(s, _mul(coef[None, :, :, i], obs[:, i, None, None]))
        pre = _add(s, np.asarray(policy.bias, F32))
        flat = pre.reshape(-1)
        hc = hc_tanhf(flat)
        cr, sure = tanh_correctly_rounded(flat)
        idx = np.nonzero(sure & (cr.view(U32) != hc.view(U32)))[0]
        a = idx % policy.act_dim
        low, high = np.asarray(policy.action_low, F32)[a], np.asarray(policy.action_high, F32)[a]
        differs = action_map(hc[idx], low, high).view(U32) != action_map(cr[idx], low, high).view(U32)
    out = np.zeros(flat.shape, bool)
    out[idx[differs]] = True
    return np.asarray(out.reshape(pre.shape).any(axis=2))


def _safe_candidates(policy: PiecewiseLinearPolicy, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(candidates, reference k, margin ratio) of those whose margin is MARGIN_FACTOR bounds or more."""
    gf = gate_forward(policy, x)
    ratio = gf.margin() / np.maximum(gf.flip_bound(), 1e-300)
    keep = ratio >= MARGIN_FACTOR
    return x[keep], gf.reference_k[keep], ratio[keep]


def _sensitive(policy: PiecewiseLinearPolicy, rng: np.random.Generator, count: int,
               fused: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(obs [count, n], margin ratios): observations whose bits each variant of VARIANTS changes,
    at least two per variant where the candidates allow, then the most variants at once, spread
    over the sub-policies. Candidates lie in the training ranges where there are ranges (else as
    the regular vectors), with a margin of MARGIN_FACTOR bounds."""
    def draw(m: int) -> np.ndarray:
        if policy.ranges is not None:
            lo, hi = policy.ranges.min.astype(F64), policy.ranges.max.astype(F64)
            return np.clip(rng.uniform(lo, hi, (m, policy.obs_dim)).astype(F32), policy.ranges.min, policy.ranges.max)
        return (rng.standard_normal((m, policy.obs_dim)) * 2.0).astype(F32)

    pool = draw(SENSITIVE_CANDIDATES)
    many = draw(TANH_CANDIDATES // policy.act_dim)
    hit = _tanh_sensitive(policy, many)
    rows = np.nonzero(hit.any(axis=1))[0]
    k_hit = c_bits(policy, many[rows], fused=fused)[1]
    rows = rows[(k_hit >= 0) & hit[rows, np.clip(k_hit, 0, None)]]  # sensitive where the gate goes
    cand, k, ratio = _safe_candidates(policy, np.concatenate([many[rows], pool]))
    if len(cand) == 0:
        return np.zeros((0, policy.obs_dim), F32), np.zeros(0)
    picked = cover(_changed(policy, cand, fused), k, policy.num_subpolicies, count)
    return cand[picked], ratio[picked]


def cover(mask: np.ndarray, k: np.ndarray, num_subpolicies: int, count: int) -> list[int]:
    """Up to ``count`` rows of ``mask`` (bool [N, V]: which variants change each candidate's bits),
    picked one at a time: the row that meets the most variants still caught fewer than twice, then
    the one that catches the most, then the least used sub-policy ``k`` (negative codes count as 0)."""
    need = np.full(mask.shape[1], 2)
    used = np.zeros(num_subpolicies, int)
    free = np.ones(len(mask), bool)
    picked: list[int] = []
    while len(picked) < count and free.any():
        unmet = (mask & (need > 0)[None]).sum(axis=1)
        score = np.where(free, unmet * 1000 + mask.sum(axis=1) * 10 - used[np.clip(k, 0, None)], np.iinfo(np.int64).min)
        best = int(np.argmax(score))
        picked.append(best)
        free[best] = False
        need -= mask[best]
        used[max(int(k[best]), 0)] += 1
    return picked


def spread(k: np.ndarray, num_subpolicies: int, count: int) -> list[int]:
    """Up to ``count`` indices of ``k``, taken round-robin over the sub-policies (each in order),
    so that as many sub-policies as possible are exercised."""
    by_k = [list(np.nonzero(k == j)[0]) for j in range(num_subpolicies)]
    picked: list[int] = []
    while len(picked) < count and any(by_k):
        for pool in by_k:
            if pool and len(picked) < count:
                picked.append(int(pool.pop(0)))
    return picked


_CACHE: dict[tuple[str, int, int, bool], tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
"""vectors() of the last few policies: compile renders the header, and trusted renders it again
to check an artifact, often in the same process."""


def _fingerprint(policy: PiecewiseLinearPolicy) -> str:
    """A hash of every array and flag of the policy that the vectors depend on."""
    h = hashlib.sha256()
    arrays = [policy.coefficients, policy.bias, policy.action_low, policy.action_high, cgen.safe_action(policy)]
    arrays += [a for layer in policy.gate for a in (layer.weight, layer.bias)]
    if policy.ranges is not None:
        arrays += [policy.ranges.min, policy.ranges.max]
    if policy.tree is not None:
        arrays += [np.asarray(v) for _, v in sorted(policy.tree.to_dict().items())]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
    h.update(f"guard={policy.range_guard}".encode())
    return h.hexdigest()


def vectors(policy: PiecewiseLinearPolicy, count: int = COUNT, seed: int = 0,
            fused: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(obs [count, n] float32, k [count], actions [count, A] float32 (the float64 reference's),
    smallest margin/bound ratio): ``_vectors``, remembered for the last few policies."""
    key = (_fingerprint(policy), count, seed, fused)
    if key not in _CACHE:
        if len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _vectors(policy, count, seed, fused)
    obs, ks, actions, ratio = _CACHE[key]
    return obs.copy(), ks.copy(), actions.copy(), ratio


def _vectors(policy: PiecewiseLinearPolicy, count: int, seed: int,
             fused: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """What ``vectors`` returns, computed.

    Regular candidates are standard normal with scale 2, so they reach into every region a
    trained gate draws near the origin; they are picked round-robin over the sub-policies they
    fall in, so as many sub-policies as possible are exercised. Then SENSITIVE chosen ones
    (``_sensitive``), then the two non-finite ones.
    """
    rng = np.random.default_rng(seed)
    candidates = (rng.standard_normal((64 * count, policy.obs_dim)) * 2.0).astype(np.float32)
    if policy.range_guard:
        r = policy.need_ranges("the range guard")
        inside = rng.uniform(r.min.astype(np.float64), r.max.astype(np.float64), (32 * count, policy.obs_dim))
        candidates[::2] = np.clip(inside.astype(np.float32), r.min, r.max)
    candidates, k, ratio = _safe_candidates(policy, candidates)
    sensitive, sensitive_ratio = _sensitive(policy, np.random.default_rng([seed, 1]), min(SENSITIVE, count - NONFINITE),
                                            fused)
    picked = spread(k, policy.num_subpolicies, count - NONFINITE - len(sensitive))
    obs = np.concatenate([candidates[picked], sensitive])
    actions, ks = policy.guard(obs, *act(policy, obs))
    # +Inf in the middle element, NaN in the last: a guard that tests only obs[0] fails both.
    bad = np.zeros((NONFINITE, policy.obs_dim), np.float32)
    bad[0, policy.obs_dim // 2] = np.inf
    bad[1, policy.obs_dim - 1] = np.nan
    safe = np.repeat(cgen.safe_action(policy).astype(np.float32)[None], NONFINITE, axis=0)
    ratios = np.concatenate([ratio[picked], sensitive_ratio])
    return (np.concatenate([obs, bad]), np.concatenate([ks, [ERR_NONFINITE_INPUT] * NONFINITE]),
            np.concatenate([actions.astype(np.float32), safe]), float(ratios.min()) if len(ratios) else float("inf"))


def catches(policy: PiecewiseLinearPolicy, obs: np.ndarray, fused: bool = False) -> list[list[str]]:
    """For each vector, the variants (``variants(fused)``) whose arithmetic changes its bits (for the header's comment)."""
    mask = _changed(policy, np.asarray(obs, F32), fused)
    names = list(variants(fused))
    return [[names[j] for j in np.nonzero(row)[0]] for row in mask]


def hex_bits(a: np.ndarray) -> list[list[str]]:
    return [[f"0x{int(v):08x}u" for v in row] for row in np.ascontiguousarray(a, F32).view(U32)]


def obs_literal(x: float, decimal: bool, names: CNames) -> str:
    """An observation's literal; NaN and +-Inf as the header's own macros (builtins where the
    compiler has them, <math.h> elsewhere)."""
    f = np.float32(x)
    if np.isnan(f):
        return f"{names.macro}_SELFTEST_NAN"
    if np.isinf(f):
        return f"{'-' if f < 0 else ''}{names.macro}_SELFTEST_INF"
    return cgen.c_value_literal(f, decimal=decimal)


def render(policy: PiecewiseLinearPolicy, name: str, fused: bool = False) -> str:
    """The text of NAME_selftest.h (``fused``: of an --fma header, its bits the fused ones)."""
    names = CNames(name)
    obs, ks, actions, min_ratio = vectors(policy, fused=fused)
    bit_actions, _, bit_logits = c_bits(policy, obs, fused=fused)
    regular = len(obs) - NONFINITE - min(SENSITIVE, len(obs) - NONFINITE)
    caught = catches(policy, obs[regular:len(obs) - NONFINITE], fused)
    return cgen.render_template(
        "selftest.h.j2", name=names.prefix, NAME=names.macro, version=__version__, sha256=policy.source_sha256,
        count=len(obs), margin_factor=f"{MARGIN_FACTOR:g}", min_ratio=f"{min_ratio:.3g}",
        tolerance=cgen.c_decimal_literal(np.float32(TOLERANCE)), tolerance_text=f"{TOLERANCE:g}",
        obs={mode: [[obs_literal(x, mode == "dec", names) for x in row] for row in obs] for mode in ("hex", "dec")},
        ks=[int(k) for k in ks],
        actions={mode: [[cgen.c_value_literal(x, decimal=mode == "dec") for x in row] for row in actions]
                 for mode in ("hex", "dec")},
        action_bits=hex_bits(bit_actions), logit_bits=hex_bits(bit_logits),
        regular=regular, sensitive=len(caught), nonfinite=NONFINITE, fused=fused,
        caught=[{"index": regular + i, "lines": textwrap.wrap("; ".join(c) or "none found", 88)}
                for i, c in enumerate(caught)],
    )
