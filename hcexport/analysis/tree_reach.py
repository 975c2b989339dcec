"""Reachability of a tree gate's sub-policies over a domain, decided exactly by its leaves.

A tree gate (hcexport.tree) chooses k by float32 comparisons only, so the float32 observations
reaching leaf j are exactly a box of float32 intervals (``TreeGate.boxes``: x[f] <= t on the way
left, x[f] >= nextafter(t) on the way right). Sub-policy k is reachable over a domain iff some
leaf choosing k has a box that meets the domain's physical float32 observations:

  * every feature not in a cos/sin pair: the float32 interval box[f] intersected with the
    domain's [lo, hi] holds a float32 value;
  * every cos/sin pair: the 2-D box of the pair holds a float32 point (c, s) with
    |c^2 + s^2 - 1| <= ON_CIRCLE (the domain's test of a physical observation).

The first is decided exactly. For a pair, r^2 = c^2 + s^2 ranges over [near, far] on the box
(it is connected), so the box holds no physical point when far < 1 - ON_CIRCLE or near >
1 + ON_CIRCLE: unreachable, proven. Otherwise candidates are tried (the box's corners, where the
unit circle crosses its edges, arc midpoints, the centre pushed onto the circle), each rounded
to float32, inside the box by float32 comparison and on the circle within ON_CIRCLE: the first
that passes is the witness. (A box that meets the circle within ON_CIRCLE / 2 always holds one:
rounding a point inside it to the nearest float32 stays in the box, whose bounds are float32,
and moves r^2 by about 1e-7 only.) A leaf left undecided by both (a box that only grazes the
annulus, never seen) is "unknown", and so is its sub-policy if no other leaf decides it.

Every witness is checked by the tree itself (``TreeGate.choose``) before it is returned; there is
no rounding bound, so delta is 0 and every backend must choose k at the witness exactly.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from hcexport.analysis.domain import ON_CIRCLE, Domain
from hcexport.analysis.radii import R_MAX, Radii
from hcexport.analysis.reach import Reachability, Verdict
from hcexport.policy import PiecewiseLinearPolicy

METHOD = "leaf boxes (exact)"


def _f32_in(lo: float, hi: float) -> float | None:
    """A float32 value v with lo <= v <= hi (float64 bounds), or None if the interval holds none."""
    if lo > hi:
        return None
    mid = np.float32((lo + hi) / 2.0)
    for v in (mid, np.float32(lo), np.float32(hi)):
        if lo <= float(v) <= hi:
            return float(v)
    v = np.float32(lo)
    if float(v) < lo:
        v = np.nextafter(v, np.float32(np.inf))
    return float(v) if float(v) <= hi else None


def _pair_point(cl: float, ch: float, sl: float, sh: float) -> tuple[str, tuple[float, float] | None]:
    """("reachable", (c, s)) with a physical float32 point in the box [cl, ch] x [sl, sh],
    ("unreachable", None) when the box holds none (proven), or ("unknown", None)."""
    if cl > ch or sl > sh:
        return "unreachable", None
    near = sum(0.0 if lo <= 0 <= hi else min(lo * lo, hi * hi) for lo, hi in ((cl, ch), (sl, sh)))
    far = max(cl * cl, ch * ch) + max(sl * sl, sh * sh)
    if far < 1.0 - ON_CIRCLE or near > 1.0 + ON_CIRCLE:
        return "unreachable", None
    angles = [0.0, math.pi / 2, math.pi, -math.pi / 2]
    for c in (cl, ch):
        if -1.0 <= c <= 1.0:
            a = math.acos(c)
            angles += [a, -a]
    for s in (sl, sh):
        if -1.0 <= s <= 1.0:
            a = math.asin(s)
            angles += [a, math.pi - a]
    angles = sorted(set(angles))
    angles += [(a + b) / 2 for a, b in zip(angles, angles[1:])] + [(angles[-1] + angles[0] + 2 * math.pi) / 2]
    cx, cy = (cl + ch) / 2, (sl + sh) / 2
    points = [(cl, sl), (cl, sh), (ch, sl), (ch, sh)]
    if cx or cy:
        angles.append(math.atan2(cy, cx))
    points += [(math.cos(a), math.sin(a)) for a in angles]
    for c, s in points:
        # nudge toward the inside of the box by one float32 step if rounding leaves it
        for c32, s32 in ((np.float32(c), np.float32(s)),
                         (np.float32(min(max(c, cl), ch)), np.float32(min(max(s, sl), sh)))):
            c64, s64 = float(c32), float(s32)
            if cl <= c64 <= ch and sl <= s64 <= sh and abs(c64 * c64 + s64 * s64 - 1.0) <= ON_CIRCLE:
                return "reachable", (c64, s64)
    return "unknown", None


def leaf_witness(policy: PiecewiseLinearPolicy, domain: Domain, lo: np.ndarray, hi: np.ndarray
                 ) -> tuple[str, np.ndarray | None]:
    """(verdict, float32 witness or None) for one leaf box [lo, hi] (float32 bounds) over ``domain``."""
    n = policy.obs_dim
    blo = np.maximum(lo.astype(np.float64), domain.low)
    bhi = np.minimum(hi.astype(np.float64), domain.high)
    x = np.zeros(n, np.float64)
    for f in domain.free:
        v = _f32_in(float(blo[f]), float(bhi[f]))
        if v is None:
            return "unreachable", None
        x[f] = v
    verdict = "reachable"
    for c in domain.circles:
        # the pair's box in float32 terms: tighten the domain's float64 bounds to float32 values inside them
        cl, ch = _f32_bounds(blo[c.cos], bhi[c.cos])
        sl, sh = _f32_bounds(blo[c.sin], bhi[c.sin])
        pair, point = _pair_point(cl, ch, sl, sh)
        if pair == "unreachable":
            return "unreachable", None
        if point is None:
            verdict = "unknown"
            continue
        x[c.cos], x[c.sin] = point
    return (verdict, x.astype(np.float32)) if verdict == "reachable" else (verdict, None)


def _f32_bounds(lo: float, hi: float) -> tuple[float, float]:
    """The smallest float32 >= lo and the largest <= hi (the float32 values of [lo, hi])."""
    a, b = np.float32(lo), np.float32(hi)
    if float(a) < lo:
        a = np.nextafter(a, np.float32(np.inf))
    if float(b) > hi:
        b = np.nextafter(b, np.float32(-np.inf))
    return float(a), float(b)


def decide(policy: PiecewiseLinearPolicy, domain: Domain) -> tuple[Reachability, list[dict[str, Any]]]:
    """(one Verdict per sub-policy, one row per leaf: node, k, verdict, witness). Exact; no time limit."""
    tree = policy.tree
    assert tree is not None, "tree_reach.decide needs a tree-gated policy"
    t0 = time.monotonic()
    leaves: list[dict[str, Any]] = []
    for j, lo, hi in tree.boxes(policy.obs_dim):
        verdict, w = leaf_witness(policy, domain, lo, hi)
        if w is not None:
            assert domain.physical32(w[None])[0] and int(tree.choose(w)[0]) == int(tree.leaf[j]), (j, w)
        leaves.append({"leaf": int(j), "k": int(tree.leaf[j]), "verdict": verdict,
                       "witness": None if w is None else [float(v) for v in w]})
    verdicts = []
    elapsed = time.monotonic() - t0
    for k in range(policy.num_subpolicies):
        mine = [r for r in leaves if r["k"] == k]
        hit = next((r for r in mine if r["verdict"] == "reachable"), None)
        if hit is not None:
            verdicts.append(Verdict(k, "reachable", METHOD, elapsed / policy.num_subpolicies,
                                    witness=np.array(hit["witness"], np.float32), witness_margin=1.0,
                                    upper_bound=1.0, best_margin=1.0, regions=len(mine)))
        elif any(r["verdict"] == "unknown" for r in mine):
            verdicts.append(Verdict(k, "unknown", METHOD, elapsed / policy.num_subpolicies, regions=len(mine)))
        else:  # every leaf of k is empty over the domain, or no leaf chooses k
            verdicts.append(Verdict(k, "unreachable", METHOD, elapsed / policy.num_subpolicies,
                                    upper_bound=-1.0, regions=len(mine)))
    return Reachability(tuple(verdicts), 0.0, 0, time.monotonic() - t0, domain), leaves


def exact_radii(policy: PiecewiseLinearPolicy, obs: np.ndarray, width: np.ndarray) -> Radii:
    """The exact noise radius of each float32 observation under a tree gate (hcexport.analysis.radii's
    noise model: feature i off by up to r * width_i): the smallest r at which the box x +- r * width
    meets the box of a leaf choosing another sub-policy, min over those leaves of
    max_i dist_i / width_i, dist_i the distance from x_i to the leaf's [lo_i, hi_i]. Noise strictly
    below it never changes k; at it, some perturbation does. Capped at radii.R_MAX."""
    tree = policy.tree
    assert tree is not None
    x = np.asarray(obs, np.float32).astype(np.float64).reshape(-1, policy.obs_dim)
    w = np.asarray(width, np.float64)
    k = tree.choose(x)
    r = np.full(len(x), R_MAX)
    for j, lo, hi in tree.boxes(policy.obs_dim):
        if np.any(lo > hi):
            continue
        d = np.maximum(np.maximum(lo.astype(np.float64) - x, x - hi.astype(np.float64)), 0.0) / w
        other = k != int(tree.leaf[j])
        r = np.where(other, np.minimum(r, d.max(axis=1)), r)
    return Radii(r, k, w)


def edge_points(policy: PiecewiseLinearPolicy, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """float32 [P, n] probe observations for a tree gate: for every leaf whose box meets [low, high],
    its "edge" point (each feature the path bounds set to that bound: exactly a threshold t where
    the path went left, the next float32 above t where it went right; the others mid-box), which
    must reach that leaf, and for every feature bounded above, the same point one float32 past
    the bound, which must leave it. A backend that compares x < t, or x <= t with a threshold off
    by one ulp, chooses otherwise at one of them."""
    tree = policy.tree
    assert tree is not None
    big = np.float32(np.finfo(np.float32).max)
    mid = ((np.asarray(low, np.float64) + np.asarray(high, np.float64)) / 2).astype(np.float32)
    out = []
    for _, lo, hi in tree.boxes(policy.obs_dim):
        if np.any(lo > hi):
            continue
        p = np.clip(mid, lo, hi)
        upper, lower = hi < big, lo > -big
        p = np.where(upper, hi, np.where(lower, lo, p)).astype(np.float32)
        out.append(p)
        for f in np.nonzero(upper)[0]:
            q = p.copy()
            q[f] = np.nextafter(hi[f], np.float32(np.inf))
            out.append(q)
        for f in np.nonzero(lower)[0]:
            q = p.copy()
            q[f] = np.nextafter(lo[f], np.float32(-np.inf))
            out.append(q)
    return np.array(out, np.float32).reshape(-1, policy.obs_dim)
