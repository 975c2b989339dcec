"""`hcexport prove`: which sub-policies can ever be chosen, and how much sensor noise changes the
choice, decided over a domain of observations rather than sampled from episodes.

    MODEL.pt | ARTIFACT/ --> PiecewiseLinearPolicy --> domain (training box, or --box FILE.json,
                                                        with the task's cos/sin pairs on the circle)
                         --> analysis.reach.decide: one verdict per sub-policy, with witnesses
                         --> the witnesses run on every backend (torch, onnx, c): each must choose k
                         --> analysis.radii over the visited states of N deterministic episodes,
                             with analysis.milp.exact_radius on a sample

The float gate is what is analysed; for an int8 artifact that is the float policy it was
calibrated from (its own flips are bounded by the quantisation bound, issue 12).
"""

from __future__ import annotations

import json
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
from hcexport.errors import BadInput, VerificationFailed
from hcexport.formats.fsutil import check_json_path
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sim import contract, envs
from hcexport.sim.rollout import rollout, single

MAX_BOX_BYTES = 1 << 20
EXACT_TIME_LIMIT = 10.0
"""Seconds for the MILPs of one exact radius."""


@dataclass(frozen=True)
class ProveOptions:
    source: Path
    box: str = "training"
    """"training" (the policy's training ranges) or a JSON file of per-feature [lo, hi]."""
    time_limit: float = 300.0
    """Seconds for all the reachability verdicts together."""
    samples: int = 100_000
    seed: int = 0
    episodes: int = 5
    """Deterministic episodes whose visited states get noise radii (0: none)."""
    exact_sample: int = 3
    """Visited states whose radius the MILP computes exactly, to show how tight the bound is."""
    max_steps: int | None = None
    backends: tuple[str, ...] = field(default=())
    """Backends that must choose k at each witness (default: torch for a checkpoint, onnx, c)."""


FLOAT32_MAX = float(np.finfo(np.float32).max)
"""The largest bound a box may give: an observation is float32, so a bound beyond its range
describes no observation (and would overflow the analysis's float64 products and samplers)."""
MAX_INT_DIGITS = 39
"""The most digits an integer bound may have (FLOAT32_MAX has 39); a longer one is refused as
text, before Python converts it (json's own limit, 4,300 digits, raises)."""


def _bounded_int(text: str) -> int:
    """json's parse_int: refuse an integer too long for any float32 before converting it."""
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise BadInput(f"--box holds an integer of {digits} digits, outside float32's range "
                       f"(|bound| <= {FLOAT32_MAX:.8g}): an observation is float32")
    return int(text)


def _finite_pair(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise BadInput(f"{where} is {json.dumps(value)[:40]}, expected [lo, hi]")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise BadInput(f"{where} holds {json.dumps(v)[:40]}, expected a number")
        if isinstance(v, float) and not math.isfinite(v):
            raise BadInput(f"{where} holds {v!r}, expected a finite number")
        if abs(v) > FLOAT32_MAX:  # an int is compared exactly, never converted first
            raise BadInput(f"{where} holds {float(v):.8g}, outside float32's range (|bound| <= {FLOAT32_MAX:.8g}): "
                           "an observation is float32")
        out.append(float(v))
    if out[0] > out[1]:
        raise BadInput(f"{where} has lo {out[0]!r} > hi {out[1]!r}")
    return out[0], out[1]


def read_box(path: Path, policy: PiecewiseLinearPolicy) -> tuple[np.ndarray, np.ndarray]:
    """A box file: a JSON list of one [lo, hi] per feature, in order, or an object mapping every
    feature name to [lo, hi]."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise BadInput(f"--box {str(path)!r}: {e.strerror or e}") from None
    if len(raw) > MAX_BOX_BYTES:
        raise BadInput(f"--box {str(path)!r} is {len(raw)} bytes, over the limit of {MAX_BOX_BYTES}")

    def constant(name: str) -> float:
        raise BadInput(f"--box {str(path)!r} holds {name}, expected finite numbers")

    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=constant, parse_int=_bounded_int)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise BadInput(f"--box {str(path)!r} is not JSON: {str(e).splitlines()[0][:80]}") from None
    names = policy.feature_names
    if isinstance(data, dict):
        unknown = sorted(str(k) for k in data if k not in names)
        if unknown:
            raise BadInput(f"--box names feature {unknown[0][:40]!r}, which the policy does not have")
        missing = [n for n in names if n not in data]
        if missing:
            raise BadInput(f"--box gives {len(data)} of the policy's {len(names)} features; {missing[0]!r} is missing")
        pairs = [_finite_pair(data[n], f"--box feature {n!r}") for n in names]
    elif isinstance(data, list):
        if len(data) != len(names):
            raise BadInput(f"--box gives {len(data)} features; the policy has {len(names)}")
        pairs = [_finite_pair(v, f"--box feature {i} ({names[i]!r})") for i, v in enumerate(data)]
    else:
        raise BadInput(f"--box {str(path)!r} is a JSON {type(data).__name__}, expected a list of [lo, hi] "
                       "or an object of feature name: [lo, hi]")
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def build_domain(policy: PiecewiseLinearPolicy, box: str) -> dm.Domain:
    """The domain of the proof: the box, with the task's cos/sin pairs on the unit circle."""
    circles = contract.circles(policy.env) if policy.env in envs.TASKS else ()
    if box == "training":
        return dm.training_domain(policy, circles)
    low, high = read_box(Path(box), policy)
    return dm.Domain(low, high, tuple(dm.Circle(i, j) for i, j in circles), f"box file {Path(box).name}")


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
    if opts.max_steps is not None and (isinstance(opts.max_steps, bool) or not isinstance(opts.max_steps, int)
                                       or opts.max_steps < 1):
        raise BadInput(f"--max-steps is {opts.max_steps!r}, expected an integer >= 1")


def _witness_checks(src: trusted.Source, result: reach.Reachability, names: tuple[str, ...]) -> dict[str, list[int]]:
    """Each backend's choice at every witness, in verdict order."""
    w = result.witnesses()
    if not len(w):
        return {}
    t = src.art if src.art is not None else trusted.from_policy(src.policy)
    out: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory(prefix="hcexport-prove-") as tmp:
        for name in names:
            backend = trusted.make_backend(name, t, Path(tmp), ckpt=src.ckpt)
            _, k = backend.act(w)
            out[name] = [int(v) for v in k]
    return out


def check_witnesses(result: reach.Reachability, checks: dict[str, list[int]]) -> None:
    """Every backend must choose k at k's reachable witness (every float32 evaluation must)."""
    rows = [v for v in result.verdicts if v.verdict == "reachable"]
    for name, ks in checks.items():
        for v, got in zip(rows, ks):
            if got != v.k:
                assert v.witness is not None
                raise VerificationFailed(
                    f"backend {name} chose sub-policy {got} at the witness of sub-policy {v.k} "
                    f"({np.array2string(v.witness, precision=9, separator=', ')}), where every float32 "
                    f"evaluation must choose {v.k}")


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
    domain = build_domain(policy, opts.box)
    names = opts.backends or default_backends(src)
    if opts.episodes:  # refused before the proof, not after it
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
        radii.training_widths(policy)
    t0 = time.monotonic()
    leaves = None
    if policy.tree is not None:  # exact: one box per leaf (hcexport.analysis.tree_reach)
        result, leaves = tree_reach.decide(policy, domain)
        for v in result.verdicts if progress else ():
            progress(v)
    else:
        result = reach.decide(policy, domain, float(opts.time_limit), samples=opts.samples, seed=opts.seed,
                              progress=progress)
    checks = _witness_checks(src, result, names)
    check_witnesses(result, checks)
    report: dict[str, Any] = {
        "source": str(opts.source), "env": policy.env, "num_subpolicies": policy.num_subpolicies,
        "gate_hidden": list(policy.gate_hidden),
        "domain": {"source": domain.source, "low": domain.low.tolist(), "high": domain.high.tolist(),
                   "circles": [[c.cos, c.sin] for c in domain.circles], "relaxation": domain.relaxation(),
                   "on_circle_tolerance": dm.ON_CIRCLE},
        "delta": result.delta, "time_limit_s": float(opts.time_limit), "samples": result.samples,
        "verdicts": [v.to_dict() for v in result.verdicts],
        "counts": {name: result.count(name) for name in reach.VERDICTS},
        "reachability_seconds": round(result.seconds, 3),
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
    return out


def tree_rests_on(result: reach.Reachability) -> list[str]:
    """What a tree gate's verdicts assume, in words: only the domain (there is no rounding)."""
    return [f"the domain: {result.domain.source}; each cos/sin pair on the unit circle within {dm.ON_CIRCLE:g} "
            "(the physical float32 observations)",
            "the tree's float32 comparisons: each leaf's observations are exactly a box of float32 intervals, "
            "so a leaf is reachable iff its box meets the domain (decided exactly, no solver, no rounding bound)",
            "a witness is a float32 observation in its leaf's box and the domain, checked by the tree itself"]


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
