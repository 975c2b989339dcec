"""The integer controller: every operation of one step, in numpy integers, as the C does it.

A ``QuantizedPolicy`` (made by hcexport.quant.calibrate) holds only integers for the step, plus
float64 scales that say what the integers mean (for the bounds and the edges, never for the
arithmetic). ``act_q`` is the reference that c_runtime/hc_runtime_q.h reproduces bit for bit:
every intermediate is held in int64 numpy arrays whose values are those of the C's int32 or
int64 variables (the ranges below prove that the C never overflows).

The step, for one observation, with n features, widths d_0 = n, d_1, ..., d_L = d_G:

1. Observation, on two grids of one feature i (power-of-two scales):
       fine (int32, the sub-policy stage): x_i = obs32[i] * 2^-(f_i + 16)
       gate (int16):                       obs_q[i] = clamp(RDBP(obs32[i], 16), -32768, 32767),
                                           x_i ~ obs_q[i] * s_i, s_i = 2^-f_i
   NAME_act_q32 takes any int32 obs32; NAME_act_q takes any int16 obs_q and is NAME_act_q32 of
   obs32 = obs_q * 2^16 (whose gate input is obs_q itself). The edge (``quantize_obs32``,
   NAME_act) computes y = float32(obs[i]) * 2^(f_i + 16), exact in float32 (a power of two),
   saturates it to [-OBS32_MAX, OBS32_MAX] (OBS32_MAX = 32767 * 2^16, exact in float32) and
   rounds half away from zero; ``quantize_obs`` (NAME_quantize_obs) is the gate's obs_q of that,
   in [-32767, 32767]. The fine grid keeps the float32 observation to 2^-(f_i + 17) (for the
   bundled walker, 16 bits finer than the gate's), so the sub-policy stage does not add the
   gate's input rounding to every action: measured on the walker, that rounding alone was the
   largest source of closed-loop error.

2. Gate layer l = 0 .. L-1 (int8 weights W_q [d_{l+1}, d_l], int32 bias b_q):
       acc_j = b_q[j] + sum_i W_q[j, i] * h_q[i]                     (int32)
   with h_q = obs_q for l = 0, else the int16 activations of layer l - 1. Proof of no
   overflow: |W_q| <= 127, |h_q| <= 32768 (any int16) and calibration keeps
   |b_q[j]| <= 2^31 - 1 - d_l * 127 * 32768 (``bias_limit``; it refuses a layer where that
   is impossible, d_l > 515), so |acc_j| <= 2^31 - 1.

   Requantisation, exactly TFLite Micro's / CMSIS-NN's MultiplyByQuantizedMultiplier with a
   right shift (gemmlowp's two primitives):
       r_j = RoundingDivideByPOT(SaturatingRoundingDoublingHighMul(acc_j, M_j), shift_j)
   with M_j an int32 in (0, 2^31) (Q31: the real multiplier is M_j 2^-31 2^-shift_j < 1) and
   0 <= shift_j <= 31 (one shift for all of a layer's channels where calibration can):
       SRDHM(a, b) = (a * b + (a * b >= 0 ? 2^30 : 1 - 2^30)) / 2^31, division truncating
                     toward zero, in int64; INT32_MAX for a = b = INT32_MIN
       RDBP(x, e)  = (x >> e) + ((x & (2^e - 1)) > ((2^e - 1) >> 1) + (x < 0) ? 1 : 0),
                     ">>" rounding toward minus infinity (round half away from zero overall)
   Hidden layers (ReLU): h_q[j] = min(max(r_j, 0), 32767) (int16, zero point 0: ReLU and
   saturation in one clamp). The last layer: logits_q[j] = r_j (int32, no clamp; |r_j| <=
   |acc_j|, since M_j 2^-31 2^-shift_j < 1).

3. The choice: k = the first j with logits_q[j] maximal (strict >: a later equal logit never
   wins). Calibration puts every logit on one common scale (one real value per unit), so the
   integers are comparable.

4. Sub-policy k (int32 coefficients C_q [d_G, |A|, n], int64 bias B_q [|A|], P fractional
   bits, the real coefficient being C_q 2^-P 2^(f_i + 16)):
       acc_a = B_q[a] + sum_i C_q[k, a, i] * obs32[i]                 (int64)
   Proof of no overflow: calibration keeps every row's sum_i |C_q[k, a, i]| <= 2^31 - 1 and
   |B_q| <= 2^62 (QuantizedPolicy refuses anything else), and |obs32[i]| <= 2^31, so every
   partial sum is at most 2^62 + (2^31 - 1) 2^31 < 2^63.
       u_a = clamp(RDBP64(acc_a, P - 20), -8 * 2^20, 8 * 2^20)       (int32, Q20: pre-activation)
   (P >= 20; RDBP64 is RDBP on int64 with 0 <= e <= 62.)

5. tanh in Q15, from a table of 513 int16 entries T[i] = min(round(tanh(i / 64) 2^15), 32767)
   (64 per unit on [0, 8]) with linear interpolation, odd by construction:
       m = |u_a|; if m >= 8 * 2^20: t = 32767, else
       i = m >> 14, f = m & (2^14 - 1), t = T[i] + (((T[i+1] - T[i]) * f + 2^13) >> 14)
       action_q[a] = u_a < 0 ? -t : t                                (int16, in [-32767, 32767])
   (T[i+1] - T[i] lies in [0, 512], so the product stays below 2^24.)

6. The action (``dequantize_action``, NAME_act): action[a] = mid[a] + scale[a] * action_q[a]
   in float32 (the product rounded once, then the sum), mid = float32((low + high) / 2) and
   scale = float32((high - low) / 2 * 2^-15): low + (tanh(pre) + 1) / 2 * (high - low) with
   tanh(pre) ~ action_q 2^-15.

Errors (as the float header where they apply): a non-finite observation element (NAME_act
only) gives k = ERR_NONFINITE_INPUT and the safe action; NAME_act_q has no error but NULL.
With the range guard on (compile --range-guard safe: ``range_min``/``range_max`` set), NAME_act
answers a finite observation with any feature outside [range_min, range_max] (the training
ranges, float32, compared as the float header compares them: not min <= x <= max) with
ERR_OUT_OF_RANGE and the safe action; the integer entry points (NAME_act_q, NAME_act_q32),
like NAME_logits_q and NAME_act_subpolicy_q, are not guarded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hcexport.errors import BadInput

PRECISIONS = ("int8",)
"""Precisions the integer target offers (int8 weights; activations int16)."""
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
OBS_Q_MAX = 32767
"""The edge gives obs_q in [-OBS_Q_MAX, OBS_Q_MAX] (symmetric); NAME_act_q takes any int16."""
OBS_FINE_BITS = 16
"""The sub-policy stage's grid (obs32) is 2^16 times finer than the gate's (obs_q)."""
OBS32_MAX = OBS_Q_MAX << OBS_FINE_BITS
"""The edge gives obs32 in [-OBS32_MAX, OBS32_MAX]; NAME_act_q32 takes any int32."""
IN_Q_ABS = 32768
"""The largest |input| of any gate layer (int16), as the overflow proofs use it."""
ACT_Q_MAX = 32767
"""Hidden activations lie in [0, ACT_Q_MAX] (int16, after ReLU)."""
WEIGHT_Q_MAX = 127
"""Weights lie in [-127, 127] (int8, symmetric)."""
TANH_IN_FRAC = 20
"""u, tanh's argument, is Q20 (int32)."""
TANH_STEP_BITS = 14
"""Table entries are 2^14 units of u apart: 64 per unit of the pre-activation."""
TANH_LIMIT = 8
"""tanh is tabulated on [0, 8]; beyond, t = 32767 (tanh(8) = 1 - 2.3e-7)."""
TANH_ENTRIES = TANH_LIMIT * (1 << (TANH_IN_FRAC - TANH_STEP_BITS)) + 1
ACTION_FRAC = 15
"""action_q is tanh(pre) in Q15."""
ERR_NONFINITE_INPUT = -1
ERR_NULL = -3
ERR_OUT_OF_RANGE = -6


def bias_limit(in_dim: int) -> int:
    """The largest |int32 bias| of a layer with ``in_dim`` int16 inputs that keeps its
    accumulator inside int32 for every input: 2^31 - 1 - in_dim * 127 * 32768 (negative when
    no bias fits: in_dim > 515)."""
    return INT32_MAX - in_dim * WEIGHT_Q_MAX * IN_Q_ABS


def tanh_table() -> np.ndarray:
    """int16 [513]: T[i] = min(round(tanh(i / 64) * 2^15), 32767), i = 0 .. 512."""
    x = np.arange(TANH_ENTRIES, dtype=np.float64) / (1 << (TANH_IN_FRAC - TANH_STEP_BITS))
    return np.minimum(np.round(np.tanh(x) * (1 << ACTION_FRAC)), ACT_Q_MAX).astype(np.int16)


def _frozen(a: np.ndarray, dtype: type) -> np.ndarray:
    out: np.ndarray = np.array(a, dtype=dtype, copy=True, order="C")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class QuantLayer:
    """One gate layer in integers, and the scales that say what its integers mean."""

    weight: np.ndarray
    """int8 [out, in]"""
    bias: np.ndarray
    """int32 [out], in accumulator units"""
    multiplier: np.ndarray
    """int32 [out], Q31 in (0, 2^31): [2^30, 2^31) with a shift of its own, at least 2^16 with a
    shared one"""
    shift: np.ndarray
    """int8 [out], the right shift, 0 .. 31 (often one value for every channel: see
    ``shift_count``)"""
    relu: bool
    """Hidden layer: clamp to [0, 32767] (int16). Last layer: int32 logits, no clamp."""
    acc_scale: np.ndarray
    """float64 [out]: the real value of one accumulator unit of output j."""
    out_scale: np.ndarray
    """float64 [out]: the real value of one output unit, acc_scale / (M 2^-31 2^-shift)."""

    def __post_init__(self) -> None:
        for name, dtype in (("weight", np.int8), ("bias", np.int32), ("multiplier", np.int32), ("shift", np.int8),
                            ("acc_scale", np.float64), ("out_scale", np.float64)):
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype))
        out, inp = self.weight.shape
        for name in ("bias", "multiplier", "shift", "acc_scale", "out_scale"):
            if getattr(self, name).shape != (out,):
                raise BadInput(f"quantised layer {name} has shape {getattr(self, name).shape}, expected ({out},)")
        if (self.weight == -128).any():
            raise BadInput("quantised weights must lie in [-127, 127]")
        if not ((self.multiplier >= 0).all() and (self.shift >= 0).all() and (self.shift <= 31).all()):
            raise BadInput("requantisation multipliers must be >= 0 and shifts in [0, 31]")
        if abs(self.bias.astype(np.int64)).max(initial=0) > bias_limit(inp):
            raise BadInput(f"a quantised bias of a {inp}-input layer leaves no room in the int32 accumulator")

    @property
    def in_dim(self) -> int:
        return int(self.weight.shape[1])

    @property
    def shift_count(self) -> int:
        """Shifts the C stores: one when every channel shares it, else one per channel."""
        return 1 if (self.shift == self.shift[0]).all() else self.out_dim

    @property
    def out_dim(self) -> int:
        return int(self.weight.shape[0])


@dataclass(frozen=True, eq=False)
class QuantizedPolicy:
    """Everything NAME_act_q needs, as integers, and the scales of its boundaries."""

    precision: str
    obs_shift: np.ndarray
    """int32 [n]: f_i: obs32[i] = round(obs[i] * 2^(f_i + 16)), obs_q[i] ~ obs[i] * 2^f_i."""
    layers: tuple[QuantLayer, ...]
    coefficients: np.ndarray
    """int32 [d_G, |A|, n]: C_q[k, a, i] = round(coefficients[k, a, i] * 2^-(f_i + 16) * 2^P),
    per unit of obs32[i]."""
    bias: np.ndarray
    """int64 [|A|]: B_q[a] = round(bias[a] * 2^P)."""
    pre_frac: int
    """P: the sub-policy accumulator is Q(P)."""
    tanh: np.ndarray
    """int16 [513]: tanh_table()."""
    action_mid: np.ndarray
    """float32 [|A|]: (low + high) / 2."""
    action_scale: np.ndarray
    """float32 [|A|]: (high - low) / 2 * 2^-15, the real value of one unit of action_q."""
    safe_action: np.ndarray
    """float32 [|A|]: written by NAME_act on every error (the float policy's safe action)."""
    safe_action_q: np.ndarray
    """int16 [|A|]: written by NAME_act_q on every error: round((safe - mid) / scale)."""
    source_sha256: str = ""
    calibration: dict = field(default_factory=dict, compare=False)
    """Informational: what calibration chose and measured (hcexport.quant.calibrate)."""
    range_min: np.ndarray | None = None
    """float32 [n] or None: with the range guard on, the training ranges NAME_act refuses an
    observation outside of (the float policy's, attached by calibrate.guarded; not in quant.json:
    the manifest records them and the guard)."""
    range_max: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise BadInput(f"precision {self.precision!r} is not offered; offered: {', '.join(PRECISIONS)}")
        for name, dtype in (("obs_shift", np.int32), ("coefficients", np.int32), ("bias", np.int64),
                            ("tanh", np.int16), ("action_mid", np.float32), ("action_scale", np.float32),
                            ("safe_action", np.float32), ("safe_action_q", np.int16)):
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype))
        object.__setattr__(self, "layers", tuple(self.layers))
        d, a, n = self.coefficients.shape
        if (self.range_min is None) != (self.range_max is None):
            raise BadInput("a range guard needs both range_min and range_max")
        if self.range_min is not None:
            for name in ("range_min", "range_max"):
                object.__setattr__(self, name, _frozen(getattr(self, name), np.float32))
                if getattr(self, name).shape != (n,):
                    raise BadInput(f"the range guard's {name} has the wrong shape")
        if not self.layers or self.layers[0].in_dim != n or self.layers[-1].out_dim != d:
            raise BadInput("quantised gate sizes do not match the coefficient tensor")
        for prev, nxt in zip(self.layers[:-1], self.layers[1:]):
            if prev.out_dim != nxt.in_dim or not prev.relu:
                raise BadInput("quantised gate layers do not chain")
        if self.layers[-1].relu:
            raise BadInput("the last quantised layer gives the logits: no ReLU")
        if self.obs_shift.shape != (n,) or self.tanh.shape != (TANH_ENTRIES,):
            raise BadInput("quantised observation shifts or tanh table have the wrong shape")
        if not TANH_IN_FRAC <= self.pre_frac <= 62 or n >= 2**16:
            raise BadInput(f"sub-policy fraction bits {self.pre_frac} outside [{TANH_IN_FRAC}, 62]")
        if (abs(self.bias) > 2**62).any() or (np.abs(self.coefficients.astype(np.int64)).sum(axis=2) > INT32_MAX).any():
            raise BadInput("quantised sub-policy constants exceed their proven ranges (|bias| <= 2^62, every "
                           "row's sum of |coefficients| <= 2^31 - 1)")
        for name in ("bias", "action_mid", "action_scale", "safe_action", "safe_action_q"):
            if getattr(self, name).shape != (a,):
                raise BadInput(f"quantised {name} has the wrong shape")
        diffs = np.diff(self.tanh.astype(np.int64))
        if self.tanh[0] != 0 or (diffs < 0).any() or (diffs > 512).any():
            raise BadInput("the tanh table must start at 0 and rise by 0..512 per entry")

    @property
    def obs_dim(self) -> int:
        return int(self.coefficients.shape[2])

    @property
    def act_dim(self) -> int:
        return int(self.coefficients.shape[1])

    @property
    def num_subpolicies(self) -> int:
        return int(self.coefficients.shape[0])

    @property
    def obs_scale(self) -> np.ndarray:
        """float64 [n]: the real value of one unit of obs_q[i], 2^-f_i."""
        return np.ldexp(1.0, -self.obs_shift.astype(np.int64))

    @property
    def obs32_scale(self) -> np.ndarray:
        """float64 [n]: the real value of one unit of obs32[i], 2^-(f_i + 16)."""
        return np.ldexp(1.0, -(self.obs_shift.astype(np.int64) + OBS_FINE_BITS))

    @property
    def logit_scale(self) -> float:
        """The real value of one unit of every integer logit (one common scale)."""
        return float(self.layers[-1].out_scale[0])

    def gate_bytes(self) -> dict[str, int]:
        """Bytes of the gate's constants as the C stores them (a layer whose channels share one
        shift stores it once)."""
        return {"weights": sum(layer.weight.size for layer in self.layers),
                "biases": 4 * sum(layer.bias.size for layer in self.layers),
                "multipliers": 4 * sum(layer.multiplier.size for layer in self.layers),
                "shifts": sum(layer.shift_count for layer in self.layers)}


# -- gemmlowp's primitives, on int64 arrays holding int32 (or int64) values ------------------

def _trunc_div_pow2(x: np.ndarray, e: int) -> np.ndarray:
    """x / 2^e rounded toward zero (C's integer division), x int64 with |x| < 2^63."""
    return np.where(x >= 0, x >> e, -((-x) >> e))


def saturating_rounding_doubling_high_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """gemmlowp's SaturatingRoundingDoublingHighMul for int32 a and b (held in int64)."""
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    ab = a * b  # |ab| <= 2^62: exact in int64
    nudge = np.where(ab >= 0, np.int64(1 << 30), np.int64(1 - (1 << 30)))
    high = _trunc_div_pow2(ab + nudge, 31)
    return np.where((a == b) & (a == INT32_MIN), np.int64(INT32_MAX), high)


def rounding_divide_by_pot(x: np.ndarray, exponent: np.ndarray | int) -> np.ndarray:
    """gemmlowp's RoundingDivideByPOT: x / 2^e rounded to nearest, ties away from zero
    (int32 x, 0 <= e <= 31; also used for int64 x with 0 <= e <= 62)."""
    x = np.asarray(x, np.int64)
    e = np.asarray(exponent, np.int64)
    mask = (np.int64(1) << e) - 1
    remainder = x & mask  # two's complement: x mod 2^e, as C's (uint32_t)x & mask
    threshold = (mask >> 1) + (x < 0).astype(np.int64)
    return (x >> e) + (remainder > threshold).astype(np.int64)


def requantize(acc: np.ndarray, multiplier: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """RDBP(SRDHM(acc, M), shift), per output channel (the last axis)."""
    return rounding_divide_by_pot(saturating_rounding_doubling_high_mul(acc, multiplier), shift)


# -- the step ----------------------------------------------------------------------------------

def _as_obs_q(qp: QuantizedPolicy, obs_q: np.ndarray) -> np.ndarray:
    q = np.asarray(obs_q)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != qp.obs_dim or not np.issubdtype(q.dtype, np.integer):
        raise BadInput(f"obs_q has shape {q.shape} and dtype {q.dtype}, expected integer [N, {qp.obs_dim}]")
    if (q < -IN_Q_ABS).any() or (q > IN_Q_ABS - 1).any():
        raise BadInput("obs_q holds values outside int16")
    return q.astype(np.int64)


def _as_obs32(qp: QuantizedPolicy, obs32: np.ndarray) -> np.ndarray:
    q = np.asarray(obs32)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != qp.obs_dim or not np.issubdtype(q.dtype, np.integer):
        raise BadInput(f"obs32 has shape {q.shape} and dtype {q.dtype}, expected integer [N, {qp.obs_dim}]")
    if (q < INT32_MIN).any() or (q > INT32_MAX).any():
        raise BadInput("obs32 holds values outside int32")
    return q.astype(np.int64)


def widen(obs_q: np.ndarray) -> np.ndarray:
    """int64 [N, n]: obs32 = obs_q * 2^16, what NAME_act_q gives NAME_act_q32."""
    return obs_q.astype(np.int64) * (1 << OBS_FINE_BITS)


def gate_input(obs32: np.ndarray) -> np.ndarray:
    """int64 [N, n]: the gate's int16 obs_q of obs32, clamp(RDBP(obs32, 16), -32768, 32767)."""
    return np.clip(rounding_divide_by_pot(np.asarray(obs32, np.int64), OBS_FINE_BITS), -IN_Q_ABS, IN_Q_ABS - 1)


def gate_q(qp: QuantizedPolicy, obs_q: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """(every hidden layer's int16 activations, the int32 logits), all as int64 arrays."""
    h = _as_obs_q(qp, obs_q)
    hidden = []
    for layer in qp.layers:
        acc = h @ layer.weight.astype(np.int64).T + layer.bias.astype(np.int64)
        r = requantize(acc, layer.multiplier.astype(np.int64), layer.shift.astype(np.int64))
        if layer.relu:
            h = np.clip(r, 0, ACT_Q_MAX)
            hidden.append(h)
        else:
            h = r
    return hidden, h


def argmax_first(logits_q: np.ndarray) -> np.ndarray:
    """int64 [N]: the first index of the maximal integer logit (numpy's argmax is first-max)."""
    return np.argmax(np.asarray(logits_q, np.int64), axis=1).astype(np.int64)


def tanh_q15(qp: QuantizedPolicy, u: np.ndarray) -> np.ndarray:
    """tanh of Q20 arguments (clamped to [-8, 8]) in Q15, by the table and interpolation."""
    u = np.asarray(u, np.int64)
    m = np.abs(u)
    inside = m < TANH_LIMIT << TANH_IN_FRAC
    mc = np.where(inside, m, 0)
    i = mc >> TANH_STEP_BITS
    f = mc & ((1 << TANH_STEP_BITS) - 1)
    table = qp.tanh.astype(np.int64)
    lo = table[i]
    hi = table[np.minimum(i + 1, TANH_ENTRIES - 1)]
    t = lo + (((hi - lo) * f + (1 << (TANH_STEP_BITS - 1))) >> TANH_STEP_BITS)
    t = np.where(inside, t, ACT_Q_MAX)
    return np.where(u < 0, -t, t)


def pre_q32(qp: QuantizedPolicy, k: np.ndarray, obs32: np.ndarray) -> np.ndarray:
    """int64 [N, |A|]: the Q20 pre-activations u of sub-policy k[i] (after the clamp) on obs32."""
    q = _as_obs32(qp, obs32)
    c = qp.coefficients.astype(np.int64)[np.asarray(k, np.int64)]  # [N, A, n]
    acc = np.einsum("ban,bn->ba", c, q) + qp.bias.astype(np.int64)  # |.| < 2^63, see the proof
    u = rounding_divide_by_pot(acc, qp.pre_frac - TANH_IN_FRAC)
    limit = TANH_LIMIT << TANH_IN_FRAC
    return np.clip(u, -limit, limit)


def act_subpolicy_q32(qp: QuantizedPolicy, k: np.ndarray | int, obs32: np.ndarray) -> np.ndarray:
    """int16 [N, |A|]: the integer action of sub-policy k (one k, or one per row) on obs32
    (NAME_act_subpolicy_q32)."""
    q = _as_obs32(qp, obs32)
    kk = np.broadcast_to(np.asarray(k, np.int64), (len(q),))
    if (kk < 0).any() or (kk >= qp.num_subpolicies).any():
        raise BadInput(f"sub-policy index outside [0, {qp.num_subpolicies})")
    return tanh_q15(qp, pre_q32(qp, kk, q)).astype(np.int16)


def act_subpolicy_q(qp: QuantizedPolicy, k: np.ndarray | int, obs_q: np.ndarray) -> np.ndarray:
    """int16 [N, |A|]: NAME_act_subpolicy_q, the same on int16 obs_q (obs32 = obs_q * 2^16)."""
    return act_subpolicy_q32(qp, k, widen(_as_obs_q(qp, obs_q)))


def act_q32(qp: QuantizedPolicy, obs32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(action_q int16 [N, |A|], k int64 [N]): NAME_act_q32, bit for bit: the gate on
    gate_input(obs32), the sub-policy on obs32."""
    q = _as_obs32(qp, obs32)
    _, logits = gate_q(qp, gate_input(q))
    k = argmax_first(logits)
    return act_subpolicy_q32(qp, k, q), k


def act_q(qp: QuantizedPolicy, obs_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(action_q int16 [N, |A|], k int64 [N]): NAME_act_q, bit for bit (NAME_act_q32 of
    obs_q * 2^16)."""
    return act_q32(qp, widen(_as_obs_q(qp, obs_q)))


# -- the edges (float32) ---------------------------------------------------------------------

def quantize_obs32(qp: QuantizedPolicy, obs: np.ndarray) -> np.ndarray:
    """int32 [N, n]: float32 observations on the fine grid, as NAME_act converts them:
    y = obs * 2^(f + 16) (exact), saturated to [-OBS32_MAX, OBS32_MAX], rounded half away from
    zero. A NaN becomes 0 here (NAME_act refuses it before converting; see ``act``)."""
    return quantize32(qp.obs_shift, obs)


def quantize_obs(qp: QuantizedPolicy, obs: np.ndarray) -> np.ndarray:
    """int16 [N, n]: the gate's obs_q of float32 observations, gate_input(quantize_obs32), in
    [-32767, 32767] (NAME_quantize_obs)."""
    return quantize(qp.obs_shift, obs)


def quantize(obs_shift: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """``quantize_obs`` for the shifts f_i alone (calibration uses it before a policy exists)."""
    return gate_input(quantize32(obs_shift, obs)).astype(np.int16)


def quantize32(obs_shift: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """``quantize_obs32`` for the shifts f_i alone."""
    f = np.asarray(obs_shift, np.int32)
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != len(f):
        raise BadInput(f"obs has shape {x.shape}, expected [N, {len(f)}]")
    inv = np.ldexp(np.float32(1.0), f + OBS_FINE_BITS).astype(np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        y = x * inv  # a power of two: exact (an overflow is +-Inf, saturated below)
        y = np.where(np.isnan(y), np.float32(0.0), y)
    lim = np.float32(OBS32_MAX)  # 32767 * 2^16: exact in float32
    y = np.clip(y, -lim, lim)
    t = np.trunc(y)
    r = y - t  # exact: t and y share their leading bits (r = 0 for |y| >= 2^23)
    t = t.astype(np.int64) + (r >= np.float32(0.5)) - (r <= np.float32(-0.5))
    return t.astype(np.int32)


def dequantize_action(qp: QuantizedPolicy, action_q: np.ndarray) -> np.ndarray:
    """float32 [N, |A|]: mid + scale * action_q in float32 (the product rounded, then the sum)."""
    q = np.asarray(action_q).astype(np.float32)
    prod = (qp.action_scale * q).astype(np.float32)
    return (qp.action_mid + prod).astype(np.float32)


def nonfinite_rows(obs: np.ndarray) -> np.ndarray:
    """bool [N]: rows holding a NaN or +-Inf (NAME_act tests the float's bits, as here)."""
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    bits = x.view(np.uint32)
    return ((bits & 0x7F800000) == 0x7F800000).any(axis=1)


def act(qp: QuantizedPolicy, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(action float32 [N, |A|], k int64 [N]): NAME_act, bit for bit: the edges in float32,
    the step in integers. A non-finite row gets the safe action and ERR_NONFINITE_INPUT."""
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    bad = nonfinite_rows(x)
    action_q, k = act_q32(qp, quantize_obs32(qp, x))
    action = dequantize_action(qp, action_q)
    action[bad] = qp.safe_action
    k = np.where(bad, np.int64(ERR_NONFINITE_INPUT), k)
    if qp.range_min is not None:
        refused = (k >= 0) & outside_rows(qp, x)
        action[refused] = qp.safe_action
        k = np.where(refused, np.int64(ERR_OUT_OF_RANGE), k)
    return action, k


def outside_rows(qp: QuantizedPolicy, obs: np.ndarray) -> np.ndarray:
    """bool [N]: rows with a feature outside [range_min, range_max], not (min <= x <= max) in
    float32 (NAME_out_of_range > 0); all False without a range guard."""
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if qp.range_min is None or qp.range_max is None:
        return np.zeros(len(x), bool)
    with np.errstate(invalid="ignore"):
        inside = (qp.range_min <= x) & (x <= qp.range_max)
    return np.asarray(~inside.all(axis=1))
