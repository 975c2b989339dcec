"""The set of observations a proof is about: a box of per-feature [lo, hi], and the unit circles
that cos/sin pairs lie on.

A box alone treats cos(phi) and sin(phi) as independent, so a proof over it covers unphysical
points (cos^2 + sin^2 = 0.3) and a witness found in it may be one. The domain therefore holds
each such pair as a ``Circle`` and is searched in *parameter* space: every feature not in a
pair is its own parameter, and each pair is one angle phi, with (cos phi, sin phi) kept inside
the box too.

For bounds, a region of parameter space is relaxed to a convex set of feature space (``Relaxed``):
the box features keep their interval; a pair's arc phi in [a, b] is replaced by a polygon that
contains it, the triangle of the chord and the two tangents at the ends, clipped by the box.
That polygon is a sound outer approximation of the arc, and it shrinks onto the arc as the arc
is split, so branch and bound converges on the physical set. The arc is widened by ``WIDEN`` rad
on each side before the triangle is formed, which covers the float64 rounding of cos, sin and
the clip (about 1e-16) with a wide margin; a proof rests on that.

A witness is a float32 observation: the box features inside [lo, hi], each pair
(float32(cos phi), float32(sin phi)) inside the box and on the circle within ``ON_CIRCLE``.
That is also what prove and verify call physical (``physical32``), and such a pair lies up to
5e-7 off the circle, so each polygon holds the whole band 1 - ON_CIRCLE <= c^2 + s^2 <= 1 +
ON_CIRCLE over its arc, not only the arc (``band``): a proof over the domain is then a statement
about exactly the points ``physical32`` accepts, every float32 observation that counts as
physical included.

A domain can be grown (``grow``): every bound moved out by s times the box's width, a cos/sin
feature clipped to [-1, 1], where its physics bounds it. Prove's widening margin (``reach.widen``)
decides its verdicts again over grown domains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy

WIDEN = 1e-9
"""rad added to each end of an arc before its outer triangle is built (covers float64 rounding)."""
ON_CIRCLE = 1e-6
"""A witness's |cos^2 + sin^2 - 1| must be at most this (float32 rounding gives about 1.2e-7)."""
BAND_SLACK = 1e-12
"""Added to the band's outer radius and taken from its inner one, on top of sqrt(1 +- ON_CIRCLE):
physical32 sums the squares in float64 (relative error about 2e-16), so a point it accepts has a
true radius within 1e-15 of the band."""
ROOT_ARC = math.pi / 8
"""The longest arc one triangle of an outer polygon covers (the polygon of a whole circle is the
circumscribed 16-gon)."""


@dataclass(frozen=True)
class Circle:
    """Features ``cos`` and ``sin`` are the cosine and sine of one angle."""

    cos: int
    sin: int


@dataclass(frozen=True)
class Domain:
    low: np.ndarray
    """float64 [n]: per-feature lower bound."""
    high: np.ndarray
    """float64 [n]: per-feature upper bound."""
    circles: tuple[Circle, ...]
    source: str
    """Where the box came from, in words ("training ranges (episodes:20)", a file name)."""

    def __post_init__(self) -> None:
        low = np.asarray(self.low, np.float64).copy()
        high = np.asarray(self.high, np.float64).copy()
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        low.setflags(write=False)
        high.setflags(write=False)
        if low.ndim != 1 or low.shape != high.shape:
            raise BadInput(f"the box has {low.shape} lower and {high.shape} upper bounds")
        for i in range(len(low)):
            if not (math.isfinite(low[i]) and math.isfinite(high[i])):
                raise BadInput(f"box feature {i}: [{low[i]!r}, {high[i]!r}] is not finite")
            if low[i] > high[i]:
                raise BadInput(f"box feature {i}: lo {low[i]!r} > hi {high[i]!r}")
        used = [i for c in self.circles for i in (c.cos, c.sin)]
        if len(set(used)) != len(used) or any(not 0 <= i < len(low) for i in used):
            raise BadInput(f"circle pairs {[(c.cos, c.sin) for c in self.circles]} overlap or leave the features")
        for c in self.circles:
            # A box meets the circle exactly when the circle's radius lies between the box's
            # nearest and farthest points from the origin (the box is connected).
            near = sum(0.0 if lo <= 0 <= hi else min(lo * lo, hi * hi)
                       for lo, hi in ((low[c.cos], high[c.cos]), (low[c.sin], high[c.sin])))
            far = max(low[c.cos] ** 2, high[c.cos] ** 2) + max(low[c.sin] ** 2, high[c.sin] ** 2)
            if not near <= 1.0 <= far:
                raise BadInput(f"features {c.cos} and {c.sin} are cos/sin of one angle, and their box "
                               f"[{low[c.cos]}, {high[c.cos]}] x [{low[c.sin]}, {high[c.sin]}] misses the unit circle")

    @property
    def n(self) -> int:
        return len(self.low)

    @property
    def free(self) -> tuple[int, ...]:
        """Features that are their own parameter (not in a circle pair)."""
        used = {i for c in self.circles for i in (c.cos, c.sin)}
        return tuple(i for i in range(self.n) if i not in used)

    @property
    def n_params(self) -> int:
        return len(self.free) + len(self.circles)

    def root(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole domain as one region of parameter space: (lo [1, p], hi [1, p]), each angle
        over (-pi, pi]."""
        free = list(self.free)
        lo = np.concatenate([self.low[free], np.full(len(self.circles), -math.pi)])[None]
        hi = np.concatenate([self.high[free], np.full(len(self.circles), math.pi)])[None]
        return lo, hi

    def relaxation(self) -> str:
        """What a proof over this domain assumes, in words."""
        if not self.circles:
            return "the box itself (no relaxation)"
        pairs = ", ".join(f"({c.cos}, {c.sin})" for c in self.circles)
        return (f"the box, with feature pairs {pairs} on the unit circle within {ON_CIRCLE:g} (|cos^2 + sin^2 - 1| "
                f"<= {ON_CIRCLE:g}: every float32 pair prove and verify call physical); each arc, with that band "
                f"around it, is bounded by the polygon of its chords and end tangents (arcs widened by {WIDEN:g} rad), "
                "clipped by the box")

    def features(self, params: np.ndarray) -> np.ndarray:
        """float64 [N, n] observations at parameter points [N, n_params]."""
        p = np.atleast_2d(np.asarray(params, np.float64))
        x = np.empty((len(p), self.n))
        nf = len(self.free)
        x[:, list(self.free)] = p[:, :nf]
        for i, c in enumerate(self.circles):
            x[:, c.cos] = np.cos(p[:, nf + i])
            x[:, c.sin] = np.sin(p[:, nf + i])
        return x

    def physical32(self, x: np.ndarray) -> np.ndarray:
        """bool [N]: float32 observations inside the box, every pair on the circle within ON_CIRCLE."""
        x64 = np.asarray(x, np.float32).astype(np.float64)
        ok = np.all((x64 >= self.low) & (x64 <= self.high), axis=1)
        for c in self.circles:
            ok &= np.abs(x64[:, c.cos] ** 2 + x64[:, c.sin] ** 2 - 1.0) <= ON_CIRCLE
        return ok

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """float32 [<= count, n] physical observations: box features uniform, each angle uniform
        over the arcs of its circle inside the box (points that round outside are dropped)."""
        nf = len(self.free)
        p = np.empty((count, self.n_params))
        p[:, :nf] = rng.uniform(self.low[list(self.free)], self.high[list(self.free)], size=(count, nf))
        for i, c in enumerate(self.circles):
            arcs = np.array(root_arcs(self, c))
            pick = rng.integers(0, len(arcs), size=count)
            p[:, nf + i] = rng.uniform(arcs[pick, 0], arcs[pick, 1])
        x = self.features(p).astype(np.float32)
        return x[self.physical32(x)]


def root_arcs(domain: Domain, c: Circle) -> list[tuple[float, float]]:
    """The pieces of (-pi, pi], each ROOT_ARC wide, whose outer polygon meets the box."""
    n = round(2 * math.pi / ROOT_ARC)
    edges = np.linspace(-math.pi, math.pi, n + 1)
    box = (domain.low[c.cos], domain.high[c.cos], domain.low[c.sin], domain.high[c.sin])
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:]) if len(arc_polygon(a, b, box))]


def band(tolerance: float = ON_CIRCLE) -> tuple[float, float]:
    """(inner, outer) radius of the band of points (c, s) with |c^2 + s^2 - 1| <= tolerance, each
    moved out by BAND_SLACK: every point physical32 accepts lies between them."""
    return math.sqrt(1.0 - tolerance) - BAND_SLACK, math.sqrt(1.0 + tolerance) + BAND_SLACK


def arc_polygon(a: float, b: float, box: tuple[float, float, float, float],
                tolerance: float = ON_CIRCLE) -> np.ndarray:
    """float64 [V, 2]: a convex polygon holding every point r (cos phi, sin phi), a <= phi <= b
    (b - a <= 2 pi), |r^2 - 1| <= tolerance (the band of ``band``), that lies in box = (cos_lo,
    cos_hi, sin_lo, sin_hi); empty [0, 2] if none can.

    The arc is cut into pieces of at most ROOT_ARC; each piece of the outer arc (radius r_out)
    lies in the triangle of its chord and the tangents at its ends, whose apex is at the piece's
    middle angle, at radius r_out / cos(half the piece). The hull of the pieces' ends on the
    outer arc and on the inner arc (radius r_in) and the apexes holds every such triangle, so it
    holds the outer arc; and on each ray phi of a piece it holds the point of the inner ends' chord
    (radius <= r_in) and the outer arc's point, so, being convex, the whole band between them."""
    a, b = a - WIDEN, b + WIDEN
    inner, outer = band(tolerance)
    pieces = max(1, math.ceil((b - a) / ROOT_ARC))
    step = (b - a) / pieces
    ends = a + step * np.arange(pieces + 1)
    mids = a + step * (np.arange(pieces) + 0.5)
    r = outer / math.cos(step / 2)
    pts = ([(outer * math.cos(t), outer * math.sin(t)) for t in ends]
           + [(inner * math.cos(t), inner * math.sin(t)) for t in ends]
           + [(r * math.cos(t), r * math.sin(t)) for t in mids])
    return clip(_hull(np.array(pts)), box)


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(map(tuple, points.tolist()))

    def cross(o: tuple, p: tuple, q: tuple) -> float:
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])

    lower: list[tuple] = []
    upper: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def clip(poly: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    """Sutherland-Hodgman: the convex polygon ``poly`` [V, 2] cut to the box."""
    lo_x, hi_x, lo_y, hi_y = box
    # Each half-plane as (axis, sign, bound): sign * p[axis] <= sign * bound.
    for axis, sign, bound in ((0, 1, hi_x), (0, -1, lo_x), (1, 1, hi_y), (1, -1, lo_y)):
        if not len(poly):
            break
        out = []
        for i in range(len(poly)):
            p, q = poly[i], poly[(i + 1) % len(poly)]
            fp, fq = sign * (p[axis] - bound), sign * (q[axis] - bound)
            if fp <= 0:
                out.append(p)
            if (fp < 0 < fq) or (fq < 0 < fp):
                t = fp / (fp - fq)
                point = p + t * (q - p)
                point[axis] = bound
                out.append(point)
        poly = np.array(out).reshape(-1, 2)
    return poly


@dataclass(frozen=True)
class Relaxed:
    """Regions of parameter space, relaxed to convex sets of feature space for bounding."""

    low: np.ndarray
    """float64 [R, n]: feature lower bounds (a pair's: its polygon's bounding box)."""
    high: np.ndarray
    """float64 [R, n]"""
    polygons: tuple[np.ndarray, ...]
    """per circle, float64 [R, V, 2]: the polygon's vertices (padded by repeating one)."""
    circles: tuple[Circle, ...]


def relax(domain: Domain, plo: np.ndarray, phi: np.ndarray) -> tuple[Relaxed, np.ndarray]:
    """(the relaxation of the regions [plo, phi] (R rows of n_params), bool [R] which are not
    empty). Empty regions (an arc whose polygon misses the box) get a dummy relaxation."""
    r = len(plo)
    nf = len(domain.free)
    low = np.empty((r, domain.n))
    high = np.empty((r, domain.n))
    low[:, list(domain.free)] = plo[:, :nf]
    high[:, list(domain.free)] = phi[:, :nf]
    keep = np.ones(r, bool)
    polygons = []
    for i, c in enumerate(domain.circles):
        box = (domain.low[c.cos], domain.high[c.cos], domain.low[c.sin], domain.high[c.sin])
        polys = [arc_polygon(float(a), float(b), box) for a, b in zip(plo[:, nf + i], phi[:, nf + i])]
        width = max(len(q) for q in polys)
        verts = np.zeros((r, max(width, 1), 2))
        for j, q in enumerate(polys):
            if not len(q):
                keep[j] = False
                continue
            verts[j, :len(q)] = q
            verts[j, len(q):] = q[-1]
        polygons.append(verts)
        low[:, c.cos], high[:, c.cos] = verts[:, :, 0].min(1), verts[:, :, 0].max(1)
        low[:, c.sin], high[:, c.sin] = verts[:, :, 1].min(1), verts[:, :, 1].max(1)
    return Relaxed(low, high, tuple(polygons), domain.circles), keep


def boxes(low: np.ndarray, high: np.ndarray) -> Relaxed:
    """Plain boxes of feature space [R, n] (no circles), as bound propagation takes them."""
    return Relaxed(np.asarray(low, np.float64), np.asarray(high, np.float64), (), ())


def grow(domain: Domain, scale: float) -> Domain:
    """``domain`` grown by ``scale`` times its box's width on each side of every feature; a cos/sin
    feature is clipped to [-1, 1], and every feature to float32's finite range (an observation is
    float32), never inside the domain's own box, so the grown box holds the domain's."""
    if not (math.isfinite(scale) and scale >= 0):
        raise BadInput(f"box scale {scale!r}, expected a number >= 0")
    width = domain.high - domain.low
    top = float(np.finfo(np.float32).max)
    low = np.minimum(domain.low, np.maximum(domain.low - scale * width, -top))
    high = np.maximum(domain.high, np.minimum(domain.high + scale * width, top))
    for i in (i for c in domain.circles for i in (c.cos, c.sin)):
        low[i] = min(domain.low[i], max(low[i], -1.0))
        high[i] = max(domain.high[i], min(high[i], 1.0))
    return Domain(low, high, domain.circles, f"{domain.source}, grown by {100 * scale:.4g} % of its width on each side")


def training_domain(policy: PiecewiseLinearPolicy, circles: tuple[tuple[int, int], ...]) -> Domain:
    """The policy's training ranges [min, max] as a box, with the task's cos/sin pairs
    (``sim.contract.circles``) on the unit circle. A policy without ranges gets the one-line
    refusal that says how to measure them."""
    r = policy.need_ranges("a proof over the training box")
    return Domain(r.min.astype(np.float64), r.max.astype(np.float64), tuple(Circle(i, j) for i, j in circles),
                  f"training ranges ({r.source})")
