"""NAME_selftest.h of an int8 artifact: vectors whose integer bits the firmware checks at start-up.

For each vector the self-test pins what hcexport.quant.scheme (numpy-int8, which the fixed-point C
matches bit for bit) computes: NAME_act's code and float action bits, and, on the observation's
integer grid, every int32 gate logit (NAME_logits_q of NAME_quantize_obs) and every int16 action_q
(NAME_act_q32 of NAME_quantize_obs32). Integer arithmetic is exact, so every correct build gives
these bits; a build that computes anything else (a changed rounding constant, a weight off by one,
another tanh interpolation) fails, naming the vector, the output and the element.

Of the COUNT vectors, the first are drawn uniformly in the training ranges (with the range guard
on, every other one mostly outside them, so that the guard's code and safe action are pinned
too) and spread over the sub-policies the integers choose; the next SENSITIVE are chosen from
CANDIDATES in the training ranges, half of them with one feature moved onto a negative half-unit
tie of the gate's grid, so that each variant of ``VARIANTS`` changes their bits: gemmlowp's
rounding rules replaced by plausible others, the tanh table read without its rounding, the float
edge truncating. The last two hold +Inf (middle element) and NaN (last element).
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable

import numpy as np

from hcexport import __version__
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.targets.c import generate as cgen
from hcexport.targets.c import selftest_header as floatst
from hcexport.targets.c.names import CNames

COUNT = 32
NONFINITE = 2
SENSITIVE = 14
CANDIDATES = 4096
TEMPLATE = "selftest_q.h.j2"
OUTPUTS = ("k", "action", "logit", "reference", "action_q")
"""The self-test's output names, in the order of their codes (as the float self-test's, which
alone reports "reference", and "action_q")."""

I64 = np.int64


def expected(qp: QuantizedPolicy, obs: np.ndarray) -> dict[str, np.ndarray]:
    """What the C returns for float32 observations: NAME_act's k and action (float32), and on the
    grid NAME_quantize_obs32 gives (all zeros for a non-finite row, as the C's edge writes), the
    int32 logits and int16 action_q."""
    x = np.ascontiguousarray(np.asarray(obs, np.float32).reshape(-1, qp.obs_dim))
    action, k = scheme.act(qp, x)
    obs32 = scheme.quantize_obs32(qp, x)
    obs32[scheme.nonfinite_rows(x)] = 0
    action_q, _ = scheme.act_q32(qp, obs32)
    _, logits = scheme.gate_q(qp, scheme.gate_input(obs32))
    return {"k": k, "action": action, "logits": logits.astype(np.int32), "action_q": action_q}


# -- other arithmetic a build could run, each checked where it acts ------------------------------

def _srdhm_half_up(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SaturatingRoundingDoublingHighMul with the positive nudge for negative products too."""
    ab = np.asarray(a, I64) * np.asarray(b, I64) + (1 << 30)
    return np.where(ab >= 0, ab >> 31, -((-ab) >> 31))


def _rdbp_ties_up(x: np.ndarray, e: np.ndarray | int) -> np.ndarray:
    """RoundingDivideByPOT without its (x < 0) term: negative ties rounded up, not away from zero."""
    x, e = np.asarray(x, I64), np.asarray(e, I64)
    mask = (I64(1) << e) - 1
    return (x >> e) + ((x & mask) > (mask >> 1)).astype(I64)


def _tanh_truncating(qp: QuantizedPolicy, u: np.ndarray) -> np.ndarray:
    """The tanh table's interpolation without its + 2^13 (truncating, not rounding)."""
    m = np.abs(np.asarray(u, I64))
    inside = m < scheme.TANH_LIMIT << scheme.TANH_IN_FRAC
    mc = np.where(inside, m, 0)
    i, f = mc >> scheme.TANH_STEP_BITS, mc & ((1 << scheme.TANH_STEP_BITS) - 1)
    table = qp.tanh.astype(I64)
    t = table[i] + (((table[np.minimum(i + 1, scheme.TANH_ENTRIES - 1)] - table[i]) * f) >> scheme.TANH_STEP_BITS)
    t = np.where(inside, t, scheme.ACT_Q_MAX)
    return np.where(np.asarray(u) < 0, -t, t)


def _layers(qp: QuantizedPolicy, obs_q: np.ndarray, srdhm: Callable = scheme.saturating_rounding_doubling_high_mul,
            rdbp: Callable = scheme.rounding_divide_by_pot) -> list[np.ndarray]:
    """Each layer's output from the true input of that layer, with the given primitives: where a
    primitive changes a layer's output, the bits after it change (a changed hidden activation
    reaches the logits through nonzero weights)."""
    h_true = [obs_q.astype(I64)] + scheme.gate_q(qp, obs_q)[0]
    out = []
    for layer, h in zip(qp.layers, h_true):
        acc = h @ layer.weight.astype(I64).T + layer.bias.astype(I64)
        r = rdbp(srdhm(acc, layer.multiplier.astype(I64)), layer.shift.astype(I64))
        out.append(np.clip(r, 0, scheme.ACT_Q_MAX) if layer.relu else r)
    return out


def _pre(qp: QuantizedPolicy, obs32: np.ndarray, rdbp: Callable) -> np.ndarray:
    """The Q20 pre-activations of the sub-policy the integers choose, with ``rdbp`` for RDBP64."""
    _, k = scheme.act_q32(qp, obs32)
    c = qp.coefficients.astype(I64)[k]
    acc = np.einsum("ban,bn->ba", c, obs32.astype(I64)) + qp.bias.astype(I64)
    limit = scheme.TANH_LIMIT << scheme.TANH_IN_FRAC
    return np.clip(rdbp(acc, qp.pre_frac - scheme.TANH_IN_FRAC), -limit, limit)


def _changed_by(qp: QuantizedPolicy, x: np.ndarray) -> dict[str, np.ndarray]:
    """bool [N] per variant: whether it changes some output bit of each (finite) observation."""
    obs32 = scheme.quantize_obs32(qp, x).astype(I64)
    obs_q = scheme.gate_input(obs32)
    true = _layers(qp, obs_q)

    def layers_differ(**kw) -> np.ndarray:
        return np.any([(a != b).any(axis=1) for a, b in zip(_layers(qp, obs_q, **kw), true)], axis=0)

    u = _pre(qp, obs32, scheme.rounding_divide_by_pot)
    tanh = scheme.tanh_q15(qp, u)
    inv = np.ldexp(np.float32(1.0), qp.obs_shift.astype(np.int32) + scheme.OBS_FINE_BITS).astype(np.float32)
    truncated = np.trunc(np.clip(x * inv, -np.float32(scheme.OBS32_MAX), np.float32(scheme.OBS32_MAX))).astype(I64)
    act_true = scheme.act_q32(qp, obs32)[0]
    return {
        "SRDHM's nudge for negative products": layers_differ(srdhm=_srdhm_half_up),
        "RDBP's negative ties in the gate": layers_differ(rdbp=_rdbp_ties_up),
        "RDBP's negative ties on the gate's input": (np.clip(_rdbp_ties_up(obs32, scheme.OBS_FINE_BITS), -32768, 32767)
                                                    != obs_q).any(axis=1),
        "RDBP's negative ties in the sub-policy": (scheme.tanh_q15(qp, _pre(qp, obs32, _rdbp_ties_up)) != tanh).any(axis=1),
        "the tanh interpolation truncating": (_tanh_truncating(qp, u) != tanh).any(axis=1),
        "the float edge truncating": (scheme.act_q32(qp, truncated)[0] != act_true).any(axis=1)
                                     | (scheme.gate_q(qp, scheme.gate_input(truncated))[1]
                                        != scheme.gate_q(qp, obs_q)[1]).any(axis=1),
    }


def _candidates(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy, rng: np.random.Generator) -> np.ndarray:
    """CANDIDATES observations in the training ranges; in every other one, one feature (in turn)
    moved onto the negative half-unit tie of the gate's grid nearest it, where that lies in range."""
    r = policy.need_ranges("the int8 self-test")
    x = np.clip(rng.uniform(r.min.astype(np.float64), r.max.astype(np.float64), (CANDIDATES, qp.obs_dim))
                .astype(np.float32), r.min, r.max)
    for j in range(0, CANDIDATES, 2):
        i = (j // 2) % qp.obs_dim
        unit = np.ldexp(1.0, -int(qp.obs_shift[i]))  # one unit of obs_q[i]
        tie = (np.floor(float(x[j, i]) / unit) + 0.5) * unit  # exactly a float32: an odd multiple of unit / 2
        if tie < 0 and r.min[i] <= tie <= r.max[i]:
            x[j, i] = np.float32(tie)
    return x


def _k(qp: QuantizedPolicy, x: np.ndarray) -> np.ndarray:
    """The sub-policy the integers choose for finite float32 observations, before any range guard."""
    return scheme.act_q32(qp, scheme.quantize_obs32(qp, x))[1]


def _int_literal(v: int) -> str:
    """An int32 as a C literal (INT32_MIN, which no plain literal is, as an expression)."""
    return "(-2147483647 - 1)" if v == -(2**31) else str(v)


def vectors(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy,
            seed: int = 0) -> tuple[np.ndarray, list[list[str]], list[str]]:
    """(obs float32 [COUNT, n], for each sensitive vector the variants that change its bits, the
    variants that change no candidate's bits)."""
    rng = np.random.default_rng(seed)
    r = policy.need_ranges("the int8 self-test")
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    regular = np.clip(rng.uniform(lo, hi, (64 * COUNT, qp.obs_dim)).astype(np.float32), r.min, r.max)
    if policy.range_guard:  # every other one mostly outside: the guard's code and safe action
        regular[1::2] = rng.uniform(lo - (hi - lo), hi + (hi - lo), (32 * COUNT, qp.obs_dim)).astype(np.float32)
    cand = _candidates(qp, policy, np.random.default_rng([seed, 1]))
    changed = _changed_by(qp, cand)
    mask = np.stack(list(changed.values()), axis=1)
    sensitive = floatst.cover(mask, _k(qp, cand), qp.num_subpolicies, SENSITIVE)
    names = list(changed)
    caught = [[names[v] for v in np.nonzero(mask[i])[0]] for i in sensitive]
    picked = floatst.spread(_k(qp, regular), qp.num_subpolicies, COUNT - NONFINITE - len(sensitive))
    bad = np.zeros((NONFINITE, qp.obs_dim), np.float32)
    bad[0, qp.obs_dim // 2] = np.inf
    bad[1, qp.obs_dim - 1] = np.nan
    missed = [n for n, m in changed.items() if not m.any()]
    return np.concatenate([regular[picked], cand[sensitive], bad]), caught, missed


def render(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy, name: str) -> str:
    """The text of an int8 artifact's NAME_selftest.h."""
    names = CNames(name)
    obs, caught, missed = vectors(qp, policy)
    e = expected(qp, obs)
    regular = len(obs) - NONFINITE - len(caught)
    return cgen.render_template(
        TEMPLATE, name=names.prefix, NAME=names.macro, version=__version__,
        sha256=qp.source_sha256 or policy.source_sha256, count=len(obs), outputs=list(OUTPUTS),
        obs={mode: [[floatst.obs_literal(x, mode == "dec", names) for x in row] for row in obs] for mode in ("hex", "dec")},
        ks=[int(k) for k in e["k"]], action_bits=floatst.hex_bits(e["action"]),
        logits=[[_int_literal(int(v)) for v in row] for row in e["logits"]],
        action_q=[[str(int(v)) for v in row] for row in e["action_q"]],
        regular=regular, sensitive=len(caught), nonfinite=NONFINITE, guard=policy.range_guard, candidates=CANDIDATES,
        caught=[{"index": regular + i, "lines": textwrap.wrap("; ".join(c) or "none found", 88)}
                for i, c in enumerate(caught)],
        missed=textwrap.wrap("; ".join(missed), 88),
    )
