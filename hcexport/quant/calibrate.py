"""Calibration: the scales of the integer controller, chosen to keep the sub-policy choice.

    calibrate(policy, observations)      -> QuantizedPolicy   (hcexport.quant.scheme)
    error_bound(policy, qp, obs)         -> Comparison        (per-logit bound, flips explained)
    report(policy, qp, {"visited": ...}) -> QuantReport       (agreement, margins, every flip)

What is fixed (the scheme; no search):

* Observation scales: s_i = 2^-f_i, f_i the largest integer with 2 R_i 2^f_i <= 32767, where
  R_i = max(|min_i|, |max_i|) of the training ranges (``policy.ranges``): the int16 grid covers
  at least twice the trained range, less than four times (beyond it the feature saturates).
  A feature whose range is 0 wide at c != 0 follows the same rule (R_i = |c|); one that sits
  at 0 (R_i = 0) gets f_i = 14 (the grid covers [-2, 2]): a documented fallback, not an error.
* Activation scales: per hidden unit j, out_scale_j = 2 A_j / 32767 with A_j the largest
  float64 activation of unit j over the calibration set (the given observations plus 4,000
  uniform draws inside the training ranges, seeded); a unit that never activates there gets
  the largest A of its layer. The requantisation multiplier M_j (Q31) and shift are those of
  acc_scale_j / out_scale_j, and out_scale_j is then redefined from the rounded multiplier, so
  the multiplier adds no error of its own. Saturation needs twice the largest activation seen.
  A layer's channels share the shift of its largest multiplier wherever that leaves every M_j
  at least 2^16 (``quantize_multipliers``; the C then stores one shift for the layer: 3 bytes
  instead of 136 for the bundled gates), else each channel has its own.
* Weight scales: per output channel, acc_scale_j = max_i |W[j, i] in_scale_i| / 127: each
  layer's weights are quantised after folding in its inputs' scales, so one int8 step is the
  same share of every input's largest contribution. The bias is round(b_j / acc_scale_j)
  (acc_scale_j is raised if the bias would not fit ``scheme.bias_limit``).
* The logits share one scale s_L = max_j acc_scale_j (times 1 + 2^-30, so every M_j < 1):
  logit j is requantised by M_j = acc_scale_j / s_L, and the real value of one accumulator
  unit of row j is redefined as M_j' s_L (M_j' the rounded multiplier), part of that row's
  weight error.
* The sub-policy stage: C_q = round(C s_i 2^-16 2^P) per unit of obs32 (the fine grid),
  B_q = round(b 2^P), P the largest with every row's sum of |C_q| <= 2^31 - 1, |B_q| <= 2^62
  and P <= 62 (refused if P < 20).

What is searched (what calibration optimises): how each layer's weights are rounded to int8,
to keep the float policy's sub-policy choice. Three candidates:

* "nearest": round to nearest;
* "gptq": GPTQ's error feedback: quantise one input column at a time (in order of decreasing
  input energy) and push each column's rounding error onto the columns not yet quantised,
  through the inverse of H = X^T X + damping (1 % of its mean diagonal), X the layer's integer
  inputs on the calibration set (those the already-quantised layers below give), so that the
  layer's outputs on that set move least in the least-squares sense;
* "gptq-margin": the same with H = X^T D X, D = 1 / (m + m_med / 20) per observation, m its
  float top-2 logit margin and m_med the median: observations near a sub-policy boundary, where
  a small error flips the choice, weigh most.

Kept: the candidate whose integer choice agrees with the float64 reference's on the most of the
given observations, then (to break a tie) on the most random draws, then the first listed. The
calibration set and the scores are recorded in ``QuantizedPolicy.calibration``.

The bound (``error_bound``): for each observation and logit, E with |z_q - z| <= E, z the float64
logits of the float policy and z_q the integer logit times s_L. Layer by layer, with h the
float64 activations of the float policy, h' the integer activations times their scales and
e >= |h' - h| (elementwise):

    acc_j * acc_scale_j - y_j = sum_i (W'_ji - W_ji) h_i + (b'_j - b_j) + sum_i W'_ji (h'_i - h_i)

where W' = w_q acc_scale / in_scale and b' = b_q acc_scale are the real values of the integer
weights. The first two terms (D_j) are computed exactly from h; the last is bounded by
P_j = sum_i |W'_ji| e_i. The requantisation rounds once in SRDHM and once in RDBP: at most
(1/2 + 2^-(shift+1)) output units, r_j in real units. So the requantised output times its scale
lies in y + D +- (P + r), and e' is the largest distance from ReLU(y) of the clamp of that
interval to [0, 32767 out_scale] (for the logits, no clamp: |D| + P + r).
At the input, e_i = |obs_q[i] s_i - obs_i| exactly (rounding and saturation). A slack of 2^-40
times the magnitudes covers float64's own rounding. A flip (k_q != k) is explained when the
float margin z[k] - z[k_q] <= E[k] + E[k_q]; with a valid bound every flip is, and the report
also counts logits with |z_q - z| > E, which must be 0.

The bound, the agreement report and the action bound are hcexport.quant.agreement's (offered here too).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy, as_batch
from hcexport.quant import scheme
from hcexport.quant.agreement import Comparison as Comparison
from hcexport.quant.agreement import QuantReport as QuantReport
from hcexport.quant.agreement import SetReport as SetReport
from hcexport.quant.agreement import action_error_bound as action_error_bound
from hcexport.quant.agreement import error_bound as error_bound
from hcexport.quant.agreement import margins
from hcexport.quant.agreement import report as report
from hcexport.quant.agreement import tanh_error as tanh_error
from hcexport.quant.scheme import QuantizedPolicy, QuantLayer

OBS_HEADROOM = 2.0
"""The int16 observation grid covers this many times the trained range (at least)."""
ACT_HEADROOM = 2.0
"""Hidden activations saturate at this many times the largest one seen in calibration."""
ZERO_RANGE_SHIFT = 14
"""f_i of a feature whose training range is [0, 0]: the grid covers [-2, 2]."""
RANDOM_DRAWS = 4000
ROUNDINGS = ("nearest", "gptq", "gptq-margin")


# -- float64 forward -------------------------------------------------------------------------

def float_forward(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(pre-activations y, activations h) of every layer, float64, from float32 inputs and
    weights (the last layer's y = h is the logits; reference.gate_forward computes the same)."""
    h = as_batch(obs, policy.obs_dim).astype(np.float64)
    ys, hs = [], []
    for i, layer in enumerate(policy.gate):
        y = h @ layer.weight.astype(np.float64).T + layer.bias.astype(np.float64)
        h = np.maximum(y, 0.0) if i < len(policy.gate) - 1 else y
        ys.append(y)
        hs.append(h)
    return ys, hs


# -- scales ----------------------------------------------------------------------------------

def obs_shifts(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """f_i per feature from the training ranges (see the module docstring)."""
    r = policy.need_ranges("the int8 target (its observation scales)")
    big = np.maximum(np.abs(r.min.astype(np.float64)), np.abs(r.max.astype(np.float64)))
    f = np.empty(policy.obs_dim, np.int64)
    for i, v in enumerate(big.tolist()):
        f[i] = ZERO_RANGE_SHIFT if v == 0 else math.floor(math.log2(scheme.OBS_Q_MAX / (OBS_HEADROOM * v)))
        while f[i] > -100 and OBS_HEADROOM * v * 2.0 ** float(f[i]) > scheme.OBS_Q_MAX:
            f[i] -= 1  # log2's rounding at an exact power of two
    if (f < -100).any() or (f > 100).any():
        raise BadInput("a training range is too wide or too narrow for a float32 power-of-two scale")
    return f


def quantize_multiplier(m: float) -> tuple[int, int]:
    """(M, shift) with M 2^-31 2^-shift ~ m, M in [2^30, 2^31) and 0 <= shift <= 31 (TFLite's
    QuantizeMultiplier for m < 1); m >= 1 is capped at (2^31 - 1) 2^-31, m below 2^-32 keeps
    shift 31 and a smaller M (at least 1)."""
    if not m > 0 or not math.isfinite(m):
        raise BadInput(f"requantisation multiplier {m!r} is not a positive finite number")
    if m >= 1.0:
        return scheme.INT32_MAX, 0
    mant, exp = math.frexp(m)  # m = mant 2^exp, mant in [0.5, 1)
    shift = -exp
    q = round(mant * 2.0**31)
    if q == 2**31:
        q, shift = 2**30, shift - 1
    if shift < 0:
        return scheme.INT32_MAX, 0
    if shift > 31:
        q = max(1, round(m * 2.0**62))
        shift = 31
    return int(q), int(shift)


def quantize_multipliers(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Multipliers for one layer's channels with one shared shift where that keeps every M at
    least 2^16 (the shift of the largest m; the C then stores a single shift for the layer),
    else ``quantize_multiplier`` per channel."""
    m = np.asarray(m, np.float64)
    _, shift = quantize_multiplier(float(m.max()))
    mult = np.round(m * 2.0 ** (31 + shift))
    if (mult >= 2**16).all() and (mult <= scheme.INT32_MAX).all():
        return mult.astype(np.int64), np.full(len(m), shift, np.int64)
    pairs = [quantize_multiplier(float(v)) for v in m]
    return np.array([a for a, _ in pairs], np.int64), np.array([b for _, b in pairs], np.int64)


def real_multiplier(mult: np.ndarray, shift: np.ndarray) -> np.ndarray:
    return np.asarray(mult, np.float64) * np.ldexp(1.0, -31 - np.asarray(shift, np.int64))


# -- rounding --------------------------------------------------------------------------------

def _round_nearest(w: np.ndarray) -> np.ndarray:
    return np.clip(np.round(w), -scheme.WEIGHT_Q_MAX, scheme.WEIGHT_Q_MAX)


def _round_gptq(w: np.ndarray, x: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """Integer weights for w [out, in] (already in integer units) that keep w @ x.T on the
    calibration inputs x [N, in]: GPTQ's column-by-column rounding with error feedback."""
    xw = x if weights is None else x * np.sqrt(weights)[:, None]
    h = xw.T @ xw
    diag = np.diag(h).copy()
    dead = diag <= 0
    w = w.copy()
    w[:, dead] = 0.0
    h[dead, dead] = 1.0
    h += 0.01 * max(float(np.mean(np.diag(h))), 1e-30) * np.eye(len(h))
    order = np.argsort(-diag, kind="stable")
    h = h[np.ix_(order, order)]
    w = w[:, order]
    u = np.linalg.cholesky(np.linalg.inv(h)).T  # upper: H^-1 = U^T U
    q = np.zeros_like(w)
    for i in range(w.shape[1]):
        q[:, i] = _round_nearest(w[:, i])
        err = (w[:, i] - q[:, i]) / u[i, i]
        w[:, i + 1:] -= err[:, None] * u[i, i + 1:][None, :]
    out = np.empty_like(q)
    out[:, order] = q
    return out


def _layer_scales(w_real: np.ndarray, bias: np.ndarray, index: int) -> np.ndarray:
    """acc_scale per output channel: max |w_real| / 127, raised so the bias fits."""
    limit = scheme.bias_limit(w_real.shape[1])
    if limit <= 0:
        raise BadInput(f"gate layer {index} has {w_real.shape[1]} inputs: its int32 accumulator could overflow "
                       "(the int8 target takes at most 515 inputs per layer)")
    s = np.max(np.abs(w_real), axis=1) / scheme.WEIGHT_Q_MAX
    s = np.maximum(s, np.abs(bias) / limit)
    s = np.where(s > 0, s, 1.0)  # an all-zero row with a zero bias: any scale
    if not np.isfinite(s).all() or (s < 2.0**-1000).any():
        raise BadInput(f"gate layer {index} has weight scales float64 cannot hold")
    return s


@dataclass(frozen=True)
class _Candidate:
    rounding: str
    per_layer: tuple[str, ...]


def build(policy: PiecewiseLinearPolicy, calib: np.ndarray, rounding: str = "nearest",
          weights: np.ndarray | None = None) -> QuantizedPolicy:
    """The QuantizedPolicy with the fixed scales of the module docstring and every layer's
    weights rounded by ``rounding`` (one of ROUNDINGS), measured on ``calib`` (float32 [N, n]);
    ``weights`` [N] are the per-observation weights of "gptq-margin"."""
    if rounding not in ROUNDINGS:
        raise BadInput(f"rounding {rounding!r} is not one of {', '.join(ROUNDINGS)}")
    f = obs_shifts(policy)
    in_scale = np.ldexp(1.0, -f)
    _, acts = float_forward(policy, calib)
    x_q = scheme.quantize(f, calib).astype(np.float64)  # the integer inputs of layer 0
    layers: list[QuantLayer] = []
    last = len(policy.gate) - 1
    for index, layer in enumerate(policy.gate):
        w_real = layer.weight.astype(np.float64) * in_scale[None, :]  # real per input unit
        b = layer.bias.astype(np.float64)
        acc_scale = _layer_scales(w_real, b, index)
        if index == last:
            s_l = float(acc_scale.max()) * (1.0 + 2.0**-30)
            mult, shift = quantize_multipliers(acc_scale / s_l)
            m_real = real_multiplier(mult, shift)
        w_int = w_real / acc_scale[:, None]
        if rounding == "nearest":
            w_q = _round_nearest(w_int)
        else:
            w_q = _round_gptq(w_int, x_q, weights if rounding == "gptq-margin" else None)
        b_q = np.round(b / acc_scale)
        if index == last:
            acc_scale = m_real * s_l
            out_scale = np.full(layer.out_dim, s_l)
        else:
            a = acts[index].max(axis=0)
            a = np.where(a > 0, a, a.max() if a.max() > 0 else 1.0)
            want = ACT_HEADROOM * a / scheme.ACT_Q_MAX
            mult, shift = quantize_multipliers(acc_scale / want)
            out_scale = acc_scale / real_multiplier(mult, shift)
        ql = QuantLayer(weight=w_q.astype(np.int8), bias=b_q.astype(np.int32), multiplier=mult, shift=shift,
                        relu=index != last, acc_scale=acc_scale, out_scale=out_scale)
        layers.append(ql)
        if index != last:
            acc = x_q.astype(np.int64) @ ql.weight.astype(np.int64).T + ql.bias.astype(np.int64)
            x_q = np.clip(scheme.requantize(acc, ql.multiplier.astype(np.int64), ql.shift.astype(np.int64)),
                          0, scheme.ACT_Q_MAX).astype(np.float64)
            in_scale = out_scale
    coef, bias, p = _subpolicy_stage(policy, f)
    mid, scale, safe_q = _action_map(policy)
    return QuantizedPolicy(precision="int8", obs_shift=f, layers=tuple(layers), coefficients=coef, bias=bias,
                           pre_frac=p, tanh=scheme.tanh_table(), action_mid=mid, action_scale=scale,
                           safe_action=policy.safe_action, safe_action_q=safe_q,
                           source_sha256=policy.source_sha256, calibration={"rounding": rounding})


def _subpolicy_stage(policy: PiecewiseLinearPolicy, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(C_q, B_q, P): the coefficients per unit of obs32 (2^-(f_i + 16)) and the bias in Q(P),
    P the largest in [20, 62] that keeps every row's sum of |C_q| <= 2^31 - 1 and |B_q| <= 2^62
    (the int64 accumulator's proof, hcexport.quant.scheme)."""
    c = policy.coefficients.astype(np.float64) * np.ldexp(1.0, -(f + scheme.OBS_FINE_BITS))[None, None, :]
    b = policy.bias.astype(np.float64)
    p = 62
    rmax, bmax = float(np.abs(c).sum(axis=2).max(initial=0.0)), float(np.abs(b).max(initial=0.0))
    if rmax > 0:
        p = min(p, math.floor(math.log2(scheme.INT32_MAX / rmax)))
    if bmax > 0:
        p = min(p, math.floor(math.log2(2.0**62 / bmax)))
    while p >= scheme.TANH_IN_FRAC and (np.abs(np.round(c * 2.0**p)).sum(axis=2).max(initial=0) > scheme.INT32_MAX
                                        or np.round(np.abs(b) * 2.0**p).max(initial=0) > 2.0**62):
        p -= 1
    if p < scheme.TANH_IN_FRAC:
        raise BadInput(f"the sub-policy coefficients or bias are too large for Q{scheme.TANH_IN_FRAC} "
                       f"pre-activations in int64 (largest row sum of |coefficient x obs32 scale| {rmax:.3g}, "
                       f"|bias| {bmax:.3g})")
    coef = np.round(c * 2.0**p).astype(np.int64)
    bias = np.round(b * 2.0**p).astype(np.int64)
    return coef.astype(np.int32), bias, int(p)


def _action_map(policy: PiecewiseLinearPolicy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo = policy.action_low.astype(np.float64)
    hi = policy.action_high.astype(np.float64)
    mid = ((lo + hi) / 2.0).astype(np.float32)
    scale = ((hi - lo) / 2.0 * 2.0**-scheme.ACTION_FRAC).astype(np.float32)
    safe = policy.safe_action.astype(np.float64)
    safe_q = np.clip(np.round((safe - mid) / scale.astype(np.float64)), -scheme.ACT_Q_MAX, scheme.ACT_Q_MAX)
    return mid, scale, safe_q.astype(np.int16)


def calibration_set(policy: PiecewiseLinearPolicy, observations: np.ndarray, seed: int = 0) -> np.ndarray:
    """The given observations, then RANDOM_DRAWS uniform ones inside the training ranges."""
    r = policy.need_ranges("calibration")
    obs = as_batch(observations, policy.obs_dim)
    if not np.isfinite(obs).all():
        raise BadInput("calibration observations must be finite")
    rng = np.random.default_rng(seed)
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    draws = (lo + rng.random((RANDOM_DRAWS, policy.obs_dim)) * (hi - lo)).astype(np.float32)
    return np.concatenate([obs, draws])


def calibrate(policy: PiecewiseLinearPolicy, observations: np.ndarray, seed: int = 0,
              roundings: tuple[str, ...] = ROUNDINGS) -> QuantizedPolicy:
    """The integer controller for ``policy``, its scales from the training ranges and
    ``observations`` (float32 [N, n], say the visited states of deterministic episodes); see
    the module docstring for what is fixed and what is searched."""
    policy.need_ranges("the int8 target (calibration)")
    obs = as_batch(observations, policy.obs_dim)
    calib = calibration_set(policy, obs, seed)
    _, acts = float_forward(policy, calib)
    k_float = np.argmax(acts[-1], axis=1)
    m = margins(acts[-1])
    finite = np.isfinite(m)
    med = float(np.median(m[finite])) if finite.any() else 1.0
    weights = 1.0 / (np.where(finite, m, med) + 0.05 * med + 1e-30)
    best: tuple | None = None
    scores = {}
    for rounding in roundings:
        qp = build(policy, calib, rounding, weights)
        _, k = scheme.act_q(qp, scheme.quantize_obs(qp, calib))
        same = k == k_float
        score = (int(same[:len(obs)].sum()), int(same[len(obs):].sum()))
        scores[rounding] = {"given": score[0], "random": score[1]}
        if best is None or score > best[0]:
            best = (score, qp)
    assert best is not None
    qp = best[1]
    info = {"rounding": qp.calibration["rounding"], "observations": int(len(obs)), "random_draws": RANDOM_DRAWS,
            "seed": seed, "agreement": scores}
    return guarded(dataclasses.replace(qp, calibration=info), policy)


def guarded(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy) -> QuantizedPolicy:
    """``qp`` with the float policy's range guard: its training ranges when ``policy.range_guard``
    (compile --range-guard safe), else none. The guard is the float policy's (the manifest
    records it); the integer controller applies it at NAME_act's float edge."""
    if not policy.range_guard:
        return dataclasses.replace(qp, range_min=None, range_max=None)
    r = policy.need_ranges("--range-guard safe")
    return dataclasses.replace(qp, range_min=r.min, range_max=r.max)
