"""Which sub-policies can ever be chosen over a domain of observations, decided rather than
estimated.

For sub-policy k, write m_k(x) = min over j != k of (z_k(x) - z_j(x)), the exact real logits of
the float32 weights. delta is the certified float32 rounding bound over the domain
(``reference.gate_error_over_box``: the largest E_k + E_j), so no float32 evaluation of the gate,
in any summation order, can reorder two logits whose exact gap exceeds delta. Each k gets one
verdict:

  reachable      a physical float32 witness x where every gap z_k - z_j exceeds E_k(x) + E_j(x),
                 the certified bound at x, so every float32 backend chooses k there
  unreachable    proven: m_k < -delta everywhere in the domain, so no backend chooses k anywhere
  boundary-only  proven m_k <= delta everywhere, and a physical point where m_k >= -delta: k can
                 tie within rounding, never win by more
  unknown        the time limit came first; never reported as anything else

How: random physical samples, then local ascent of m_k from the best of them, look for
witnesses. The k left are decided by branch and bound over parameter space (box features and
one angle per cos/sin pair; ``domain``): a region is discarded once its CROWN upper bound of m_k
(``bounds``) is below -delta, and split (on the parameter that moves the bound most) otherwise;
the centre of each region is tried as a witness. The search stops as soon as it decides.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field

import numpy as np

from hcexport.analysis import bounds, milp
from hcexport.analysis.domain import Domain, arc_polygon, grow, relax, root_arcs
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import gate_error_over_box, gate_forward

VERDICTS = ("reachable", "unreachable", "boundary-only", "unknown")
BATCH = 32
"""Regions split at once."""
STRONG = 1
"""Parameters tried per split (strong branching: more than one was slower on the bundled gates)."""
LOW_DIMENSIONS = 6
"""Up to this many parameters, branch and bound gets all of a verdict's time; above, half, and
the MILP the rest."""


@dataclass(frozen=True)
class Verdict:
    k: int
    verdict: str
    method: str
    """What decided it: "sampling", "ascent", "branch-and-bound", or "time limit"."""
    seconds: float
    witness: np.ndarray | None = None
    """float32 [n]: a physical observation where every backend must choose k (reachable), or one
    where k ties within rounding (boundary-only)."""
    witness_margin: float | None = None
    """float64 min_j (z_k - z_j) at the witness."""
    upper_bound: float | None = None
    """A proven upper bound of m_k over the domain, where the search got one."""
    best_margin: float = -np.inf
    """The largest m_k seen at a physical point."""
    regions: int = 0
    """Regions bounded by branch and bound."""

    def to_dict(self) -> dict:
        """Plain JSON (a margin that is not finite, as when no physical point was seen, is None)."""
        def num(v: float | None) -> float | None:
            return None if v is None or not np.isfinite(v) else float(v)

        return {"k": self.k, "verdict": self.verdict, "method": self.method, "seconds": round(self.seconds, 3),
                "witness": None if self.witness is None else [float(v) for v in self.witness],
                "witness_margin": num(self.witness_margin), "upper_bound": num(self.upper_bound),
                "best_margin": num(self.best_margin), "regions": self.regions}


@dataclass(frozen=True)
class Reachability:
    verdicts: tuple[Verdict, ...]
    delta: float
    samples: int
    seconds: float
    domain: Domain = field(repr=False)

    def witnesses(self) -> np.ndarray:
        """float32 [W, n]: the witness of every reachable sub-policy, in order of k: observations
        where every float32 backend must choose it (boundary-only tie points are not here)."""
        rows = [v.witness for v in self.verdicts if v.verdict == "reachable"]
        return np.array(rows, np.float32).reshape(-1, self.domain.n)

    def count(self, verdict: str) -> int:
        return sum(v.verdict == verdict for v in self.verdicts)


def rounding_delta(policy: PiecewiseLinearPolicy, domain: Domain) -> float:
    """The largest E_k + E_j (k != j) over the domain's box."""
    e = np.sort(gate_error_over_box(policy, domain.low, domain.high))
    return float(e[-1] + (e[-2] if len(e) > 1 else 0.0))


def margins(logits: np.ndarray) -> np.ndarray:
    """[N, d_G]: m_k = z_k - max_{j != k} z_j for every k."""
    if logits.shape[1] < 2:
        return np.full(logits.shape, np.inf)
    order = np.sort(logits, axis=1)
    top, second = order[:, -1:], order[:, -2:-1]
    best_other = np.where(logits >= top, second, top)
    return logits - best_other


def certified(policy: PiecewiseLinearPolicy, x: np.ndarray, k: int) -> np.ndarray:
    """bool [N]: at float32 observations x, every z_k - z_j exceeds E_k + E_j (every float32
    evaluation chooses k)."""
    fwd = gate_forward(policy, np.asarray(x, np.float32))
    gap = fwd.logits[:, k:k + 1] - fwd.logits
    need = fwd.error_bound[:, k:k + 1] + fwd.error_bound
    gap[:, k] = np.inf
    return np.all(gap > need, axis=1)


class _Search:
    def __init__(self, policy: PiecewiseLinearPolicy, domain: Domain, delta: float):
        self.policy = policy
        self.domain = domain
        self.delta = delta
        self.gate = bounds.Gate.of(policy)
        self.d_g = self.gate.num_outputs
        self.bounded = 0

    def margin(self, x32: np.ndarray, k: int) -> np.ndarray:
        return margins(self.gate.forward(np.asarray(x32, np.float32).astype(np.float64)))[:, k]

    def try_witness(self, x32: np.ndarray, k: int) -> tuple[np.ndarray | None, float]:
        """(the best certified physical row of x32 for k or None, the best margin among physical rows)."""
        x32 = np.asarray(x32, np.float32).reshape(-1, self.domain.n)
        x32 = x32[self.domain.physical32(x32)]
        if not len(x32):
            return None, -np.inf
        m = self.margin(x32, k)
        order = np.argsort(-m)
        best = float(m[order[0]])
        top = order[m[order] > 0][:64]
        if len(top):
            ok = certified(self.policy, x32[top], k)
            if ok.any():
                return x32[top[np.argmax(ok)]], best
        return None, best

    # -- local ascent -----------------------------------------------------------------------
    def params_of(self, x: np.ndarray) -> np.ndarray:
        """Parameters [N, p] of observations x [N, n] (angles from the pairs)."""
        d = self.domain
        p = np.empty((len(x), d.n_params))
        p[:, :len(d.free)] = x[:, list(d.free)]
        for i, c in enumerate(d.circles):
            p[:, len(d.free) + i] = np.arctan2(x[:, c.sin], x[:, c.cos])
        return p

    def onto(self, x: np.ndarray) -> np.ndarray:
        """The physical observation nearest to x [n] in each part: box features clipped, each
        pair at the admissible angle (its cos and sin inside the box) nearest to its own."""
        d = self.domain
        p = self.params_of(np.asarray(x, np.float64)[None])
        nf = len(d.free)
        p[:, :nf] = np.clip(p[:, :nf], d.low[list(d.free)], d.high[list(d.free)])
        grid = np.linspace(-np.pi, np.pi, 1 << 14)
        for i, c in enumerate(d.circles):
            ok = ((np.cos(grid) >= d.low[c.cos]) & (np.cos(grid) <= d.high[c.cos])
                  & (np.sin(grid) >= d.low[c.sin]) & (np.sin(grid) <= d.high[c.sin]))
            t = p[0, nf + i]
            inside = d.low[c.cos] <= np.cos(t) <= d.high[c.cos] and d.low[c.sin] <= np.sin(t) <= d.high[c.sin]
            if not inside and ok.any():
                p[0, nf + i] = grid[ok][np.argmin(np.abs(np.angle(np.exp(1j * (grid[ok] - t)))))]
        return d.features(p)[0]

    def ascend(self, x0: np.ndarray, k: int, steps: int = 80) -> np.ndarray:
        """float32 [N, n]: x0 moved uphill on m_k by normalised gradient steps in parameter space,
        each kept inside the domain, step size halved on every rejected step."""
        d = self.domain
        nf = len(d.free)
        p = self.params_of(np.asarray(x0, np.float64))
        scale = np.concatenate([d.high[list(d.free)] - d.low[list(d.free)], np.full(len(d.circles), 2 * np.pi)])
        scale = np.where(scale > 0, scale, 0.0)
        eta = np.full(len(p), 0.05)
        x = d.features(p)
        cur = margins(self.gate.forward(x))[:, k]
        for _ in range(steps):
            z = self.gate.forward(x)
            other = np.where(np.arange(self.d_g) == k, -np.inf, z).argmax(1)
            g = self.gate.margin_gradient(x, k, other)
            gp = np.empty_like(p)
            gp[:, :nf] = g[:, list(d.free)]
            for i, c in enumerate(d.circles):
                t = p[:, nf + i]
                gp[:, nf + i] = -g[:, c.cos] * np.sin(t) + g[:, c.sin] * np.cos(t)
            gp *= scale
            norm = np.linalg.norm(gp, axis=1, keepdims=True)
            q = p + eta[:, None] * scale * gp / np.where(norm > 0, norm, 1.0)
            q[:, :nf] = np.clip(q[:, :nf], d.low[list(d.free)], d.high[list(d.free)])
            xq = d.features(q)
            inside = np.all((xq >= d.low - 1e-12) & (xq <= d.high + 1e-12), axis=1)
            new = np.where(inside, margins(self.gate.forward(xq))[:, k], -np.inf)
            better = new > cur
            p[better], x[better], cur[better] = q[better], xq[better], new[better]
            eta = np.where(better, eta * 1.2, eta / 2)
        return x.astype(np.float32)

    # -- branch and bound -------------------------------------------------------------------
    def bound(self, plo: np.ndarray, phi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(upper bound of m_k [R] (-inf for an empty region), split scores [R, p] (-1 where a
        parameter has no width), region centres as float32 observations [R, n])."""
        region, keep = relax(self.domain, plo, phi)
        r = len(plo)
        ph = bounds.phases(self.gate, region)
        spec = np.broadcast_to(bounds.margin_specs(self.d_g, k), (r, self.d_g - 1, self.d_g))
        ub_j, a = bounds.spec_upper(self.gate, ph, region, spec)
        jstar = ub_j.argmin(1)
        ub = np.where(keep, ub_j.min(1), -np.inf)
        a = a[np.arange(r), jstar]
        d = self.domain
        nf = len(d.free)
        width = phi - plo
        score = np.empty_like(width)
        score[:, :nf] = np.abs(a[:, list(d.free)]) * width[:, :nf]
        for i, c in enumerate(d.circles):
            score[:, nf + i] = (np.abs(a[:, c.cos]) + np.abs(a[:, c.sin])) * np.minimum(width[:, nf + i], 2.0)
        # The bound's own sensitivity misses looseness inside the network, so the width of each
        # parameter relative to the domain's counts too.
        full = np.concatenate([d.high[list(d.free)] - d.low[list(d.free)], np.full(len(d.circles), 2 * np.pi)])
        rel = width / np.where(full > 0, full, 1.0)
        score = score / np.maximum(score.max(1, keepdims=True), 1e-300) + rel / np.maximum(rel.max(1, keepdims=True), 1e-300)
        score = np.where(width > 0, score, -1.0)
        centre = d.features((plo + phi) / 2).astype(np.float32)
        return ub, score, centre

    def children(self, popped: list, k: int) -> tuple[np.ndarray, ...]:
        """Split each popped region in two on the parameter whose worse half has the lowest bound,
        among the STRONG best-scored ones (strong branching): (lo, hi, bounds, scores, centres)
        of the chosen halves."""
        lo_c, hi_c = [], []
        cands = []
        for _, _, lo, hi, score in popped:
            dims = [int(s) for s in np.argsort(-score)[:STRONG] if score[s] >= 0]
            cands.append(dims)
            for s_ in dims:
                mid = (lo[s_] + hi[s_]) / 2
                left_hi, right_lo = hi.copy(), lo.copy()
                left_hi[s_] = mid
                right_lo[s_] = mid
                lo_c += [lo, right_lo]
                hi_c += [left_hi, hi]
        clo, chi = np.array(lo_c), np.array(hi_c)
        ub, score, centre = self.bound(clo, chi, k)
        pick = []
        at = 0
        for dims in cands:
            pairs = ub[at:at + 2 * len(dims)].reshape(-1, 2)
            worst = pairs.max(1) + 1e-12 * pairs.sum(1)
            j = at + 2 * int(np.argmin(worst))
            pick += [j, j + 1]
            at += 2 * len(dims)
        self.bounded += len(clo)
        return clo[pick], chi[pick], ub[pick], score[pick], centre

    def branch_and_bound(self, k: int, deadline: float, tie: np.ndarray | None, best: float
                         ) -> tuple[str, np.ndarray | None, float | None, float, int]:
        """(verdict, witness, proven upper bound or None, best margin, regions bounded)."""
        d = self.domain
        plo, phi = d.root()
        ub, score, centre = self.bound(plo, phi, k)
        self.bounded = 1
        heap: list[tuple[float, int, np.ndarray, np.ndarray, int]] = []
        serial = 0
        pruned = float(ub[0]) if ub[0] < -self.delta else -np.inf
        if ub[0] >= -self.delta:
            heap.append((-ub[0], serial, plo[0], phi[0], score[0]))
        while heap:
            top_ub = -heap[0][0]
            if top_ub <= self.delta and tie is not None:
                return "boundary-only", tie, top_ub, best, self.bounded
            if time.monotonic() > deadline:
                return "unknown", None, top_ub, best, self.bounded
            popped = [heapq.heappop(heap) for _ in range(min(BATCH, len(heap)))]
            clo, chi, ub, score, centre = self.children(popped, k)
            w, m = self.try_witness(centre, k)
            best = max(best, m)
            if w is not None:
                return "reachable", w, None, best, self.bounded
            if tie is None:
                phys = centre[d.physical32(centre)]
                if len(phys):
                    mm = self.margin(phys, k)
                    if mm.max() >= -self.delta:
                        tie = phys[int(mm.argmax())]
            closed = ub[ub < -self.delta]
            if len(closed):
                pruned = max(pruned, float(closed.max()))
            for i in np.flatnonzero(ub >= -self.delta):
                serial += 1
                heapq.heappush(heap, (-float(ub[i]), serial, clo[i], chi[i], score[i]))
        return "unreachable", None, pruned, best, self.bounded

    def by_milp(self, k: int, deadline: float, best: float) -> tuple[str, np.ndarray | None, float]:
        """(verdict, witness, best margin) from the MILP over the whole domain, each circle pair in
        the union of the outer polygons of its 16 arcs (one binary each; a sound relaxation, so
        "unreachable" from an infeasible MILP holds, and within 2 % of the circle). A feasible point
        is moved onto the circle and uphill, and counts only if it then certifies as a physical
        witness."""
        d = self.domain
        region, _ = relax(d, *d.root())
        sectors = tuple([arc_polygon(a, b, (d.low[c.cos], d.high[c.cos], d.low[c.sin], d.high[c.sin]))
                         for a, b in root_arcs(d, c)] for c in d.circles)
        enc = milp.encode(self.gate, region, sectors=sectors)
        sol = milp.margin_at_least(enc, k, -self.delta, deadline - time.monotonic())
        if sol.status == "infeasible":
            return "unreachable", None, best
        if sol.status == "feasible" and sol.x is not None:
            # onto the circle: the pair's angle, the box features clipped into their box
            x = self.onto(sol.x[enc.x])
            moved = self.ascend(x[None], k)
            w, m = self.try_witness(np.concatenate([x[None].astype(np.float32), moved]), k)
            best = max(best, m)
            if w is not None:
                return "reachable", w, best
        return "unknown", None, best


def decide(policy: PiecewiseLinearPolicy, domain: Domain, time_limit: float, samples: int = 100_000,
           seed: int = 0, progress=None, milp_fallback: bool = True,
           subpolicies: tuple[int, ...] | None = None) -> Reachability:
    """One verdict per sub-policy over ``domain`` within ``time_limit`` seconds in all (only those
    of ``subpolicies``, in order of k, if given)."""
    t0 = time.monotonic()
    deadline = t0 + time_limit
    delta = rounding_delta(policy, domain)
    search = _Search(policy, domain, delta)
    d_g = search.d_g
    rng = np.random.default_rng(seed)
    x = domain.sample(samples, rng)
    m_all = margins(search.gate.forward(x.astype(np.float64)))
    sample_seconds = time.monotonic() - t0
    verdicts: dict[int, Verdict] = {}
    ties: dict[int, np.ndarray | None] = {}
    best: dict[int, float] = {}
    wanted = sorted(set(range(d_g) if subpolicies is None else subpolicies))
    if any(not 0 <= k < d_g for k in wanted):
        raise ValueError(f"sub-policies {wanted} outside 0 .. {d_g - 1}")
    for k in wanted:
        t = time.monotonic()
        order = np.argsort(-m_all[:, k])
        best[k] = float(m_all[order[0], k]) if len(x) else -np.inf
        w, _ = search.try_witness(x[order[:256]], k)
        method = "sampling"
        if w is None and len(x):
            moved = search.ascend(x[order[:16]], k)
            w, b = search.try_witness(moved, k)
            best[k] = max(best[k], b)
            method = "ascent"
        near = np.flatnonzero(m_all[:, k] >= -delta)
        ties[k] = x[near[0]] if len(near) else None
        if w is not None:
            verdicts[k] = Verdict(k, "reachable", method, sample_seconds / len(wanted) + time.monotonic() - t,
                                  witness=w, witness_margin=float(search.margin(w[None], k)[0]), best_margin=best[k])
            if progress:
                progress(verdicts[k])
    rest = [k for k in wanted if k not in verdicts]
    for i, k in enumerate(rest):
        t = time.monotonic()
        share = max((deadline - t) / (len(rest) - i), 0.0)
        # Input splitting is strong in few dimensions; with many, keep half for the MILP.
        split_share = share if domain.n_params <= LOW_DIMENSIONS else share / 2
        verdict, w, ub, b, count = search.branch_and_bound(k, t + split_share, ties[k], best[k])
        method = "branch-and-bound"
        if verdict == "unknown" and milp_fallback:
            verdict, w, b = search.by_milp(k, t + share, b)
            method = "milp" if verdict != "unknown" else "time limit"
        elif verdict == "unknown":
            method = "time limit"
        verdicts[k] = Verdict(k, verdict, method, time.monotonic() - t, witness=w,
                              witness_margin=None if w is None else float(search.margin(w[None], k)[0]),
                              upper_bound=ub, best_margin=b, regions=count)
        if progress:
            progress(verdicts[k])
    return Reachability(tuple(verdicts[k] for k in wanted), delta, len(x), time.monotonic() - t0, domain)


# -- the widening margin -------------------------------------------------------------------

WIDEN_RESOLUTION = 0.005
"""The widening margin's resolution: the scales tried are multiples of 0.5 % of the box's width."""
WIDEN_MAX_SCALE = 1.0
"""The widest box tried: grown by 100 % of its width on each side (three times as wide)."""
HOLDS = {"unreachable": ("unreachable",), "boundary-only": ("boundary-only", "unreachable")}
"""Per verdict over the box itself, the verdicts over a grown box under which it still holds."""
BREAKS = {"unreachable": ("reachable", "boundary-only"), "boundary-only": ("reachable",)}
"""Per verdict, the verdicts over a grown box that refute it there: a certified witness, or (for
unreachable) a point where k ties within rounding. "unknown" is neither."""


@dataclass(frozen=True)
class Step:
    """One decision over a grown box."""

    scale: float
    verdict: str
    method: str
    seconds: float


@dataclass(frozen=True)
class Widening:
    """How far sub-policy k's verdict over a domain holds when its box grows (``domain.grow``).

    A reachable verdict holds over every wider box: its witness lies in all of them
    (``kind`` "monotone"). An unreachable or boundary-only one is decided again over grown boxes
    (``kind`` "bisected"), each by the same sound search: ``holds_up_to`` is the largest scale at
    which it was proven again (0: only the box itself), ``breaks_at`` the smallest at which it was
    refuted (a reachable witness there, or for unreachable a tie within rounding), None if none
    was up to ``max_scale``. Every scale in between is one where the search ran out of time
    (``undecided``): such a scale never counts as holding. Both verdicts are monotone in the scale
    (a grown box holds the smaller one, and its rounding bound delta is no smaller), so the margin
    is bracketed: holds_up_to < true margin <= breaks_at, to ``resolution`` when nothing was left
    undecided."""

    k: int
    verdict: str
    """The verdict over the domain itself."""
    kind: str
    """"monotone" (reachable), "bisected" (unreachable, boundary-only), "not sought" (unknown)."""
    resolution: float
    max_scale: float
    holds_up_to: float | None = None
    breaks_at: float | None = None
    broken_by: str | None = None
    """The verdict at breaks_at: "reachable" or "boundary-only"."""
    witness: np.ndarray | None = None
    """float32 [n]: at breaks_at, a physical observation of the grown domain where every float32
    backend must choose k (reachable), or where k ties within rounding (boundary-only)."""
    witness_margin: float | None = None
    delta: float | None = None
    """The rounding bound over the box at breaks_at."""
    undecided: tuple[float, ...] = ()
    steps: tuple[Step, ...] = ()
    note: str = ""

    @property
    def bracketed(self) -> bool:
        """The margin is pinned to ``resolution``: refuted at breaks_at, proven just below it."""
        return (self.holds_up_to is not None and self.breaks_at is not None
                and self.breaks_at - self.holds_up_to <= self.resolution + 1e-12)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "verdict": self.verdict,
                "scale": "the box grown by scale x its width on each side of every feature, a cos/sin feature "
                         "clipped to [-1, 1]",
                "resolution": self.resolution, "max_scale": self.max_scale, "holds_up_to": self.holds_up_to,
                "breaks_at": self.breaks_at, "broken_by": self.broken_by,
                "witness": None if self.witness is None else [float(v) for v in self.witness],
                "witness_margin": self.witness_margin, "delta_at_break": self.delta, "bracketed": self.bracketed,
                "undecided": list(self.undecided),
                "steps": [{"scale": s.scale, "verdict": s.verdict, "method": s.method, "seconds": round(s.seconds, 3)}
                          for s in self.steps],
                "note": self.note}


def bisect_scale(decide_at, base: Verdict, time_limit: float, resolution: float = WIDEN_RESOLUTION,
                 max_scale: float = WIDEN_MAX_SCALE) -> Widening:
    """The widening margin of ``base`` (k's verdict over the box itself), by bisection on the grid
    of multiples of ``resolution`` in [0, max_scale]. ``decide_at(scale, seconds)`` is k's
    verdict over the box grown by ``scale`` (a ``Verdict``, with the rounding bound of that box as
    a second value), decided soundly within ``seconds``; the first try is max_scale, then the
    middle of the bracket, each with an equal share of what is left of ``time_limit``."""
    if base.verdict == "reachable":
        return Widening(base.k, base.verdict, "monotone", resolution, max_scale,
                        note="reachable over every wider box: its witness lies in all of them")
    if base.verdict not in HOLDS:
        return Widening(base.k, base.verdict, "not sought", resolution, max_scale,
                        note="the verdict over the box itself is unknown: nothing to widen")
    deadline = time.monotonic() + time_limit
    top = max(1, round(max_scale / resolution))

    def scale(j: int) -> float:  # 4 * 0.005 is 0.02, not 0.020000000000000004
        return round(j * resolution, 12)

    lo, hi = 0, top + 1  # grid indices: proven at lo; hi: the smallest not proven (top + 1: none tried)
    steps: list[Step] = []
    undecided: list[int] = []
    broken: tuple[int, Verdict, float] | None = None
    j = top
    while hi - lo > 1:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        tries = 1 + max(0, int(np.ceil(np.log2(max(hi - lo, 2) - 1))))  # this one and the halvings after it
        t = time.monotonic()
        v, delta = decide_at(scale(j), left / tries)
        steps.append(Step(scale(j), v.verdict, v.method, time.monotonic() - t))
        if v.verdict in HOLDS[base.verdict]:
            lo = j
        else:
            hi = j
            if v.verdict in BREAKS[base.verdict]:
                if broken is None or j < broken[0]:
                    broken = (j, v, delta)
            else:  # unknown: never counted as holding; the bracket closes on the proven side
                undecided.append(j)
        j = (lo + hi) // 2
    if hi - lo > 1:  # stopped by the time limit before the bracket closed
        note = "the time limit came before the bracket closed"
    else:
        note = ""
    holds = scale(lo)
    if broken is None:
        return Widening(base.k, base.verdict, "bisected", resolution, max_scale, holds_up_to=holds,
                        undecided=tuple(scale(u) for u in sorted(undecided)), steps=tuple(steps),
                        note=note or ("holds over the widest box tried" if lo == top else
                                      "undecided above the proven scale (time limit)"))
    jb, vb, db = broken
    return Widening(base.k, base.verdict, "bisected", resolution, max_scale, holds_up_to=holds,
                    breaks_at=scale(jb), broken_by=vb.verdict, witness=vb.witness,
                    witness_margin=vb.witness_margin, delta=db,
                    undecided=tuple(scale(u) for u in sorted(undecided) if u < jb), steps=tuple(steps), note=note)


def widen(policy: PiecewiseLinearPolicy, domain: Domain, base: Verdict, time_limit: float,
          resolution: float = WIDEN_RESOLUTION, max_scale: float = WIDEN_MAX_SCALE, samples: int = 100_000,
          seed: int = 0, milp_fallback: bool = True) -> Widening:
    """``bisect_scale`` with ``decide`` over ``grow(domain, scale)`` for sub-policy base.k alone."""
    def decide_at(scale: float, seconds: float) -> tuple[Verdict, float]:
        r = decide(policy, grow(domain, scale), seconds, samples=samples, seed=seed, milp_fallback=milp_fallback,
                   subpolicies=(base.k,))
        return r.verdicts[0], r.delta

    return bisect_scale(decide_at, base, time_limit, resolution, max_scale)


def widen_all(policy: PiecewiseLinearPolicy, domain: Domain, result: Reachability, time_limit: float,
              resolution: float = WIDEN_RESOLUTION, max_scale: float = WIDEN_MAX_SCALE, samples: int = 100_000,
              seed: int = 0, exact=None) -> tuple[Widening, ...]:
    """The widening margin of every verdict of ``result``, in its order. The verdicts to bisect
    share ``time_limit``, each taking an equal share of what the earlier ones left. Each is
    ``widen`` (``decide`` over the grown domain), or, given ``exact(domain) -> Reachability``, an
    exact decision of every verdict that needs no time limit (a tree gate's leaf boxes:
    ``lambda d: tree_reach.decide(policy, d)[0]``)."""
    todo = [v for v in result.verdicts if v.verdict in HOLDS]
    deadline = time.monotonic() + max(time_limit, 0.0)
    out = {}
    for i, v in enumerate(todo):
        share = max(deadline - time.monotonic(), 0.0) / (len(todo) - i)
        if exact is None:
            out[v.k] = widen(policy, domain, v, share, resolution, max_scale, samples=samples, seed=seed)
            continue

        def decide_at(scale: float, _seconds: float, k: int = v.k) -> tuple[Verdict, float]:
            r = exact(grow(domain, scale))
            return next(u for u in r.verdicts if u.k == k), r.delta

        out[v.k] = bisect_scale(decide_at, v, share, resolution, max_scale)
    return tuple(out.get(v.k) or bisect_scale(None, v, 0.0, resolution, max_scale) for v in result.verdicts)
