"""The gate's logits computed exactly, and the true first argmax.

Every float32 weight, bias and observation is a dyadic rational m * 2**e. Each tensor is held
as Python integers over one power-of-two denominator, so a dense layer is an integer dot
product and a shift, and ReLU is exact; no rounding happens anywhere. This is what arbitrates
a flip (two backends choosing different sub-policies): the certified bound of
hcexport.reference says a flip *may* be rounding, the exact logits say which choice is the
true first maximum, or that the true logits tie.

Speed: one row of a 5-64-64-8 gate is about 4,500 integer multiply-adds, a fraction of a
millisecond; verify arbitrates only the flip rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from hcexport.policy import PiecewiseLinearPolicy, as_batch


def _dyadic(a: np.ndarray) -> tuple[list[int], int]:
    """Integers n and an exponent s with a == n * 2**-s exactly (a: finite float32, flattened)."""
    ratios = [float(v).as_integer_ratio() for v in np.asarray(a, np.float32).ravel().tolist()]
    s = max((d.bit_length() - 1 for _, d in ratios), default=0)
    return [n << (s - (d.bit_length() - 1)) for n, d in ratios], s


@dataclass(frozen=True)
class _Layer:
    rows: tuple[tuple[int, ...], ...]
    """weight[i, :] * 2**w_shift, integers"""
    w_shift: int
    bias: tuple[int, ...]
    b_shift: int


_CACHE: dict[int, tuple[PiecewiseLinearPolicy, tuple[_Layer, ...]]] = {}


def _layers(policy: PiecewiseLinearPolicy) -> tuple[_Layer, ...]:
    hit = _CACHE.get(id(policy))
    if hit is not None and hit[0] is policy:
        return hit[1]
    out = []
    for layer in policy.gate:
        w, ws = _dyadic(layer.weight)
        b, bs = _dyadic(layer.bias)
        n = layer.in_dim
        out.append(_Layer(tuple(tuple(w[i * n:(i + 1) * n]) for i in range(layer.out_dim)), ws, tuple(b), bs))
    layers = tuple(out)
    _CACHE[id(policy)] = (policy, layers)
    return layers


def exact_logits_scaled(policy: PiecewiseLinearPolicy, obs_row: np.ndarray) -> tuple[list[int], int]:
    """The exact logits of one float32 observation as (integers z, exponent s): logit_j = z[j] / 2**s.
    A tree gate's are its one-hot choice (1 at k, s = 0): float32 comparisons are exact already."""
    if policy.tree is not None:
        k = int(policy.tree.choose(np.asarray(obs_row, np.float32).reshape(1, -1))[0])
        return [int(j == k) for j in range(policy.num_subpolicies)], 0
    h, hs = _dyadic(np.asarray(obs_row, np.float32).reshape(-1))
    layers = _layers(policy)
    for i, layer in enumerate(layers):
        s = max(layer.w_shift + hs, layer.b_shift)
        up, bup = s - layer.w_shift - hs, s - layer.b_shift
        y = [(sum(map(int.__mul__, row, h)) << up) + (b << bup) for row, b in zip(layer.rows, layer.bias)]
        if i < len(layers) - 1:
            y = [v if v > 0 else 0 for v in y]
        h, hs = y, s
    return h, hs


def exact_logits(policy: PiecewiseLinearPolicy, obs_row: np.ndarray) -> list[Fraction]:
    """The exact logits of one float32 observation, as fractions."""
    z, s = exact_logits_scaled(policy, obs_row)
    return [Fraction(v, 1 << s) for v in z]


def true_argmax(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> tuple[int, bool]:
    """(k, is_tie) for one observation: k the first index of the exact maximum (the policy's tie
    rule), is_tie whether another sub-policy's exact logit equals it."""
    z, _ = exact_logits_scaled(policy, obs)
    top = max(z)
    k = z.index(top)
    return k, z.count(top) > 1


def tied_top(policy: PiecewiseLinearPolicy, obs_row: np.ndarray) -> list[int]:
    """Every index whose exact logit is the maximum (one entry unless the true logits tie)."""
    z, _ = exact_logits_scaled(policy, obs_row)
    top = max(z)
    return [j for j, v in enumerate(z) if v == top]


ARBITRATION_KEYS = ("backend_right", "torch_right", "exact_tie", "neither")


def arbitrate(policy: PiecewiseLinearPolicy, obs: np.ndarray, backend_k: np.ndarray,
              torch_k: np.ndarray) -> list[str]:
    """For each row where two choices differ, who chose the true first argmax:

    * ``exact_tie``: the true maximum is shared by several sub-policies and at least one of the
      two choices is among them (both are then right up to the tie rule);
    * ``backend_right`` / ``torch_right``: that choice is the unique true maximum;
    * ``neither``: a third sub-policy is the true maximum (or neither choice is a maximiser, or
      the observation is not finite, so no exact logit exists).
    """
    x = as_batch(np.asarray(obs, np.float32), policy.obs_dim)
    out = []
    for row, kb, kt in zip(x, np.asarray(backend_k).tolist(), np.asarray(torch_k).tolist()):
        if not np.isfinite(row).all():
            out.append("neither")
            continue
        top = tied_top(policy, row)
        in_b, in_t = kb in top, kt in top
        out.append("exact_tie" if len(top) > 1 and (in_b or in_t) else
                   "backend_right" if in_b else "torch_right" if in_t else "neither")
    return out
