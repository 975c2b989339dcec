"""NAME_selftest.h: test vectors the firmware can run at start-up (`--target c` writes it).

The expected values come from the float64 reference (hcexport.reference.act), not from
any particular build, and only observations whose top-2 logit margin is at least MARGIN_FACTOR
times the certified rounding bound (hcexport.reference) are kept, so every correct float32 build
must choose the same sub-policy. The observations are seeded and drawn per feature around the
policy's own scale; the last two hold +Inf (middle element) and NaN (last element) and expect
the error code and the safe action. With the range guard on, half the candidates are drawn
inside the training ranges, and the others, mostly outside them, expect NAME_ERR_OUT_OF_RANGE
and the safe action (PiecewiseLinearPolicy.guard).
"""

from __future__ import annotations

import numpy as np

from hcexport import __version__
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import act, gate_forward
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.names import CNames

COUNT = 32
MARGIN_FACTOR = 10.0
TOLERANCE = 1e-5
"""Largest |action - reference| accepted; backends measured here stay below 2.4e-7 (C) and 1.1e-6 (onnx)."""
ERR_NONFINITE_INPUT = -1
NONFINITE = 2
"""The last vectors: +Inf in the middle element, then NaN in the last one."""


def vectors(policy: PiecewiseLinearPolicy, count: int = COUNT, seed: int = 0) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray, float]:
    """(obs [count, n] float32, k [count], actions [count, A] float32, smallest margin/bound ratio).

    Candidates are standard normal with scale 2, so they reach into every region a trained
    gate draws near the origin; they are picked round-robin over the sub-policies they fall in,
    so as many sub-policies as possible are exercised.
    """
    rng = np.random.default_rng(seed)
    candidates = (rng.standard_normal((64 * count, policy.obs_dim)) * 2.0).astype(np.float32)
    if policy.range_guard:
        r = policy.need_ranges("the range guard")
        inside = rng.uniform(r.min.astype(np.float64), r.max.astype(np.float64), (32 * count, policy.obs_dim))
        candidates[::2] = np.clip(inside.astype(np.float32), r.min, r.max)
    gf = gate_forward(policy, candidates)
    ratio = gf.margin() / np.maximum(gf.flip_bound(), 1e-300)
    keep = ratio >= MARGIN_FACTOR
    candidates, k, ratio = candidates[keep], gf.reference_k[keep], ratio[keep]
    by_k = [list(np.nonzero(k == j)[0]) for j in range(policy.num_subpolicies)]
    picked: list[int] = []
    regular = count - NONFINITE
    while len(picked) < regular and any(by_k):
        for pool in by_k:
            if pool and len(picked) < regular:
                picked.append(int(pool.pop(0)))
    obs = candidates[picked]
    actions, ks = policy.guard(obs, *act(policy, obs))
    # +Inf in the middle element, NaN in the last: a guard that tests only obs[0] fails both.
    bad = np.zeros((NONFINITE, policy.obs_dim), np.float32)
    bad[0, policy.obs_dim // 2] = np.inf
    bad[1, policy.obs_dim - 1] = np.nan
    safe = np.repeat(cgen.safe_action(policy).astype(np.float32)[None], NONFINITE, axis=0)
    return (np.concatenate([obs, bad]), np.concatenate([ks, [ERR_NONFINITE_INPUT] * NONFINITE]),
            np.concatenate([actions.astype(np.float32), safe]), float(ratio[picked].min()) if picked else float("inf"))


def render(policy: PiecewiseLinearPolicy, name: str) -> str:
    """The text of NAME_selftest.h."""
    names = CNames(name)
    obs, ks, actions, min_ratio = vectors(policy)
    return cgen.render_template(
        "selftest.h.j2", name=names.prefix, NAME=names.macro, version=__version__, sha256=policy.source_sha256,
        count=len(obs), margin_factor=f"{MARGIN_FACTOR:g}", min_ratio=f"{min_ratio:.3g}",
        tolerance=cgen.c_decimal_literal(np.float32(TOLERANCE)), tolerance_text=f"{TOLERANCE:g}",
        obs={mode: [[cgen.c_value_literal(x, decimal=mode == "dec") for x in row] for row in obs]
             for mode in ("hex", "dec")},
        ks=[int(k) for k in ks],
        actions={mode: [[cgen.c_value_literal(x, decimal=mode == "dec") for x in row] for row in actions]
                 for mode in ("hex", "dec")},
    )
