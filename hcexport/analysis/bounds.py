"""Sound bounds on linear functions of the gate's logits over convex regions of inputs: linear
bound propagation through the ReLUs (CROWN, Zhang et al. 2018), for many regions at once.

The gate is z = W_L relu(... relu(W_0 x + b_0) ...) + b_L. For a spec c (a row of weights on the
logits), an upper bound of c.z over a region comes from walking back from c: through an affine
layer exactly, through a ReLU with pre-activation bounds [l, u] by a linear relaxation

    stable active (l >= 0):   relu(y) = y
    stable inactive (u <= 0): relu(y) = 0
    unstable:                 alpha y <= relu(y) <= u (y - l) / (u - l),   alpha = 1 if u > -l else 0

(the upper line where the coefficient is positive, the lower one where it is negative), until
c.z <= A x + d, which is then maximised over the region exactly (a box and, for each cos/sin
pair, the vertices of its polygon: ``domain.Relaxed``). Pre-activation bounds of each hidden
layer come the same way, with the unit specs +-e_i, intersected with interval bounds.

Everything is float64. Each maximum is raised by SLACK * (1 + the sum of the absolute terms that
made it), which covers the float64 rounding of the walk (at most a few thousand roundings of
relative 2^-53 each, about 1e-12 of that sum) a thousand times over. The bounds are sound for
the exact real-valued gate of the float32 weights; float32 rounding of a deployed gate is a
separate, certified term (``reference.gate_error_over_box``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcexport.analysis.domain import Relaxed
from hcexport.policy import PiecewiseLinearPolicy

SLACK = 1e-9

FORWARD_ROWS = 4096
"""Rows per pass of Gate.forward. The 100,000 samples of a reachability run, in one pass, made
hidden activations of 51 MB per layer for the [64, 64] gate; in verify the kernel's first-touch
page faults on them took 1.0-1.9 s of system time against 0.11 s of arithmetic (measured with
getrusage on this machine). 4,096 rows keep every temporary near 2 MB, reused pass after pass.
The logits are those of one pass to float64 rounding, not always bit for bit: OpenBLAS's
summation order depends on a block's row count (tests/test_prove.py). Nothing here needs more:
a sampled witness is certified against the rounding bound before it is kept."""


@dataclass(frozen=True)
class Gate:
    """The gate's layers in float64 (exact copies of the float32 tensors)."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]

    @classmethod
    def of(cls, policy: PiecewiseLinearPolicy) -> Gate:
        return cls(tuple(layer.weight.astype(np.float64) for layer in policy.gate),
                   tuple(layer.bias.astype(np.float64) for layer in policy.gate))

    @property
    def num_outputs(self) -> int:
        return self.weights[-1].shape[0]

    def forward(self, x: np.ndarray) -> np.ndarray:
        """float64 logits [N, d_G] of float64 inputs [N, n], FORWARD_ROWS rows at a time."""
        h = np.asarray(x, np.float64)
        if len(h) > FORWARD_ROWS:
            return np.concatenate([self.forward(h[i:i + FORWARD_ROWS]) for i in range(0, len(h), FORWARD_ROWS)])
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < last:
                h = np.maximum(h, 0.0)
        return h

    def margin_gradient(self, x: np.ndarray, k: int, j: np.ndarray) -> np.ndarray:
        """d(z_k - z_j)/dx [N, n] at inputs x [N, n] (j per row), within each linear piece."""
        h = np.asarray(x, np.float64)
        masks = []
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = h @ w.T + b
            masks.append(h > 0)
            h = np.maximum(h, 0.0)
        g = self.weights[-1][k][None, :] - self.weights[-1][j]
        for w, m in zip(reversed(self.weights[:-1]), reversed(masks)):
            g = (g * m) @ w
        return g


def linear_max(a: np.ndarray, d: np.ndarray, region: Relaxed) -> np.ndarray:
    """max over each region r of a[r, s] . x + d[r, s], raised by the rounding slack: [R, S]."""
    pair_dims = [i for c in region.circles for i in (c.cos, c.sin)]
    free = np.ones(a.shape[-1], bool)
    free[pair_dims] = False
    lo, hi = region.low[:, None, :], region.high[:, None, :]
    terms = np.where(a > 0, a * hi, a * lo)
    value = d + (terms * free).sum(-1)
    magnitude = np.abs(d) + (np.abs(terms) * free).sum(-1)
    for c, verts in zip(region.circles, region.polygons):
        # verts [R, V, 2]; the maximum of a linear function over a polygon is at a vertex.
        at = a[:, :, c.cos, None] * verts[:, None, :, 0] + a[:, :, c.sin, None] * verts[:, None, :, 1]
        value = value + at.max(-1)
        magnitude = magnitude + np.abs(at).max(-1)
    return value + SLACK * (1.0 + magnitude)


@dataclass(frozen=True)
class Phases:
    """Pre-activation bounds of every hidden layer, per region, and the ReLU relaxation they give."""

    lower: tuple[np.ndarray, ...]
    """per hidden layer, float64 [R, width]"""
    upper: tuple[np.ndarray, ...]

    def relaxation(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(upper slope, upper intercept, lower slope) of hidden layer i's ReLUs, each [R, width]."""
        lo, hi = self.lower[i], self.upper[i]
        unstable = (lo < 0) & (hi > 0)
        width = np.where(unstable, hi - lo, 1.0)
        up = np.where(hi <= 0, 0.0, np.where(lo >= 0, 1.0, hi / width))
        icpt = np.where(unstable, -up * lo, 0.0)
        down = np.where(hi <= 0, 0.0, np.where(lo >= 0, 1.0, (hi > -lo).astype(np.float64)))
        return up, icpt, down

    def unstable(self) -> np.ndarray:
        """int [R]: how many ReLUs change sign inside each region."""
        return np.asarray(sum(((lo < 0) & (hi > 0)).sum(1) for lo, hi in zip(self.lower, self.upper)))


def _back(gate: Gate, phases: Phases, spec: np.ndarray | None, top: int, regions: int = 0
          ) -> tuple[np.ndarray, np.ndarray]:
    """Walk spec [R, S, width of layer ``top``'s output] back to the input: (a [R, S, n], d [R, S])
    with spec . y_top <= a . x + d over the region (y_top the pre-activation of layer ``top``).
    spec None stands for the unit specs +e_i then -e_i of every unit of layer ``top`` (for
    ``regions`` regions), without multiplying by them."""
    if spec is None:
        b = gate.biases[top]
        d = np.broadcast_to(np.concatenate([b, -b]), (regions, 2 * len(b)))
        lam_h = np.concatenate([gate.weights[top], -gate.weights[top]])[None] if top else None
    else:
        d = spec @ gate.biases[top]
        lam_h = spec @ gate.weights[top] if top else None
    if top == 0:
        w0 = gate.weights[0]
        a = np.broadcast_to(np.concatenate([w0, -w0]), (regions,) + (2 * w0.shape[0], w0.shape[1])) \
            if spec is None else spec @ w0
        return a, d
    lam = spec
    for m in range(top, 0, -1):
        if m != top:
            lam_h = lam @ gate.weights[m]
        assert lam_h is not None
        up, icpt, down = phases.relaxation(m - 1)
        pos = lam_h > 0
        lam = np.where(pos, lam_h * up[:, None, :], lam_h * down[:, None, :])
        d = d + (np.where(pos, lam_h, 0.0) * icpt[:, None, :]).sum(-1) + lam @ gate.biases[m - 1]
    return lam @ gate.weights[0], d


def phases(gate: Gate, region: Relaxed) -> Phases:
    """Pre-activation bounds of every hidden layer over each region (CROWN, intersected with
    interval bounds)."""
    r = len(region.low)
    lower: list[np.ndarray] = []
    upper: list[np.ndarray] = []
    # Interval bounds alongside, to intersect with.
    ilo, ihi = region.low, region.high
    for i in range(len(gate.weights) - 1):
        w, b = gate.weights[i], gate.biases[i]
        width = w.shape[0]
        so_far = Phases(tuple(lower), tuple(upper))
        a, d = _back(gate, so_far, None, i, regions=r)
        both = linear_max(a, d, region)
        hi, lo = both[:, :width], -both[:, width:]
        # Interval: [ilo, ihi] through W, b (with the same slack).
        wp, wn = np.maximum(w, 0), np.minimum(w, 0)
        ihi_y = ihi @ wp.T + ilo @ wn.T + b
        ilo_y = ilo @ wp.T + ihi @ wn.T + b
        mag = np.maximum(np.abs(ilo), np.abs(ihi)) @ np.abs(w).T + np.abs(b)
        ihi_y += SLACK * (1 + mag)
        ilo_y -= SLACK * (1 + mag)
        lo, hi = np.maximum(lo, ilo_y), np.minimum(hi, ihi_y)
        lower.append(lo)
        upper.append(hi)
        ilo, ihi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
    return Phases(tuple(lower), tuple(upper))


def spec_upper(gate: Gate, phases_: Phases, region: Relaxed, spec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(upper bound [R, S] of spec [R, S, d_G] . z over each region, the linear coefficients
    a [R, S, n] of that bound, for choosing where to split)."""
    a, d = _back(gate, phases_, spec, len(gate.weights) - 1)
    return linear_max(a, d, region), a


def margin_specs(d_g: int, k: int) -> np.ndarray:
    """[d_G - 1, d_G]: the rows e_k - e_j, j != k (the margins of sub-policy k over each other)."""
    rows = []
    for j in range(d_g):
        if j != k:
            row = np.zeros(d_g)
            row[k], row[j] = 1.0, -1.0
            rows.append(row)
    return np.array(rows)
