"""`hcexport prove`: which sub-policies can ever be chosen, and how much sensor noise changes the
choice, decided over a domain of observations rather than sampled from episodes.

    MODEL.pt | ARTIFACT/ --> PiecewiseLinearPolicy --> domain (--box: the training box, the range of
                                                        episodes, a file, a union of them; ``prove.box``;
                                                        the task's cos/sin pairs on the circle within
                                                        the tolerance physical32 accepts)
                         --> analysis.reach.decide: one verdict per sub-policy, with witnesses
                         --> analysis.reach.widen_all: how much wider each verdict's box may grow with
                             it still proven, by bisection with the same search, in what the
                             verdicts left of --time-limit
                         --> the witnesses, and the reachable witnesses just above the margins, run
                             on every backend (torch, onnx, c): each must choose k
                         --> analysis.radii over the visited states of N deterministic episodes,
                             with analysis.milp.exact_radius on a sample

The float gate is what is analysed; for an int8 artifact that is the float policy it was
calibrated from (its own flips are bounded by the quantisation bound, issue 12).
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcexport import trusted
from hcexport.analysis import bounds, milp, radii, reach, tree_reach
from hcexport.analysis import domain as dm
from hcexport.backends import NumpyPolicy
from hcexport.commands.prove import box as box_spec
from hcexport.errors import BadInput, VerificationFailed
from hcexport.formats.fsutil import check_json_path
from hcexport.pipeline.reachability import circles
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sim import envs
from hcexport.sim.rollout import rollout, single

EXACT_TIME_LIMIT = 10.0
"""Seconds for the MILPs of one exact radius."""


@dataclass(frozen=True)
class ProveOptions:
    source: Path
    box: str = "training"
    """"training" (the policy's training ranges), "episodes:N[:SEED]", "union:BOX,..." or a JSON file
    of per-feature [lo, hi] (``prove.box``)."""
    time_limit: float = 300.0
    """Seconds for all the reachability verdicts together, and their widening margins in what the
    verdicts leave."""
    samples: int = 100_000
    seed: int = 0
    episodes: int = 5
    """Deterministic episodes whose visited states get noise radii (0: none)."""
    exact_sample: int = 3
    """Visited states whose radius the MILP computes exactly, to show how tight the bound is."""
    max_steps: int | None = None
    backends: tuple[str, ...] = field(default=())
    """Backends that must choose k at each witness (default: torch for a checkpoint, onnx, c)."""
    widen: bool = True
    """Find each verdict's widening margin (``reach.widen``)."""
    widen_resolution: float = reach.WIDEN_RESOLUTION
    widen_max_scale: float = reach.WIDEN_MAX_SCALE


def check(opts: ProveOptions) -> None:
    """Refuse bad flags before any work."""
    if isinstance(opts.time_limit, bool) or not isinstance(opts.time_limit, (int, float)) \
            or not math.isfinite(opts.time_limit) or opts.time_limit <= 0:
        raise BadInput(f"--time-limit is {opts.time_limit!r}, expected a number of seconds > 0")
    for flag, value, low in (("--samples", opts.samples, 0), ("--episodes", opts.episodes, 0),
                             ("--exact-sample", opts.exact_sample, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low or value > 10_000_000:
            raise BadInput(f"{flag} is {value!r}, expected an integer from {low} to 10000000")
    if opts.episodes:
        envs.check_seeds(opts.seed, opts.episodes)
    elif isinstance(opts.seed, bool) or not isinstance(opts.seed, int) or opts.seed < 0:
        raise BadInput(f"--seed is {opts.seed!r}, expected an integer >= 0")
    for name in opts.backends:
        if name not in trusted.BACKENDS and not name.startswith("pil:"):
            raise BadInput(f"unknown backend {name!r}; expected one of {', '.join(trusted.BACKENDS)} or pil:BOARD")
    for name, number, least, most in (("widen_resolution", opts.widen_resolution, 1e-6, 1.0),
                                      ("widen_max_scale", opts.widen_max_scale, 1e-6, 100.0)):
        if isinstance(number, bool) or not isinstance(number, (int, float)) or not least <= number <= most:
            raise BadInput(f"{name} is {number!r}, expected a number in {least:g} .. {most:g}")
    if opts.max_steps is not None and (isinstance(opts.max_steps, bool) or not isinstance(opts.max_steps, int)
                                       or opts.max_steps < 1):
        raise BadInput(f"--max-steps is {opts.max_steps!r}, expected an integer >= 1")


def _witness_checks(src: trusted.Source, result: reach.Reachability, names: tuple[str, ...],
                    widenings: tuple[reach.Widening, ...] = ()) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Each backend's choice at every witness, in verdict order, and at every widening witness
    (a reachable one, just above a margin), in widening order."""
    w = result.witnesses()
    above = [v.witness for v in widenings if v.broken_by == "reachable" and v.witness is not None]
    x = np.concatenate([w, np.array(above, np.float32).reshape(-1, result.domain.n)])
    if not len(x):
        return {}, {}
    t = src.art if src.art is not None else trusted.from_policy(src.policy)
    out: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory(prefix="hcexport-prove-") as tmp:
        for name in names:
            backend = trusted.make_backend(name, t, Path(tmp), ckpt=src.ckpt)
            _, k = backend.act(x)
            out[name] = [int(v) for v in k]
    return ({name: ks[:len(w)] for name, ks in out.items()} if len(w) else {},
            {name: ks[len(w):] for name, ks in out.items()} if above else {})


def check_witnesses(result: reach.Reachability, checks: dict[str, list[int]],
                    widenings: tuple[reach.Widening, ...] = (), above: dict[str, list[int]] | None = None) -> None:
    """Every backend must choose k at k's reachable witness (every float32 evaluation must), and
    at the reachable witness just above each widening margin."""
    rows = [(v.k, v.witness, "the witness") for v in result.verdicts if v.verdict == "reachable"]
    wide = [(v.k, v.witness, f"the widening witness (box {100 * (v.breaks_at or 0):.4g} % wider)")
            for v in widenings if v.broken_by == "reachable" and v.witness is not None]
    for group, table in ((rows, checks), (wide, above or {})):
        for name, ks in table.items():
            if len(ks) != len(group):
                raise VerificationFailed(f"backend {name} gave {len(ks)} choices for {len(group)} witnesses")
            for (k, x, what), got in zip(group, ks):
                if got != k:
                    assert x is not None
                    raise VerificationFailed(
                        f"backend {name} chose sub-policy {got} at {what} of sub-policy {k} "
                        f"({np.array2string(x, precision=9, separator=', ')}), where every float32 "
                        f"evaluation must choose {k}")


def default_backends(src: trusted.Source) -> tuple[str, ...]:
    # a tree-gated policy's torch actor is the neural one it was distilled from: numpy instead
    names = (["torch"] if src.ckpt is not None else []) if src.policy.tree is None else ["numpy"]
    names.append("onnx")
    if src.art is None or (src.art.c_name is not None and src.art.quant is None):
        names.append("c")
    return tuple(names)


def run(opts: ProveOptions, json_path: Path | None = None, progress=None) -> dict[str, Any]:
    check(opts)
    check_json_path(json_path)
    src = trusted.open_source(opts.source)
    policy = src.policy
    spec = box_spec.parse(opts.box, policy)  # every file read, before anything runs
    box_spec.check_runnable(spec, policy)
    names = opts.backends or default_backends(src)
    if opts.episodes:  # refused before the proof, not after it
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
        radii.training_widths(policy)
    t_box = time.monotonic()
    domain, parts = box_spec.domain(spec, policy, circles(policy))
    box_seconds = time.monotonic() - t_box
    t0 = time.monotonic()
    leaves = None
    if policy.tree is not None:  # exact: one box per leaf (hcexport.analysis.tree_reach)
        result, leaves = tree_reach.decide(policy, domain)
        for v in result.verdicts if progress else ():
            progress(v)
    else:
        result = reach.decide(policy, domain, float(opts.time_limit), samples=opts.samples, seed=opts.seed,
                              progress=progress)
    wide: tuple[reach.Widening, ...] = ()
    t_wide = time.monotonic()
    if opts.widen:
        wide = reach.widen_all(policy, domain, result, float(opts.time_limit) - (time.monotonic() - t0),
                               opts.widen_resolution, opts.widen_max_scale, samples=opts.samples, seed=opts.seed,
                               exact=None if policy.tree is None else lambda d: tree_reach.decide(policy, d)[0])
    widen_seconds = time.monotonic() - t_wide
    checks, above = _witness_checks(src, result, names, wide)
    check_witnesses(result, checks, wide, above)
    verdicts = [v.to_dict() for v in result.verdicts]
    at = 0
    for d, w in zip(verdicts, wide):
        d["widening"] = w.to_dict()
        if w.broken_by == "reachable" and w.witness is not None:
            d["widening"]["chosen_by"] = {name: ks[at] for name, ks in above.items()}
            at += 1
    report: dict[str, Any] = {
        "source": str(opts.source), "env": policy.env, "num_subpolicies": policy.num_subpolicies,
        "gate_hidden": list(policy.gate_hidden), "feature_names": list(policy.feature_names),
        "domain": {"box": spec.text, "name": box_spec.name(spec), "source": domain.source,
                   "low": domain.low.tolist(), "high": domain.high.tolist(), "parts": parts,
                   "seconds": round(box_seconds, 3),
                   "circles": [[c.cos, c.sin] for c in domain.circles], "relaxation": domain.relaxation(),
                   "on_circle_tolerance": dm.ON_CIRCLE},
        "delta": result.delta, "time_limit_s": float(opts.time_limit), "samples": result.samples,
        "verdicts": verdicts,
        "counts": {name: result.count(name) for name in reach.VERDICTS},
        "reachability_seconds": round(result.seconds, 3),
        "widening_seconds": round(widen_seconds, 3),
        "witness_backends": {name: ks for name, ks in checks.items()},
        "rests_on": rests_on(result) if leaves is None else tree_rests_on(result),
    }
    if leaves is not None:
        assert policy.tree is not None
        report["gate"] = "tree"
        report["tree"] = {"depth": policy.tree.depth, "leaves": policy.tree.leaves, "leaf_verdicts": leaves}
    if opts.episodes:
        report["radii"] = noise_radii(policy, opts)
    report["seconds"] = round(time.monotonic() - t0, 3)
    return report


def rests_on(result: reach.Reachability) -> list[str]:
    """What the verdicts assume, in words."""
    methods = {v.method for v in result.verdicts}
    out = [f"the domain: {result.domain.source}; {result.domain.relaxation()}",
           f"delta = {result.delta:.6g}, the certified float32 rounding bound of any two logits over the box "
           "(hcexport.reference, every summation order, FMA or not, flush-to-zero)",
           f"float64 bound arithmetic, each bound raised by {bounds.SLACK:g} x (1 + the sum of its terms' magnitudes)"]
    if "milp" in methods:
        out.append("HiGHS's tolerances for the MILP verdicts (primal feasibility 1e-7, integrality 1e-6)")
    if "branch-and-bound" in methods:
        out.append("branch and bound uses no solver: CROWN bounds in float64 and the outer polygons above")
    out.append(f"a witness is a float32 observation in the box with each cos/sin pair on the circle within "
               f"{dm.ON_CIRCLE:g}, certified by the float64 reference and its rounding bound at that point")
    out.append(WIDENING_RESTS_ON)
    return out


WIDENING_RESTS_ON = ("each widening margin: the same search over the box grown by s times its width on each side "
                     "(a cos/sin feature clipped to [-1, 1]), s bisected on multiples of "
                     f"{100 * reach.WIDEN_RESOLUTION:g} % up to {100 * reach.WIDEN_MAX_SCALE:g} %, a share of what the "
                     "verdicts left of --time-limit; a scale it left undecided never counts as holding, and a "
                     "reachable witness above a margin is run on every backend")


def tree_rests_on(result: reach.Reachability) -> list[str]:
    """What a tree gate's verdicts assume, in words: only the domain (there is no rounding)."""
    return [f"the domain: {result.domain.source}; each cos/sin pair on the unit circle within {dm.ON_CIRCLE:g} "
            "(the physical float32 observations)",
            "the tree's float32 comparisons: each leaf's observations are exactly a box of float32 intervals, "
            "so a leaf is reachable iff its box meets the domain (decided exactly, no solver, no rounding bound)",
            "a witness is a float32 observation in its leaf's box and the domain, checked by the tree itself",
            WIDENING_RESTS_ON]


def noise_radii(policy: PiecewiseLinearPolicy, opts: ProveOptions) -> dict[str, Any]:
    """Certified radii over the visited states of opts.episodes deterministic episodes (the float64
    reference drives them), with exact MILP radii on a sample."""
    width = radii.training_widths(policy)
    act = single(NumpyPolicy(policy))
    t = time.monotonic()
    obs = np.concatenate([rollout(policy.env, opts.seed + e, act, policy.observation_keys, opts.max_steps).obs
                          for e in range(opts.episodes)])
    episodes_s = time.monotonic() - t
    t = time.monotonic()
    r = radii.certified_radii(policy, obs, width) if policy.tree is None else tree_reach.exact_radii(policy, obs, width)
    certified_s = time.monotonic() - t
    out: dict[str, Any] = {"episodes": opts.episodes, "task_seeds": [opts.seed, opts.seed + opts.episodes - 1],
                           "noise_model": "independent bounded error per feature, r x (max - min) of its training range",
                           **r.summary(), "episodes_seconds": round(episodes_s, 3), "seconds": round(certified_s, 3)}
    if policy.tree is not None:  # the tree's radii are exact already: nothing for a MILP to tighten
        out["exact"] = "exact for a tree gate: the distance to the nearest leaf box of another sub-policy"
        out["exact_sample"] = []
        out["exact_seconds"] = 0.0
        return out
    rng = np.random.default_rng(opts.seed)
    pick = rng.choice(len(obs), size=min(opts.exact_sample, len(obs)), replace=False).tolist()
    gate = bounds.Gate.of(policy)
    exact = []
    for i in pick:
        lower = float(r.radius[i])
        x0 = obs[i].astype(np.float64)
        upper = radii.attack_radius(gate, x0, int(r.k[i]), width)
        cap = radii.R_MAX if upper is None else upper
        status, value = milp.exact_radius(gate, x0, int(r.k[i]), width, cap, EXACT_TIME_LIMIT)
        exact.append({"step": int(i), "k": int(r.k[i]), "certified": lower, "attack": upper,
                      "status": status, "exact": value})
    out["exact_sample"] = exact
    out["exact_seconds"] = round(time.monotonic() - t - certified_s, 3)
    return out
