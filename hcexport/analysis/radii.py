"""How much sensor noise can change the gate's choice: a certified radius per observation.

Noise is modelled as a bounded error on each sensor reading, independent per feature (it need
not keep a cos/sin pair on the circle), scaled to the feature's training range: at radius r,
feature i may be off by up to r * width_i, width_i = max_i - min_i of the training ranges. The
certified radius of an observation x0 whose float64 choice is k0 is the largest r (found by
bisection to within a factor of 1 + TOL) for which the CROWN lower bound (``bounds``) of every
z_k0 - z_j over the box x0 +- r * width exceeds delta, the float32 rounding bound over that box:
inside it every float32 backend keeps k0, whatever the noise. It is a lower bound on the true
radius; ``milp.exact_radius`` computes the true one for a sample.

An observation whose own margin is within rounding (a tie) gets radius 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcexport.analysis import bounds
from hcexport.analysis.domain import boxes
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import gate_error_over_box, gate_forward

R_MAX = 1.0
"""The largest radius tried (the whole width of the training range)."""
TOL = 0.01
"""Relative precision of the bisection."""
CHUNK = 256


@dataclass(frozen=True)
class Radii:
    radius: np.ndarray
    """float64 [N]: certified radius of each observation, a fraction of the training range."""
    k: np.ndarray
    """int [N]: the float64 choice at each observation."""
    width: np.ndarray
    """float64 [n]: the training range widths the radii are relative to."""

    def summary(self) -> dict:
        """min, 1 %, 50 % and the share of observations above 0.1 % and 1 % of the range."""
        r = self.radius
        if not len(r):
            return {"observations": 0}
        return {"observations": int(len(r)), "min": float(r.min()), "p1": float(np.percentile(r, 1)),
                "p50": float(np.percentile(r, 50)), "above_0.1%": float(np.mean(r > 1e-3)),
                "above_1%": float(np.mean(r > 1e-2))}


def _lower_margin(gate: bounds.Gate, low: np.ndarray, high: np.ndarray, k: np.ndarray) -> np.ndarray:
    """CROWN lower bound [R] of min_j (z_k - z_j) over the boxes [low, high] (k per box)."""
    region = boxes(low, high)
    ph = bounds.phases(gate, region)
    d = gate.num_outputs
    spec = np.zeros((len(k), d - 1, d))
    for r, kk in enumerate(k):
        spec[r] = -bounds.margin_specs(d, int(kk))
    ub, _ = bounds.spec_upper(gate, ph, region, spec)
    return -ub.max(1)


def certified_radii(policy: PiecewiseLinearPolicy, obs: np.ndarray, width: np.ndarray) -> Radii:
    """Certified radii of float32 observations [N, n] (see the module docstring)."""
    x = np.asarray(obs, np.float32).astype(np.float64).reshape(-1, policy.obs_dim)
    w = np.asarray(width, np.float64)
    gate = bounds.Gate.of(policy)
    fwd = gate_forward(policy, x)
    k = fwd.reference_k
    out = np.zeros(len(x))
    if policy.num_subpolicies < 2:
        return Radii(np.full(len(x), R_MAX), k, w)
    for start in range(0, len(x), CHUNK):
        xs, ks = x[start:start + CHUNK], k[start:start + CHUNK]
        # delta for each box: the rounding bound over the largest box tried, which holds for
        # every smaller one.
        lo_r = np.zeros(len(xs))
        hi_r = np.full(len(xs), R_MAX)
        ok_top = _holds(policy, gate, xs, ks, w, hi_r)
        lo_r[ok_top] = R_MAX
        ok0 = _holds(policy, gate, xs, ks, w, np.zeros(len(xs)))
        active = ~ok_top & ok0
        # Bisect in log space from 1e-9 of the range up to R_MAX.
        lo_r[active] = 1e-9
        tiny = _holds(policy, gate, xs[active], ks[active], w, lo_r[active])
        idx = np.flatnonzero(active)
        lo_r[idx[~tiny]] = 0.0
        active[idx[~tiny]] = False
        while True:
            idx = np.flatnonzero(active & (hi_r > lo_r * (1 + TOL)))
            if not len(idx):
                break
            mid = np.sqrt(lo_r[idx] * hi_r[idx])
            ok = _holds(policy, gate, xs[idx], ks[idx], w, mid)
            lo_r[idx[ok]] = mid[ok]
            hi_r[idx[~ok]] = mid[~ok]
        out[start:start + CHUNK] = lo_r
    return Radii(out, k, w)


def _holds(policy: PiecewiseLinearPolicy, gate: bounds.Gate, x: np.ndarray, k: np.ndarray, w: np.ndarray,
           r: np.ndarray) -> np.ndarray:
    """bool [N]: whether every float32 evaluation keeps k[i] on the box x[i] +- r[i] * w."""
    if not len(x):
        return np.zeros(0, bool)
    low = x - r[:, None] * w
    high = x + r[:, None] * w
    lower = _lower_margin(gate, low, high, k)
    e = np.sort(gate_error_over_box(policy, low, high), axis=-1)
    return lower > e[:, -1] + e[:, -2]


def attack_radius(gate: bounds.Gate, x0: np.ndarray, k0: int, width: np.ndarray, r_max: float = R_MAX,
                  steps: int = 40) -> float | None:
    """An upper bound on the true radius: the smallest r (bisected to TOL) at which projected
    sign-gradient ascent on max_j (z_j - z_k0) inside x0 +- r * width finds a point where some
    other sub-policy's exact logit reaches z_k0; None if none is found up to r_max."""
    x0 = np.asarray(x0, np.float64)
    w = np.asarray(width, np.float64)
    d = gate.num_outputs

    def flips(r: float) -> bool:
        others = [j for j in range(d) if j != k0]
        # one start per competitor, at x0, and the ascent pushes toward it
        x = np.repeat(x0[None], len(others), axis=0)
        js = np.array(others)
        for _ in range(steps):
            z = gate.forward(x)
            if np.any(z[np.arange(len(js)), js] >= z[:, k0]):
                return True
            g = -gate.margin_gradient(x, k0, js)
            x = np.clip(x + (r / 8) * w * np.sign(g), x0 - r * w, x0 + r * w)
        z = gate.forward(x)
        return bool(np.any(z[np.arange(len(js)), js] >= z[:, k0]))

    if not flips(r_max):
        return None
    lo, hi = 0.0, r_max
    while hi - lo > TOL * hi:
        mid = (lo + hi) / 2
        if flips(mid):
            hi = mid
        else:
            lo = mid
    return hi


def training_widths(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """float64 [n]: max - min of each feature's training range (what radii are fractions of); a
    one-line refusal for a policy without ranges or with a range 0 wide."""
    r = policy.need_ranges("noise radii")
    width = r.max.astype(np.float64) - r.min.astype(np.float64)
    if not np.all(width > 0):
        i = int(np.flatnonzero(~(width > 0))[0])
        raise BadInput(f"feature {i} ({policy.feature_names[i]!r}) has a training range 0 wide; radii are fractions "
                       "of the range, so measure ranges where it varies (--ranges-from-episodes N)")
    return width
