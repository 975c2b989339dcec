"""Compare a backend with the reference on the same observations, step by step.

A chosen-sub-policy disagreement is counted apart from action error. It is "within bound" when
both choices are admissible under the certified rounding bound (hcexport.reference), and
"unexplained" otherwise. The action error is only meaningful where the sub-policies agree.
The first failing step is kept with everything needed to reproduce it.

Every flip is also arbitrated exactly (hcexport.analysis.exact, when fold is given the policy):
the gate's logits computed in exact rational arithmetic say whether the backend or torch chose
the true first argmax, whether the true logits tie, or neither. This is information, not a
verdict: a flip inside the bound passes whoever is right, one outside it fails, as before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hcexport.analysis.exact import ARBITRATION_KEYS, arbitrate
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import GateForward


@dataclass
class BackendStats:
    steps: int = 0
    agree: int = 0
    flips_within_bound: int = 0
    flips_unexplained: int = 0
    max_abs_action_diff: float = 0.0
    nonfinite_actions: int = 0
    argmax_mismatches: int = 0
    """Steps where k is not the first maximum of the backend's own logits (a wrong tie rule)."""
    max_abs_logit_diff: float = 0.0
    """Largest |backend logit - float64 logit| seen: the rounding actually met, next to the bound."""
    max_flip_bound: float = 0.0
    """Largest certified bound on the same steps, for comparison."""
    returns: list[float] = field(default_factory=list)
    first_divergence: list[dict[str, Any] | None] = field(default_factory=list)
    first_failure: dict[str, Any] | None = None

    action_mismatches: int = 0
    """Steps where k agrees but an action element differs by more than allowed."""
    guard_refusals: int = 0
    """Steps outside the training ranges, which a range-guarded controller must refuse."""
    guard_mismatches: int = 0
    """Of those, steps where the backend did not return ERR_OUT_OF_RANGE with the safe action."""
    flips_arbitrated: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ARBITRATION_KEYS, 0))
    """Every flip (in bound or not) by who chose the exact first argmax (analysis.exact.arbitrate);
    the counts add up to flips_within_bound + flips_unexplained."""
    arbitration_seconds: float = 0.0

    def passed(self, action_tol: float | None = None) -> bool:
        """No unexplained flip, no action outside its tolerance, no non-finite action, and the
        tie rule held. (``action_tol`` is accepted for older callers; fold applied it.)"""
        return (self.flips_unexplained == 0 and self.action_mismatches == 0
                and self.nonfinite_actions == 0 and self.argmax_mismatches == 0 and self.guard_mismatches == 0)

    def to_json(self, open_loop_only: bool = False) -> dict[str, Any]:
        """The JSON report; ``open_loop_only`` leaves out the closed-loop fields (probe sets)."""
        if open_loop_only:
            return {k: v for k, v in self.to_json().items()
                    if k not in ("returns", "return_mean", "return_std", "first_divergence")}
        return {
            "steps": self.steps,
            "subpolicy_agreement": self.agree / self.steps if self.steps else 1.0,
            "max_abs_action_diff": self.max_abs_action_diff,
            "flips_within_bound": self.flips_within_bound,
            "flips_unexplained": self.flips_unexplained,
            "nonfinite_actions": self.nonfinite_actions,
            "action_mismatches": self.action_mismatches,
            "guard_refusals": self.guard_refusals,
            "guard_mismatches": self.guard_mismatches,
            "argmax_mismatches": self.argmax_mismatches,
            "max_abs_logit_diff": self.max_abs_logit_diff,
            "max_flip_bound": self.max_flip_bound,
            "flips_arbitrated": dict(self.flips_arbitrated),
            "arbitration_seconds": round(self.arbitration_seconds, 4),
            "returns": self.returns,
            "return_mean": float(np.mean(self.returns)) if self.returns else None,
            "return_std": float(np.std(self.returns)) if self.returns else None,
            "first_divergence": self.first_divergence,
            "first_failure": self.first_failure,
        }


def _first_diff(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    with np.errstate(invalid="ignore"):
        d = np.abs(a - b)
    i = int(np.nanargmax(np.where(np.isnan(d), np.inf, d)))
    return {"index": i, "reference": float(a[i]), "backend": float(b[i])}


def fold(stats: BackendStats, gf: GateForward, obs: np.ndarray, ref_k: np.ndarray, ref_actions: np.ndarray,
         k: np.ndarray, actions: np.ndarray, tol: float, where: dict[str, Any] | None = None,
         own_logits: np.ndarray | None = None, bound_scale: float = 1.0,
         action_bound: np.ndarray | None = None, policy: PiecewiseLinearPolicy | None = None) -> None:
    """Add one batch of observations (one episode, or a data set) to ``stats``.

    Where k agrees, each action element may differ by ``tol`` plus, if given, ``action_bound``
    ([N, act_dim], hcexport.reference.action_bound: the certified rounding of the sub-policy stage,
    which grows with |obs|).

    ``own_logits`` are the backend's own logits for the same observations. Its k must be their
    first maximum: on an exact float32 tie the rounding bound admits either choice, so only
    this self-consistency check can see a reversed tie rule.

    ``policy`` (the float policy torch runs) turns on the exact arbitration of every flip
    (``flips_arbitrated``); ``ref_k`` is then torch's choice.
    """
    actions = np.asarray(actions, np.float64)
    ref_actions = np.asarray(ref_actions, np.float64)
    k = np.asarray(k, np.int64)
    ref_k = np.asarray(ref_k, np.int64)
    stats.steps += len(ref_k)
    same = k == ref_k
    stats.agree += int(same.sum())
    explained = gf.admissible(k, bound_scale) & gf.admissible(ref_k, bound_scale)
    stats.flips_within_bound += int((~same & explained).sum())
    stats.flips_unexplained += int((~same & ~explained).sum())
    if policy is not None and (~same).any():
        start = time.perf_counter()
        for verdict in arbitrate(policy, obs[~same], k[~same], ref_k[~same]):
            stats.flips_arbitrated[verdict] += 1
        stats.arbitration_seconds += time.perf_counter() - start
    finite = np.isfinite(actions).all(axis=1)
    stats.nonfinite_actions += int((~finite).sum())
    with np.errstate(invalid="ignore"):
        elem = np.abs(actions - ref_actions)
        diff = elem.max(axis=1)
        allowed = tol + (np.asarray(action_bound, np.float64) if action_bound is not None else 0.0)
        within = (elem <= allowed).all(axis=1)
    agreeing = same & finite
    stats.action_mismatches += int((agreeing & ~within).sum())
    if agreeing.any():
        stats.max_abs_action_diff = max(stats.max_abs_action_diff, float(diff[agreeing].max()))
    tie_ok = np.ones(len(k), bool)
    if len(k):
        stats.max_flip_bound = max(stats.max_flip_bound, float(gf.flip_bound().max()))
    if own_logits is not None:
        own = np.asarray(own_logits)
        tie_ok = k == np.argmax(own, axis=1)
        stats.argmax_mismatches += int((~tie_ok).sum())
        rows = finite & (k >= 0)
        if rows.any():
            stats.max_abs_logit_diff = max(stats.max_abs_logit_diff,
                                           float(np.abs(own[rows].astype(np.float64) - gf.logits[rows]).max()))
    bad = (~same & ~explained) | (same & ~within) | ~finite | ~tie_ok
    if stats.first_failure is None and bad.any():
        t = int(np.argmax(bad))
        reason = ("non-finite action" if not finite[t] else
                  "k is not the first maximum of its own logits (tie rule)" if not tie_ok[t] else
                  "unexplained sub-policy flip" if not same[t] else
                  f"|delta action| {diff[t]:.3g} > {tol:g}" + (" + the sub-policy stage's rounding bound"
                                                                if action_bound is not None else ""))
        stats.first_failure = {
            **(where or {}), "step": t, "reason": reason,
            "observation": [float(v) for v in obs[t]],
            "reference_subpolicy": int(ref_k[t]), "backend_subpolicy": int(k[t]),
            "margin": float(gf.margin()[t]), "bound": bound_scale * float(gf.flip_bound()[t]),
            "first_differing_action": _first_diff(ref_actions[t], actions[t]),
        }


def fold_guarded(stats: BackendStats, refused: np.ndarray, obs: np.ndarray, k: np.ndarray, actions: np.ndarray,
                 safe_action: np.ndarray, code: int, where: dict[str, Any] | None = None) -> None:
    """Count the rows a range-guarded controller must refuse (``refused``): each must come back
    as ``code`` with the safe action, bit for bit (the guard is an exact float32 comparison,
    the same in every backend, so there is no rounding to allow for)."""
    refused = np.asarray(refused, bool)
    k = np.asarray(k, np.int64)
    acts = np.asarray(actions, np.float32)
    stats.steps += int(refused.sum())
    stats.guard_refusals += int(refused.sum())
    safe = np.asarray(safe_action, np.float32)
    wrong = refused & ((k != code) | ~(acts.view(np.uint32) == safe.view(np.uint32)).all(axis=1))
    stats.guard_mismatches += int(wrong.sum())
    if stats.first_failure is None and wrong.any():
        t = int(np.argmax(wrong))
        stats.first_failure = {
            **(where or {}), "step": t,
            "reason": f"outside the training ranges, but not refused with code {code} and the safe action",
            "observation": [float(v) for v in obs[t]], "reference_subpolicy": code, "backend_subpolicy": int(k[t]),
            "margin": float("nan"), "bound": float("nan"),
            "first_differing_action": _first_diff(safe.astype(np.float64), acts[t].astype(np.float64)),
        }


@dataclass
class BitIdentity:
    """A PIL backend against the host C built from the same checked header: on every step the
    same k and the same action bits (and, where both computed them, the same logit bits)."""

    steps: int = 0
    identical: int = 0
    by_phase: dict[str, list[int]] = field(default_factory=dict)
    """Phase ("open_loop", "closed_loop", "probes", "forced") -> [identical, steps]."""
    first_difference: dict[str, Any] | None = None

    def fold(self, phase: str, where: dict[str, Any], obs: np.ndarray, host_k: np.ndarray,
             host_actions: np.ndarray, k: np.ndarray, actions: np.ndarray,
             host_logits: np.ndarray | None = None, logits: np.ndarray | None = None) -> None:
        bits = np.asarray(actions, np.float32).view(np.uint32)
        host_bits = np.asarray(host_actions, np.float32).view(np.uint32)
        same = (np.asarray(k) == np.asarray(host_k)) & (bits == host_bits).all(axis=1)
        if host_logits is not None and logits is not None:
            same &= (np.asarray(logits, np.float32).view(np.uint32)
                     == np.asarray(host_logits, np.float32).view(np.uint32)).all(axis=1)
        n, ok = len(same), int(same.sum())
        self.steps += n
        self.identical += ok
        counts = self.by_phase.setdefault(phase, [0, 0])
        counts[0] += ok
        counts[1] += n
        if self.first_difference is None and not same.all():
            t = int(np.argmin(same))
            i = int(np.argmax(bits[t] != host_bits[t])) if (bits[t] != host_bits[t]).any() else 0
            self.first_difference = {
                **where, "phase": phase, "step": t, "observation": [float(v) for v in obs[t]],
                "host_c_subpolicy": int(host_k[t]), "backend_subpolicy": int(k[t]), "action_index": i,
                "host_c_action": float(np.asarray(host_actions, np.float32)[t, i]),
                "backend_action": float(np.asarray(actions, np.float32)[t, i]),
                "host_c_bits": f"{int(host_bits[t, i]):#010x}", "backend_bits": f"{int(bits[t, i]):#010x}"}

    @property
    def passed(self) -> bool:
        return self.identical == self.steps

    def to_json(self) -> dict[str, Any]:
        return {"steps": self.steps, "identical": self.identical,
                "by_phase": {p: {"identical": c[0], "steps": c[1]} for p, c in self.by_phase.items()},
                "first_difference": self.first_difference}
