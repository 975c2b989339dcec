"""The gate as a mixed-integer linear program, solved with HiGHS (scipy.optimize.milp).

Each hidden ReLU h = relu(y), y = W h_prev + b, with pre-activation bounds [l, u] over the
region (``bounds.phases``: CROWN intersected with intervals, so the big-M constants are tight):

    u <= 0:   h = 0                          (stable inactive, no binary)
    l >= 0:   h = y                          (stable active, no binary)
    else:     h >= y,  h >= 0,  h <= y - l (1 - s),  h <= u s,   s in {0, 1}

which is exact: with s = 1, h = y >= 0; with s = 0, h = 0 >= y. The logits are linear in the
last hidden layer. A MILP's answer rests on HiGHS's tolerances (primal feasibility 1e-7,
integrality 1e-6 by default), not on exact arithmetic: ``prove`` reports which verdicts came
from it, and a solver that stops without an answer gives "unknown", never a proof.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcexport.analysis import bounds
from hcexport.analysis.domain import Relaxed


@dataclass(frozen=True)
class Encoding:
    """Variables: the input x (n), then per hidden layer its outputs h and binaries s."""

    n_vars: int
    rows: list
    """(coefficient dict {var: value}, lo, hi) linear constraints"""
    var_lo: np.ndarray
    var_hi: np.ndarray
    integral: np.ndarray
    logit: tuple[np.ndarray, np.ndarray]
    """(matrix [d_G, n_vars], offset [d_G]): the logits as linear functions of the variables"""
    x: slice


def encode(gate: bounds.Gate, region: Relaxed, r: int = 0,
           sectors: tuple[list[np.ndarray], ...] | None = None) -> Encoding:
    """The gate over region r of ``region`` (its box; a circle pair's polygon is added as
    constraints on the pair's two features). ``sectors``, per circle, a list of convex polygons
    whose union holds the pair instead (the outer polygons of the circle's arcs): a much tighter,
    still sound, relaxation of the circle, at one binary per polygon."""
    ph = bounds.phases(gate, region)
    n = gate.weights[0].shape[1]
    lo = [region.low[r]]
    hi = [region.high[r]]
    integral = [np.zeros(n)]
    rows: list = []
    offset = n
    prev_idx = np.arange(n)  # the variable index of each input of the current layer
    for i in range(len(gate.weights) - 1):
        w, b = gate.weights[i], gate.biases[i]
        width = w.shape[0]
        low, up = ph.lower[i][r], ph.upper[i][r]
        h_idx = offset + np.arange(width)
        s_idx = offset + width + np.arange(width)
        offset += 2 * width
        h_lo, h_hi = np.zeros(width), np.maximum(up, 0.0)
        s_lo, s_hi = np.zeros(width), np.ones(width)
        for t in range(width):
            neg = {int(prev_idx[j]): -float(w[t, j]) for j in np.flatnonzero(w[t])}
            y0 = float(b[t])
            h = int(h_idx[t])
            if up[t] <= 0:
                h_hi[t] = 0.0
                s_hi[t] = 0.0
            elif low[t] >= 0:
                s_lo[t] = 1.0
                rows.append(({h: 1.0, **neg}, y0, y0))                                         # h = y
            else:
                s = int(s_idx[t])
                rows.append(({h: 1.0, **neg}, y0, np.inf))                                     # h >= y
                rows.append(({h: 1.0, **neg, s: -float(low[t])}, -np.inf, y0 - float(low[t])))  # h <= y - l (1 - s)
                rows.append(({h: 1.0, s: -float(up[t])}, -np.inf, 0.0))                        # h <= u s
        lo += [h_lo, s_lo]
        hi += [h_hi, s_hi]
        integral += [np.zeros(width), np.ones(width)]
        prev_idx = h_idx
    w, b = gate.weights[-1], gate.biases[-1]
    mat = np.zeros((w.shape[0], offset))
    mat[:, prev_idx] = w
    for i, (c, verts) in enumerate(zip(region.circles, region.polygons)):
        if sectors is not None:
            # (cos, sin) in the union of the sector polygons: a vertex-weight formulation of the
            # disjunction, one binary per sector (the convex hull of each sector, exactly).
            cos_row: dict[int, float] = {c.cos: 1.0}
            sin_row: dict[int, float] = {c.sin: 1.0}
            rows += [(cos_row, 0.0, 0.0), (sin_row, 0.0, 0.0)]
            pick: dict[int, float] = {}
            for poly in sectors[i]:
                bin_var = offset
                weights = offset + 1 + np.arange(len(poly))
                offset += 1 + len(poly)
                lo += [np.zeros(1 + len(poly))]
                hi += [np.ones(1 + len(poly))]
                integral += [np.concatenate([[1.0], np.zeros(len(poly))])]
                cos_row.update({int(v): -float(p[0]) for v, p in zip(weights, poly)})
                sin_row.update({int(v): -float(p[1]) for v, p in zip(weights, poly)})
                rows.append(({**{int(v): 1.0 for v in weights}, bin_var: -1.0}, 0.0, 0.0))
                pick[bin_var] = 1.0
            rows.append((pick, 1.0, 1.0))
            continue
        # the pair's polygon as half-planes through consecutive vertices (counter-clockwise)
        v = np.unique(np.round(verts[r], 15), axis=0)
        if len(v) >= 3:
            centre = v.mean(0)
            order = np.argsort(np.arctan2(v[:, 1] - centre[1], v[:, 0] - centre[0]))
            v = v[order]
            for p, q in zip(v, np.roll(v, -1, axis=0)):
                nx, ny = q[1] - p[1], p[0] - q[0]  # outward normal of a counter-clockwise edge
                rows.append(({c.cos: nx, c.sin: ny}, -np.inf, nx * p[0] + ny * p[1] + 1e-12))
    mat = np.hstack([mat, np.zeros((mat.shape[0], offset - mat.shape[1]))])
    return Encoding(offset, rows, np.concatenate(lo), np.concatenate(hi), np.concatenate(integral), (mat, b), slice(0, n))


@dataclass(frozen=True)
class Solution:
    status: str
    """"feasible", "infeasible", or "unknown" (time limit, or any other solver stop)."""
    x: np.ndarray | None
    value: float | None
    message: str


def solve(enc: Encoding, objective: np.ndarray, extra: list, time_limit: float) -> Solution:
    """Minimise objective . vars subject to the encoding and ``extra`` constraints (same form)."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import lil_matrix

    rows = enc.rows + extra
    n_vars = len(objective)
    a = lil_matrix((len(rows), n_vars))
    lo = np.empty(len(rows))
    hi = np.empty(len(rows))
    for i, (coef, rl, rh) in enumerate(rows):
        for v, c in coef.items():
            a[i, v] = c
        lo[i], hi[i] = rl, rh
    var_lo = np.concatenate([enc.var_lo, np.full(n_vars - enc.n_vars, -np.inf)])
    var_hi = np.concatenate([enc.var_hi, np.full(n_vars - enc.n_vars, np.inf)])
    integral = np.concatenate([enc.integral, np.zeros(n_vars - enc.n_vars)])
    res = milp(objective, constraints=LinearConstraint(a.tocsr(), lo, hi), bounds=Bounds(var_lo, var_hi),
               integrality=integral, options={"time_limit": max(time_limit, 0.1), "presolve": True})
    if res.status == 0 and res.x is not None:
        return Solution("feasible", res.x, float(res.fun), res.message)
    if res.status == 2:
        return Solution("infeasible", None, None, res.message)
    return Solution("unknown", None, None, str(res.message))


def margin_at_least(enc: Encoding, k: int, t: float, time_limit: float) -> Solution:
    """Is there an input in the region with z_k - z_j >= t for every j != k? (a feasibility
    problem: HiGHS stops at the first point it finds)."""
    mat, off = enc.logit
    extra = []
    for j in range(mat.shape[0]):
        if j != k:
            row = mat[k] - mat[j]
            extra.append(({int(v): float(row[v]) for v in np.flatnonzero(row)}, t - float(off[k] - off[j]), np.inf))
    return solve(enc, np.zeros(enc.n_vars), extra, time_limit)


def exact_radius(gate: bounds.Gate, x0: np.ndarray, k0: int, width: np.ndarray, r_max: float,
                 time_limit: float) -> tuple[str, float | None]:
    """The smallest r <= r_max at which some j != k0 reaches z_j >= z_k0 on the box
    x0 +- r * width: ("exact", r), ("above", r_max) if none does, or ("unknown", None) when the
    ``time_limit`` seconds (for all the MILPs together) run out."""
    import time

    from hcexport.analysis.domain import boxes

    deadline = time.monotonic() + time_limit

    w = np.asarray(width, np.float64)
    region = boxes((x0 - r_max * w)[None], (x0 + r_max * w)[None])
    enc = encode(gate, region)
    n = len(x0)
    r_var = enc.n_vars
    mat, off = enc.logit
    best: float | None = None
    # Only the j that CROWN cannot rule out on the whole box need a MILP.
    spec = -bounds.margin_specs(mat.shape[0], k0)[None]
    ub, _ = bounds.spec_upper(gate, bounds.phases(gate, region), region, spec)
    others = [j for j in range(mat.shape[0]) if j != k0]
    for j, upper in zip(others, ub[0]):
        if upper < 0:  # z_j - z_k0 < 0 on the whole box: j never catches up
            continue
        extra = []
        for i in range(n):  # |x_i - x0_i| <= r w_i
            extra.append(({i: 1.0, r_var: -float(w[i])}, -np.inf, float(x0[i])))
            extra.append(({i: 1.0, r_var: float(w[i])}, float(x0[i]), np.inf))
        row = mat[j] - mat[k0]
        coef = {int(v): float(row[v]) for v in np.flatnonzero(row)}
        extra.append((coef, float(off[k0] - off[j]), np.inf))
        extra.append(({r_var: 1.0}, 0.0, r_max if best is None else best))
        objective = np.zeros(enc.n_vars + 1)
        objective[r_var] = 1.0
        if time.monotonic() >= deadline:
            return "unknown", None
        sol = solve(enc, objective, extra, deadline - time.monotonic())
        if sol.status == "unknown":
            return "unknown", None
        if sol.status == "feasible" and sol.value is not None:
            best = sol.value if best is None else min(best, sol.value)
    return ("above", r_max) if best is None else ("exact", best)
