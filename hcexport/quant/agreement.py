"""The integer controller against the float policy it was calibrated from: the per-logit
quantisation bound (``error_bound``: a flip is explained when the float margin is within the two
logits' bounds; how the bound is built is hcexport.quant.calibrate's docstring), the agreement
report over named observation sets (``report``, ``QuantReport``) and the bound of the action
error (``action_error_bound``, with the tanh table's error)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from hcexport import reference
from hcexport.policy import PiecewiseLinearPolicy, as_batch
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy

SLACK = 2.0**-40
"""float64's own rounding in the bounds: 2^-40 times the magnitudes."""


def margins(logits: np.ndarray) -> np.ndarray:
    """Top-2 logit margin of each row (inf with one sub-policy)."""
    if logits.shape[1] < 2:
        return np.full(len(logits), np.inf)
    top2 = np.sort(logits, axis=1)[:, -2:]
    return top2[:, 1] - top2[:, 0]


# -- the bound and the report ----------------------------------------------------------------

@dataclass(frozen=True)
class Comparison:
    """The integer gate against the float64 one, on one set of observations."""

    logits: np.ndarray
    """float64 [N, d_G]: the float policy's (float64 forward of float32 weights)."""
    logits_q: np.ndarray
    """float64 [N, d_G]: the integer logits times the common logit scale."""
    bound: np.ndarray
    """float64 [N, d_G]: |logits_q - logits| <= bound."""
    k: np.ndarray
    """int64 [N]: the float choice (first maximum)."""
    k_q: np.ndarray
    """int64 [N]: the integer choice."""

    @property
    def agree(self) -> np.ndarray:
        return self.k == self.k_q

    @property
    def margin(self) -> np.ndarray:
        return margins(self.logits)

    @property
    def flip_gap(self) -> np.ndarray:
        """z[k] - z[k_q] >= 0: how far the float policy preferred its choice."""
        rows = np.arange(len(self.k))
        return self.logits[rows, self.k] - self.logits[rows, self.k_q]

    @property
    def flip_allowance(self) -> np.ndarray:
        rows = np.arange(len(self.k))
        return self.bound[rows, self.k] + self.bound[rows, self.k_q]

    @property
    def explained(self) -> np.ndarray:
        """True where the choices agree or the flip lies within the bound."""
        return self.agree | (self.flip_gap <= self.flip_allowance)

    @property
    def violations(self) -> int:
        """Logits outside their bound: 0 for a valid bound."""
        return int((np.abs(self.logits_q - self.logits) > self.bound).sum())


def error_bound(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy, obs: np.ndarray) -> Comparison:
    """The integer and float logits of float32 observations and the per-logit bound (module
    docstring). The observations must be finite."""
    x = as_batch(obs, policy.obs_dim).astype(np.float64)
    obs_q = scheme.quantize_obs(qp, x.astype(np.float32))
    _, logits_int = scheme.gate_q(qp, obs_q)
    s_in = qp.obs_scale
    h = x
    e = np.abs(obs_q.astype(np.float64) * s_in[None, :] - x)
    last = len(policy.gate) - 1
    for index, (layer, ql) in enumerate(zip(policy.gate, qp.layers)):
        w = layer.weight.astype(np.float64)
        b = layer.bias.astype(np.float64)
        w_real = ql.weight.astype(np.float64) * ql.acc_scale[:, None] / s_in[None, :]
        b_real = ql.bias.astype(np.float64) * ql.acc_scale
        y = h @ w.T + b
        d = h @ (w_real - w).T + (b_real - b)
        p = e @ np.abs(w_real).T
        r = (0.5 + np.ldexp(0.5, -ql.shift.astype(np.int64))) * ql.out_scale
        slack = SLACK * ((np.abs(h) + e) @ (np.abs(w) + np.abs(w_real)).T + np.abs(b) + np.abs(b_real) + r)
        lo = y + d - p - r - slack
        hi = y + d + p + r + slack
        if index < last:
            cap = scheme.ACT_Q_MAX * ql.out_scale
            ref = np.maximum(y, 0.0)
            e = np.maximum(np.abs(np.clip(lo, 0.0, cap) - ref), np.abs(np.clip(hi, 0.0, cap) - ref))
            h = ref
            s_in = ql.out_scale
        else:
            e = np.maximum(np.abs(lo - y), np.abs(hi - y))
            h = y
    logits_q = logits_int.astype(np.float64) * qp.logit_scale
    return Comparison(logits=h, logits_q=logits_q, bound=e, k=np.argmax(h, axis=1).astype(np.int64),
                      k_q=scheme.argmax_first(logits_int))


@dataclass
class SetReport:
    name: str
    count: int
    agree: int
    flips: int
    unexplained: int
    violations: int
    margin_quantiles: dict[str, float]
    """Float top-2 margin: min, 1 %, 10 %, 50 % of the set."""
    bound_quantiles: dict[str, float]
    """E[k] + max other E: the margin below which a flip is possible (50 %, 99 %, max)."""
    at_risk: int
    """Observations whose float margin is within the bound (a flip could happen there)."""
    flip_rows: list[dict] = field(default_factory=list)
    """Every flip: index, float k and k_q, float gap z[k] - z[k_q], allowance E[k] + E[k_q]."""
    max_action_error: float = 0.0
    """max |integer action - float64 action| where the choices agree."""

    @property
    def agreement(self) -> float:
        return self.agree / self.count if self.count else 1.0


@dataclass
class QuantReport:
    sets: list[SetReport]

    @property
    def unexplained(self) -> int:
        return sum(s.unexplained for s in self.sets)

    def lines(self) -> list[str]:
        out = []
        for s in self.sets:
            mq = s.margin_quantiles
            out.append(f"{s.name:9s} n={s.count:6d} same k {100 * s.agreement:8.4f}%  flips {s.flips:4d} "
                       f"(unexplained {s.unexplained}, bound violations {s.violations})  at risk {s.at_risk:5d}  "
                       f"margin min {mq['min']:.3g} p1 {mq['p1']:.3g} p10 {mq['p10']:.3g} p50 {mq['p50']:.3g}  "
                       f"bound p50 {s.bound_quantiles['p50']:.3g} max {s.bound_quantiles['max']:.3g}  "
                       f"max|da| {s.max_action_error:.2e}")
            for f in s.flip_rows[:20]:
                out.append(f"    flip at {f['index']:6d}: k {f['k']} -> {f['k_q']}, float gap {f['gap']:.4g} "
                           f"<= bound {f['allowance']:.4g}" + ("" if f["explained"] else "  UNEXPLAINED"))
            if len(s.flip_rows) > 20:
                out.append(f"    ... {len(s.flip_rows) - 20} more flips")
        return out


def report(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy, sets: dict[str, np.ndarray]) -> QuantReport:
    """Agreement with the float64 reference, the margins, and every flip against the bound, on
    each named set of finite float32 observations (say "visited", "random", "boundary")."""
    out = []
    for name, obs in sets.items():
        x = as_batch(obs, policy.obs_dim)
        c = error_bound(policy, qp, x)
        m = c.margin
        fb = np.where(np.isfinite(m), _flip_bound(c), 0.0)
        flips = np.flatnonzero(~c.agree)
        rows = [{"index": int(i), "k": int(c.k[i]), "k_q": int(c.k_q[i]), "gap": float(c.flip_gap[i]),
                 "allowance": float(c.flip_allowance[i]), "explained": bool(c.explained[i])} for i in flips]
        a_q, k_q = scheme.act(qp, x)
        a_f, _ = reference.act(policy, x)
        same = k_q == c.k
        da = float(np.abs(a_q[same].astype(np.float64) - a_f[same]).max(initial=0.0))
        fm = m[np.isfinite(m)] if np.isfinite(m).any() else np.zeros(1)
        out.append(SetReport(
            name=name, count=len(x), agree=int(c.agree.sum()), flips=len(flips),
            unexplained=int((~c.explained).sum()), violations=c.violations,
            margin_quantiles={"min": float(fm.min()), "p1": float(np.percentile(fm, 1)),
                              "p10": float(np.percentile(fm, 10)), "p50": float(np.percentile(fm, 50))},
            bound_quantiles={"p50": float(np.percentile(fb, 50)), "p99": float(np.percentile(fb, 99)),
                             "max": float(fb.max(initial=0.0))},
            at_risk=int((m <= fb).sum()), flip_rows=rows, max_action_error=da))
    return QuantReport(out)


def _flip_bound(c: Comparison) -> np.ndarray:
    rows = np.arange(len(c.k))
    top = c.bound[rows, c.k]
    others = c.bound.copy()
    others[rows, c.k] = -np.inf
    return top + others.max(axis=1)


# -- the action bound ------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def tanh_error() -> float:
    """max over every Q20 argument u in [0, 8 * 2^20] of |tanh_q15(u) 2^-15 - tanh(u 2^-20)|,
    computed exhaustively (8,388,609 points; the table is odd, so this covers negative u)."""
    u = np.arange((scheme.TANH_LIMIT << scheme.TANH_IN_FRAC) + 1, dtype=np.int64)
    q = scheme.tanh_q15(_TABLE_ONLY, u)  # type: ignore[arg-type]
    t = q.astype(np.float64) * 2.0**-scheme.ACTION_FRAC
    return float(np.abs(t - np.tanh(u.astype(np.float64) * 2.0**-scheme.TANH_IN_FRAC)).max())


@dataclass(frozen=True)
class _Table:
    tanh: np.ndarray


_TABLE_ONLY = _Table(scheme.tanh_table())  # tanh_q15 reads only .tanh


def action_error_bound(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy, obs: np.ndarray,
                       k: np.ndarray | int) -> np.ndarray:
    """float64 [N, |A|]: |scheme's action of sub-policy k - the float64 action of sub-policy k|
    is at most this, for finite float32 observations. With u the integer pre-activation (Q20,
    after the clamp to [-8, 8]) and p the float64 one:

        |tanh_q(u) - tanh(p)| <= |tanh_q(u) - tanh(u 2^-20)| + |tanh(u 2^-20) - tanh(clip(p, -8, 8))|
                                 + |tanh(clip(p, -8, 8)) - tanh(p)|
                              <= tanh_error() + |u 2^-20 - clip(p, -8, 8)| + (1 - tanh(8))

    (tanh is 1-Lipschitz; the middle term is computed exactly per row, so it holds the
    rounding of the observation, of the coefficients and of u together), times the half range
    (high - low) / 2; plus 2^-21 (|mid| + 2 half range) for the float32 edge (mid, the scale,
    the product and the sum, each rounded once)."""
    x = as_batch(obs, policy.obs_dim)
    kk = np.broadcast_to(np.asarray(k, np.int64), (len(x),))
    u = scheme.pre_q32(qp, kk, scheme.quantize_obs32(qp, x)).astype(np.float64) * 2.0**-scheme.TANH_IN_FRAC
    c = policy.coefficients.astype(np.float64)[kk]
    p = np.einsum("ban,bn->ba", c, x.astype(np.float64)) + policy.bias.astype(np.float64)
    lim = float(scheme.TANH_LIMIT)
    d = np.abs(u - np.clip(p, -lim, lim))
    half = (policy.action_high.astype(np.float64) - policy.action_low.astype(np.float64)) / 2.0
    mid = np.abs(qp.action_mid.astype(np.float64))
    edge = 2.0**-21 * (mid + 2.0 * half)
    return half * (d + tanh_error() + (1.0 - math.tanh(lim))) + edge
