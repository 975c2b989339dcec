"""Observations that make every sub-policy act, for verify's open-loop check (and the boundary
points of compile's int8 report).

Episodes visit only the regions a good controller reaches: the bundled cartpole's gate
chooses 5 of its 8 sub-policies there, so a fault in the other 3 would never show. Beside the
episodes' observations, verify feeds every backend these probe sets:

    random     uniform in a box around the visited range (its width again on each side, and
               at least [-4, 4]), and normal with scale 2 around 0, where a trained gate
               draws its boundaries
    boundary   pairs of random observations with different float64 choices, bisected 40
               times onto the boundary between their sub-policies: near-exact ties, where
               float32 backends may legitimately differ within the certified bound
    searched   for each sub-policy that no observation so far chose, a projected
               subgradient ascent of its logit margin from random starts in the box; each
               point found, and the boundary between it and where it started, are added
    witness    for each sub-policy that hcexport.analysis.reach proves reachable over the
               training domain (the training ranges, cos/sin pairs on the unit circle), its
               witness: a physical float32 observation where every gap z_k - z_j exceeds the
               certified float32 rounding bound, so every float32 backend must choose k there
               (``check_witnesses``: choosing otherwise fails verify, whatever --bound-scale
               says); boundary-only witnesses (ties within rounding) are compared, not required.
               A policy without training ranges, or of a task hcexport does not offer, has none,
               and the report says why (hcexport.pipeline.reachability finds them).

A sub-policy that no search reaches may be dead (``reach`` then says so, within its time
limit). Its coefficients are still compared: verify also forces every sub-policy through
``act_subpolicy`` on a sample of the random observations.

Everything is seeded, so a verify run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hcexport.analysis import domain as dm
from hcexport.analysis import reach, tree_reach
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import reference_k

RANDOM = 4000
BOUNDARY = 1000
BISECTIONS = 40
SEARCH_STARTS = 64
SEARCH_STEPS = 150
FORCED = 256
"""Observations on which every sub-policy is forced through act_subpolicy."""
REACH_TIME_LIMIT = 20.0
"""Seconds for reach.decide over all sub-policies (about 0.5 s on the bundled gates); a
sub-policy it leaves unknown just has no witness."""
@dataclass
class Witnesses:
    """The reachability verdicts of the reference policy over its training domain, and the
    witnesses every float32 backend must choose (``x``, ``k``: the reachable verdicts whose
    certificate verify checks again with reach.certified)."""

    verdicts: tuple[reach.Verdict, ...] = ()
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    """float32 [W, n]: one certified witness per reachable sub-policy."""
    k: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ties: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    """float32 [T, n]: the boundary-only verdicts' tie points (compared, not required)."""
    seconds: float = 0.0
    time_limit: float = REACH_TIME_LIMIT
    delta: float | None = None
    domain: str | None = None
    relaxation: str | None = None
    skipped: str | None = None
    """Why no verdict was sought (no training ranges, a task hcexport does not offer), else None."""
    space: dm.Domain | None = field(default=None, repr=False)
    """The training domain itself, which tells physical probe points from the others."""

    def count(self, verdict: str) -> int:
        return sum(v.verdict == verdict for v in self.verdicts)

    def to_json(self) -> dict[str, Any]:
        return {"skipped": self.skipped, "time_limit": self.time_limit, "seconds": round(self.seconds, 3),
                "domain": self.domain, "relaxation": self.relaxation, "delta": self.delta,
                "counts": {v: self.count(v) for v in reach.VERDICTS},
                "verdicts": [v.to_dict() for v in self.verdicts],
                "required": [{"k": int(k), "witness": [float(v) for v in x]} for k, x in zip(self.k, self.x)]}


def check_witnesses(w: Witnesses, k: np.ndarray) -> dict[str, Any]:
    """A backend's choices ``k`` at ``w.x``: how many are the witness's sub-policy, and the first
    that is not (sub-policy, what was chosen, observation)."""
    k = np.asarray(k, np.int64).reshape(-1)
    miss = np.flatnonzero(k != w.k)
    first = None
    if len(miss):
        i = int(miss[0])
        first = {"subpolicy": int(w.k[i]), "backend_subpolicy": int(k[i]),
                 "observation": [float(v) for v in w.x[i]]}
    return {"witnesses": int(len(w.k)), "chosen": int(len(w.k) - len(miss)), "first_miss": first}


@dataclass
class Probes:
    sets: dict[str, np.ndarray]
    """{"random", "boundary", "searched", and "witness" when verdicts were sought}: float32 [N, obs_dim] each."""
    box_low: np.ndarray
    box_high: np.ndarray
    chosen: dict[str, list[int]] = field(default_factory=dict)
    """Per set, the sub-policies the float64 reference chooses on it."""
    unreached: list[int] = field(default_factory=list)
    """Sub-policies no probe observation chose (the search found no region)."""
    in_domain: dict[str, int] | None = None
    """Per set, how many of its points are physical: in the training domain (the box, each cos/sin
    pair on the circle within ON_CIRCLE), the set a reachability verdict is about; None without one."""
    chosen_in_domain: dict[str, list[int]] | None = None
    """Per set, the sub-policies the float64 reference chooses at its physical points."""

    @property
    def forced(self) -> np.ndarray:
        return self.sets["random"][:FORCED]

    def to_json(self) -> dict:
        return {"counts": {k: int(len(v)) for k, v in self.sets.items()},
                "box_low": [float(v) for v in self.box_low], "box_high": [float(v) for v in self.box_high],
                "chosen": self.chosen, "unreached": self.unreached, "forced_observations": int(len(self.forced)),
                "in_domain": self.in_domain, "chosen_in_domain": self.chosen_in_domain}


def bisect(policy: PiecewiseLinearPolicy, a: np.ndarray, b: np.ndarray, iterations: int = BISECTIONS) -> np.ndarray:
    """Points on the segments a[i] -> b[i] where the float64 choice changes (a and b must choose
    differently): bisected ``iterations`` times, keeping the end that chooses a's sub-policy."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ka = reference_k(policy, a)
    lo, hi = np.zeros(len(a)), np.ones(len(a))
    for _ in range(iterations):
        mid = (lo + hi) / 2
        same = reference_k(policy, a + mid[:, None] * (b - a)) == ka
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    return (a + lo[:, None] * (b - a)).astype(np.float32)


def choices(policy: PiecewiseLinearPolicy, x: np.ndarray) -> np.ndarray:
    """The float64 reference's sub-policy for every row of x (empty for no rows)."""
    return reference_k(policy, x) if len(x) else np.zeros(0, np.int64)


def boundary_pairs(policy: PiecewiseLinearPolicy, x: np.ndarray, k: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Up to ``n`` boundary points bisected between random pairs of ``x`` (whose choices are ``k``)
    that choose differently."""
    if policy.num_subpolicies < 2 or len(x) < 2:
        return np.zeros((0, policy.obs_dim), np.float32)
    i, j = rng.integers(0, len(x), (2, 8 * n))
    keep = k[i] != k[j]
    i, j = i[keep][:n], j[keep][:n]
    return bisect(policy, x[i], x[j])


def margin_gradient(policy: PiecewiseLinearPolicy, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(margin, d margin / d x) of sub-policy k at float64 points x, where margin = z_k - max of the
    other logits. The gate is piecewise linear, so the gradient is exact inside each region."""
    h = np.asarray(x, np.float64)
    masks = []
    for layer in policy.gate[:-1]:
        a = h @ layer.weight.T.astype(np.float64) + layer.bias.astype(np.float64)
        masks.append(a > 0)
        h = np.maximum(a, 0.0)
    last = policy.gate[-1]
    w = last.weight.astype(np.float64)
    z = h @ w.T + last.bias.astype(np.float64)
    others = z.copy()
    others[:, k] = -np.inf
    j = np.argmax(others, axis=1)
    rows = np.arange(len(z))
    margin = z[:, k] - z[rows, j]
    v = w[k][None, :] - w[j]
    for layer, mask in zip(reversed(policy.gate[:-1]), reversed(masks)):
        v = (v * mask) @ layer.weight.astype(np.float64)
    return margin, v


def search(policy: PiecewiseLinearPolicy, k: int, low: np.ndarray, high: np.ndarray,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(points where the reference chooses k, the starts they came from): projected subgradient
    ascent of k's margin, normalised steps shrinking from a tenth of the box; a random step
    where the gradient vanishes (the margin is flat there)."""
    width = high - low
    start = low + rng.random((SEARCH_STARTS, policy.obs_dim)) * width
    x = start.copy()
    found = np.zeros(len(x), bool)
    for t in range(SEARCH_STEPS):
        margin, g = margin_gradient(policy, x, k)
        found |= (margin > 0) & (reference_k(policy, x) == k)
        if found.all():
            break
        g = g * width  # step in box-relative units
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        flat = norm[:, 0] < 1e-12  # every ReLU that matters is off here: wander instead
        g[flat] = rng.standard_normal((int(flat.sum()), policy.obs_dim)) * width
        norm[flat] = np.linalg.norm(g[flat], axis=1, keepdims=True)
        step = 0.1 * (1.0 - t / SEARCH_STEPS) * width * g / np.maximum(norm, 1e-300)
        x = np.where(found[:, None], x, np.clip(x + step, low, high))
    x32 = x.astype(np.float32)
    ok = found & (reference_k(policy, x32) == k)
    return x32[ok], start[ok].astype(np.float32)


def probes(policy: PiecewiseLinearPolicy, visited: np.ndarray, seed: int = 0,
           witnesses: Witnesses | None = None) -> Probes:
    """The probe sets for ``policy`` around the observations ``visited`` in the episodes, with
    the reachability ``witnesses`` (required and tie points) as the set "witness" if given."""
    rng = np.random.default_rng(seed)
    n = policy.obs_dim
    visited = np.asarray(visited, np.float64).reshape(-1, n)
    vmin = visited.min(axis=0) if len(visited) else np.zeros(n)
    vmax = visited.max(axis=0) if len(visited) else np.zeros(n)
    w = vmax - vmin
    low, high = np.minimum(vmin - w, -4.0), np.maximum(vmax + w, 4.0)
    half = RANDOM // 2
    random = np.concatenate([low + rng.random((half, n)) * (high - low),
                             rng.standard_normal((RANDOM - half, n)) * 2.0]).astype(np.float32)
    k_random = choices(policy, random)
    boundary = boundary_pairs(policy, random.astype(np.float64), k_random, BOUNDARY, rng)
    k_boundary = choices(policy, boundary)
    seen = set(k_random.tolist()) | set(k_boundary.tolist())
    found: list[np.ndarray] = []
    if policy.tree is not None:  # every leaf, exactly on its thresholds and one float32 past them
        found.append(tree_reach.edge_points(policy, low, high))
        seen = set(range(policy.num_subpolicies))
    for k in range(policy.num_subpolicies):
        if k in seen:
            continue
        pts, starts = search(policy, k, low, high, rng)
        if len(pts):
            pts, starts = pts[:16], starts[:16]
            differ = reference_k(policy, starts) != k
            found += [pts, bisect(policy, pts[differ], starts[differ])]
    searched = np.concatenate(found) if found else np.zeros((0, n), np.float32)
    sets = {"random": random, "boundary": boundary, "searched": searched}
    if witnesses is not None and witnesses.skipped is None:
        sets["witness"] = np.concatenate([witnesses.x, witnesses.ties]).astype(np.float32).reshape(-1, n)
    ks = {"random": k_random, "boundary": k_boundary}  # each set's choices computed once
    chosen = {name: sorted({int(v) for v in (ks[name] if name in ks else choices(policy, x))})
              for name, x in sets.items()}
    reached = set().union(*chosen.values())
    in_domain = chosen_in = None
    space = witnesses.space if witnesses is not None else None
    if space is not None:  # physical points apart: a verdict speaks of them only
        inside = {name: space.physical32(x) if len(x) else np.zeros(0, bool) for name, x in sets.items()}
        in_domain = {name: int(v.sum()) for name, v in inside.items()}
        chosen_in = {name: sorted({int(v) for v in (ks[name][inside[name]] if name in ks else
                                                     choices(policy, x[inside[name]]))})
                     for name, x in sets.items()}
    return Probes(sets, low.astype(np.float32), high.astype(np.float32), chosen,
                  [k for k in range(policy.num_subpolicies) if k not in reached], in_domain, chosen_in)
