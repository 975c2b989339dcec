"""The float64 reference forward and a certified rounding-error bound for every gate logit.

Every backend (torch, onnxruntime, the compiled C) evaluates the gate in float32 with the same
float32 weights, but each sums in its own order (blocked BLAS, SIMD lanes, FMA or not). We
compute the exact-ish logits z in float64 and, for each logit, a bound E such that *any*
float32 evaluation, in any summation order, lies within E of z:

  For one layer y = W h + b with m inputs, evaluated in float32 on an input h' that is itself
  within e of the exact h (|h' - h| <= e, elementwise), the standard forward error bound of a
  dot product of length m + 1 (the bias is one more term) gives

      |fl(W h' + b) - (W h + b)| <= |W| e + gamma_{m+1} (|W| (|h| + e) + |b|),
      gamma_k = k u / (1 - k u),  u = 2^-24 (float32 unit roundoff).

  This holds for every order of summation and with or without fused multiply-add (an FMA only
  removes roundings). ReLU is 1-Lipschitz, so the bound passes through it unchanged.

  Two more terms, per layer:

  * Flush-to-zero: a length-m dot product plus the bias rounds 2m + 1 times (m products, m
    additions, and the bias; FMA fuses some, never adds any), and a build that flushes
    subnormals to zero can lose up to 2^-126 at each: (2m + 1) 2^-126.
  * The reference is itself rounded: z is computed in float64, not exactly, so what the bound
    compares against is off from the exact logits by the same standard bound with the float64
    unit roundoff, gamma64_{m+1} (|W| (|h| + e) + |b|), u64 = 2^-53, carried through the layers
    like the float32 term. (A fixed relative 1e-12 would stand for this only while m + 1 <
    1e-12 / 2^-53, about 9,000; the checkpoint reader accepts widths up to 16,384.)

A backend may pick sub-policy k instead of the reference's k* only if z[k*] - z[k] <= E[k*] +
E[k]: the two float32 values can then cross. Such a choice is "admissible"; two backends that
disagree are explained by rounding when both choices are admissible. A choice outside that
margin is a real difference (a wrong weight, a wrong tie rule, a swapped sub-policy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcexport.policy import PiecewiseLinearPolicy, as_batch, deployed_action, pre_activation

U32 = 2.0**-24
U64 = 2.0**-53
TINY32 = 2.0**-126


def gamma(k: int) -> float:
    """gamma_k for float32: k u / (1 - k u), u = 2^-24."""
    return k * U32 / (1.0 - k * U32)


def gamma64(k: int) -> float:
    """gamma_k for float64, the reference's own arithmetic: k u / (1 - k u), u = 2^-53."""
    return k * U64 / (1.0 - k * U64)


@dataclass(frozen=True)
class GateForward:
    logits: np.ndarray
    """float64 [N, d_G], from float32 inputs and float32 weights."""
    error_bound: np.ndarray
    """float64 [N, d_G]: any float32 evaluation lies within this of ``logits``."""

    @property
    def reference_k(self) -> np.ndarray:
        """First maximal float64 logit: the rounding-free choice."""
        return np.argmax(self.logits, axis=1)

    def margin(self) -> np.ndarray:
        """Top-2 float64 logit margin (inf with one sub-policy)."""
        if self.logits.shape[1] < 2:
            return np.full(self.logits.shape[0], np.inf)
        top2 = np.sort(self.logits, axis=1)[:, -2:]
        return top2[:, 1] - top2[:, 0]

    def flip_bound(self) -> np.ndarray:
        """E[k*] + max over the others of E: the margin below which any two backends may differ."""
        if self.logits.shape[1] < 2:
            return np.zeros(self.logits.shape[0])
        k = self.reference_k
        rows = np.arange(len(k))
        e_top = self.error_bound[rows, k]
        others = self.error_bound.copy()
        others[rows, k] = -np.inf
        return e_top + others.max(axis=1)

    def admissible(self, k: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Whether choosing sub-policy k[i] can be explained by float32 rounding alone
        (``scale`` widens or narrows the bound; 1 is the certified one)."""
        k = np.asarray(k, dtype=np.int64)
        rows = np.arange(len(k))
        valid = (k >= 0) & (k < self.logits.shape[1])
        kc = np.where(valid, k, 0)
        ref = self.reference_k
        gap = self.logits[rows, ref] - self.logits[rows, kc]
        allowed = scale * (self.error_bound[rows, ref] + self.error_bound[rows, kc])
        return valid & (gap <= allowed)


def gate_forward(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> GateForward:
    """Float64 logits of float32 observations, with the per-logit rounding bound. A tree gate's
    "logits" are its one-hot class scores (hcexport.tree.TreeGate.one_hot), with a bound of 0:
    it only compares float32 values, so every backend must choose exactly as it does."""
    if policy.tree is not None:
        z, _ = policy.tree.one_hot(as_batch(obs, policy.obs_dim), policy.num_subpolicies)
        return GateForward(logits=z, error_bound=np.zeros_like(z))
    logits, err = _forward(policy, obs, bound=True)
    assert err is not None
    return GateForward(logits=logits, error_bound=err)


def reference_k(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> np.ndarray:
    """``gate_forward(policy, obs).reference_k`` without the bound (a third of the arithmetic):
    the same float64 logits, bit for bit, and their first maximum (a tree gate: its choice's
    one-hot scores, as gate_forward gives them)."""
    if policy.tree is not None:
        return gate_forward(policy, obs).reference_k
    return np.argmax(_forward(policy, obs, bound=False)[0], axis=1)


def _forward(policy: PiecewiseLinearPolicy, obs: np.ndarray, bound: bool) -> tuple[np.ndarray, np.ndarray | None]:
    h = np.asarray(obs, dtype=np.float32).astype(np.float64)
    if h.ndim == 1:
        h = h[None]
    err = np.zeros_like(h) if bound else None
    last = len(policy.gate) - 1
    for i, (w, b, m) in enumerate(_layers64(policy)):
        y = h @ w.T + b
        if err is not None:
            _, err = _rounded(np.abs(h), err, w, b, m)
        if i < last:
            y = np.maximum(y, 0.0)
        h = y
    return h, err


def _layers64(policy: PiecewiseLinearPolicy) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(weight, bias, inputs) of each gate layer, in float64 (exact copies)."""
    return [(layer.weight.astype(np.float64), layer.bias.astype(np.float64), layer.in_dim) for layer in policy.gate]


def _rounded(habs: np.ndarray, err: np.ndarray, w: np.ndarray, b: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """One layer of the bound (the module docstring): (the magnitude |W| (|h| + e) + |b|, the
    output's error bound), from the input's largest magnitude ``habs`` and error bound ``err``."""
    aw = np.abs(w)
    magnitude = (habs + err) @ aw.T + np.abs(b)
    return magnitude, err @ aw.T + (gamma(m + 1) + gamma64(m + 1)) * magnitude + (2 * m + 1) * TINY32


def gate_error_over_box(policy: PiecewiseLinearPolicy, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """float64 [d_G] (or [N, d_G] for N boxes): a bound E such that, for every float32 observation
    x in the box [low, high], every float32 evaluation of logit j lies within E[j] of the exact
    logit (the bound of
    ``gate_forward``, with |h| replaced by its largest value over the box, from interval
    arithmetic through the layers)."""
    lo = np.asarray(low, np.float64)
    hi = np.asarray(high, np.float64)
    err = np.zeros_like(lo)
    last = len(policy.gate) - 1
    for i, (w, b, m) in enumerate(_layers64(policy)):
        magnitude, err = _rounded(np.maximum(np.abs(lo), np.abs(hi)), err, w, b, m)
        wp, wn = np.maximum(w, 0.0), np.minimum(w, 0.0)
        lo, hi = lo @ wp.T + hi @ wn.T + b, hi @ wp.T + lo @ wn.T + b
        # Interval arithmetic is itself rounded; widen by the same relative amount.
        lo, hi = lo - gamma64(m + 1) * magnitude, hi + gamma64(m + 1) * magnitude
        if i < last:
            lo, hi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
    return err


def action_bound(policy: PiecewiseLinearPolicy, obs: np.ndarray, k: np.ndarray) -> np.ndarray:
    """float64 [N, act_dim]: how far two float32 evaluations of sub-policy k[i]'s action can
    drift apart through the rounding of its pre-activation.

    Each backend computes pre = coefficients[k] @ obs + bias, a dot product of n + 1 terms,
    within gamma_{n+1} (|coefficients[k]| |obs| + |bias|) of the exact value, in any order and
    with or without FMA; two of them differ by at most twice that. tanh is 1-Lipschitz and the
    action is low + (tanh(pre) + 1) / 2 * (high - low), so the action differs by at most
    (high - low) / 2 times the pre-activation's difference. The rounding of tanh itself and of
    the final formula is not in this bound: the action tolerance covers it. The bound matters
    only for large observations (for the bundled cartpole's visited states it is about 4e-6).
    """
    x = np.abs(np.asarray(obs, np.float32).astype(np.float64))
    if x.ndim == 1:
        x = x[None]
    k = np.clip(np.asarray(k, np.int64), 0, policy.num_subpolicies - 1)
    coef = np.abs(policy.coefficients.astype(np.float64))[k]
    magnitude = (coef * x[:, None, :]).sum(axis=2) + np.abs(policy.bias.astype(np.float64))
    half_range = (policy.action_high.astype(np.float64) - policy.action_low.astype(np.float64)) / 2.0
    return 2.0 * gamma(policy.obs_dim + 1) * magnitude * half_range


def act_subpolicy(policy: PiecewiseLinearPolicy, k: np.ndarray | int, obs: np.ndarray) -> np.ndarray:
    """float64 [N, act_dim]: the action of sub-policy k (one k, or one per row) from float32
    inputs and weights, every operation in float64."""
    x = as_batch(obs, policy.obs_dim).astype(np.float64)
    kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),))
    pre = pre_activation(policy.coefficients.astype(np.float64), policy.bias.astype(np.float64), kk, x)
    return deployed_action(pre, policy.action_low.astype(np.float64), policy.action_high.astype(np.float64))


def act(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The float64 reference of the whole policy: (actions float64 [N, act_dim], k int64 [N]),
    k the first maximal float64 logit. With a tree gate, k is the tree's choice, and a row with a
    NaN or Inf gets ERR_NONFINITE_INPUT and the safe action, as the C returns."""
    x = as_batch(obs, policy.obs_dim)
    if policy.tree is not None:
        k = policy.tree.choose(x)
        actions = act_subpolicy(policy, np.maximum(k, 0), x)
        actions[k < 0] = policy.safe_action
        return actions, k
    k = gate_forward(policy, x).reference_k
    return act_subpolicy(policy, k, x), k
