"""`hcexport compile`: a checkpoint (or an artifact) in, a frozen artifact and its C out.

    source --load--> PiecewiseLinearPolicy --> DIR/gate.onnx, coefficients.npy, bias.npy
                                           --> DIR/NAME.h, hc_runtime.h        (--target c)
                                           --> DIR/NAME_selftest.h             (on-device test vectors)
                                           --> DIR/manifest.json               (last: hashes of all)

Everything is written into a staging folder beside DIR and renamed into place in one step, so
an error at any point leaves no DIR that looks complete.

A checkpoint's policy gets its sensor contract derived from the task's MuJoCo model
(hcexport.sim.contract: offline, no episodes) and its training ranges from the checkpoint;
``ranges_from_episodes`` measures them instead (hcexport.sim.ranges). An artifact source keeps
the contract and ranges its manifest holds.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcexport import trusted
from hcexport.errors import BadInput
from hcexport.formats import artifact
from hcexport.formats.artifact import RANGE_GUARDS
from hcexport.formats.fsutil import atomic_dir
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sensors import SensorContract
from hcexport.sim import contract, envs
from hcexport.sim import ranges as measured_ranges
from hcexport.targets.render import DEFAULT_NAME, check_options, render_files


@dataclass(frozen=True)
class CompileResult:
    out_dir: Path
    policy: PiecewiseLinearPolicy
    manifest: dict
    files: tuple[str, ...]
    notices: tuple[str, ...] = ()
    """One line each: what the artifact lacks and how to get it (no contract, no ranges)."""


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False, tanh: str = "builtin",
                   notices: tuple[str, ...] = ()) -> CompileResult:
    check_options(target, name, tanh)
    out_dir = Path(out_dir)
    files = render_files(policy, target, name, tanh=tanh)  # before the staging folder: an error leaves nothing
    with atomic_dir(out_dir, force=force) as stage:
        for file_name in sorted(files, key=lambda f: f == artifact.MANIFEST):  # manifest last
            with open(stage / file_name, "xb") as f:
                f.write(files[file_name])
                f.flush()
                os.fsync(f.fileno())
    manifest = json.loads(files[artifact.MANIFEST])
    return CompileResult(out_dir=out_dir, policy=policy, manifest=manifest, files=tuple(sorted(files)),
                         notices=notices)


def sensor_contract(policy: PiecewiseLinearPolicy) -> SensorContract | None:
    """The contract derived from the policy's task, or None when hcexport offers no such task
    or the task's observations are not the policy's."""
    if policy.env not in envs.TASKS:
        return None
    try:
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
    except BadInput:
        return None
    return contract.derive(policy.env)


def compile_file(source: str | Path, out_dir: str | Path, target: str = "c", name: str = DEFAULT_NAME,
                 force: bool = False, safe_action: list[float] | None = None,
                 ranges_from_episodes: int | None = None, range_guard: str | None = None,
                 tanh: str = "builtin") -> CompileResult:
    """``safe_action``: the action written on every error, one value per action inside its
    range (default: kept from an artifact source, else the middle of the range).
    ``ranges_from_episodes``: measure the training ranges from that many episodes (task seeds
    0 ..), replacing any the source holds. ``range_guard``: "safe" makes NAME_act refuse an
    observation outside them (default: kept from an artifact source, else "off"). ``tanh``:
    "builtin" (hc_runtime.h's) or "libm"."""
    check_options(target, name, tanh)
    if safe_action is not None and not isinstance(safe_action, (list, tuple)):
        raise BadInput(f"safe action {safe_action!r} is not a list of numbers")
    if range_guard is not None and range_guard not in RANGE_GUARDS:
        raise BadInput(f"--range-guard is {range_guard!r}; expected one of {', '.join(RANGE_GUARDS)}")
    # A tampered artifact is refused as a source too; one of another hcexport version is read from
    # its hash-checked arrays, which is how an old artifact is upgraded.
    src = trusted.open_source(source, other_versions=True)
    policy = src.policy
    if safe_action is not None:
        policy = dataclasses.replace(policy, chosen_safe_action=np.asarray(safe_action, np.float64))
    if policy.sensors is None:
        policy = dataclasses.replace(policy, sensors=sensor_contract(policy))
    if ranges_from_episodes is not None:
        policy = dataclasses.replace(policy, ranges=measured_ranges.measure(policy, ranges_from_episodes))
    notices = []
    if policy.sensors is None:
        notices.append(f"no sensor contract: {policy.env!r} is not a task hcexport offers, so units, sources and the "
                       "control period are written as unknown")
    if policy.ranges is None:
        notices.append("no training ranges: the checkpoint recorded none; measure them with --ranges-from-episodes N")
    if range_guard is not None:
        if range_guard == "safe":
            policy.need_ranges("--range-guard safe")
        policy = dataclasses.replace(policy, range_guard=range_guard == "safe")
    return compile_policy(policy, out_dir, target=target, name=name, force=force, tanh=tanh, notices=tuple(notices))


def contract_lines(policy: PiecewiseLinearPolicy) -> list[str]:
    """The sensor contract and training ranges as `hcexport compile` prints them."""
    s, r = policy.sensors, policy.ranges
    lines = []
    if s is not None:
        lines.append(f"control period {s.control_period_s:g} s ({s.physics_steps_per_control} physics step(s) of "
                     f"{s.physics_timestep_s:g} s); {s.derived_from}")
    if r is not None:
        lines.append(f"training ranges: {r.count} observations, source {r.source}"
                     + ("" if policy.range_guard is False else "; range guard on (safe action outside them)"))
    width = max(len(n) for n in policy.feature_names) if policy.feature_names else 0
    width = min(width, 32)
    for i, name in enumerate(policy.feature_names):
        unit = s.features[i].unit if s is not None else "unknown"
        source = s.features[i].source if s is not None else "unknown"
        span = f"[{float(r.min[i]):.4g}, {float(r.max[i]):.4g}]" if r is not None else "range not recorded"
        lines.append(f"  obs[{i}] {_shown(name):<{width}}  {unit:<6} {span:<22} {source}")
    for i, name in enumerate(policy.action_names):
        drives = s.actions[i].drives if s is not None else "unknown"
        lines.append(f"  action[{i}] {_shown(name)}: [{float(policy.action_low[i]):g}, "
                     f"{float(policy.action_high[i]):g}]; {drives}")
    return lines


def _shown(name: str) -> str:
    """A name as a terminal line may show it: printable, at most 32 characters."""
    return (name if name.isprintable() else ascii(name)[1:-1])[:32]
