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

``--precision int8`` (``calibrate_policy``) calibrates the integer controller
(hcexport.quant.calibrate) on the training ranges and the visited states of deterministic float
episodes on task seeds 1000-1004 (CALIBRATION_SEEDS, which verify runs again), then reports its
agreement with the float policy on held-out sets: the visited states of the float controller's
episodes on task seeds 0-4, 4,000 uniform draws inside the training ranges (seed 1) and 1,000
points bisected onto sub-policy boundaries between those draws, every flip against the
quantisation bound; and the closed-loop return it keeps: the float controller and numpy-int8
(which NAME_act matches bit for bit) each drive deterministic episodes on task seeds 0-9
(RETURN_SEEDS, issue 12's walker figure). That summary is written into NAME.h's comment and the
manifest, with the command that measured it.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcexport import trusted
from hcexport.backends import NumpyPolicy, QuantNumpyPolicy
from hcexport.errors import BadInput
from hcexport.formats import artifact
from hcexport.formats.artifact import RANGE_GUARDS
from hcexport.formats.fsutil import atomic_dir
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant import calibrate as qcal
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.sim import recorded
from hcexport.targets.render import DEFAULT_NAME, check_options, render_files

# dm_control and MuJoCo (hcexport.sim.envs, .contract, .rollout, .ranges, and verify's probes) are
# imported where episodes are run or a contract is derived, not here: compiling a checkpoint of a
# bundled task needs neither (its contract is hcexport.sim.recorded's), nor torch, nor onnx.

PRECISIONS = artifact.PRECISIONS
CALIBRATION_SEEDS = tuple(range(1000, 1005))
"""Task seeds of the deterministic float episodes whose visited states calibration uses."""
REPORT_SEEDS = tuple(range(5))
"""Task seeds of the held-out episodes compile's agreement report uses."""
REPORT_RANDOM, REPORT_BOUNDARY, REPORT_SEED = 4000, 1000, 1
RETURN_SEEDS = tuple(range(10))
"""Task seeds of the closed-loop episodes whose returns the header states (issue 12's figure)."""


@dataclass(frozen=True)
class CompileResult:
    out_dir: Path
    policy: PiecewiseLinearPolicy
    manifest: dict
    files: tuple[str, ...]
    notices: tuple[str, ...] = ()
    """One line each: what the artifact lacks and how to get it (no contract, no ranges)."""
    quant: QuantizedPolicy | None = None
    quant_lines: tuple[str, ...] = ()
    """--precision int8: the agreement report (calibrate.QuantReport.lines)."""
    source: Path | None = None
    """What it was compiled from (``compile_file``'s source), if a file or folder."""
    source_kind: str | None = None
    """"checkpoint" or "artifact" (``trusted.Source.kind``), with ``source``."""


def check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise BadInput(f"--precision {str(precision)[:20]!r} is not offered; expected one of {', '.join(PRECISIONS)}")


def visited_states(policy: PiecewiseLinearPolicy, seeds: tuple[int, ...]) -> np.ndarray:
    """float32 [N, n]: the observations of the float controller's deterministic episodes."""
    from hcexport.sim.rollout import rollout, single

    act = single(NumpyPolicy(policy))
    return np.concatenate([rollout(policy.env, s, act, policy.observation_keys).obs for s in seeds])


def calibrate_policy(policy: PiecewiseLinearPolicy, seeds: tuple[int, ...] = CALIBRATION_SEEDS,
                     draw_seed: int = 0) -> QuantizedPolicy:
    """The integer controller of ``policy`` (hcexport.quant.calibrate.calibrate on the training ranges
    and the visited states of the episodes on task ``seeds``): deterministic, so verify runs it
    again and requires the same integers."""
    from hcexport.sim import envs

    policy.need_ranges("--precision int8 (calibration)")
    if policy.env not in envs.TASKS:
        raise BadInput(f"--precision int8 calibrates on episodes of the task, and {policy.env[:40]!r} is not a task "
                       "hcexport offers")
    qp = qcal.calibrate(policy, visited_states(policy, seeds), seed=draw_seed)
    return dataclasses.replace(qp, calibration={**qp.calibration, "episode_seeds": list(seeds)})


def return_record(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy,
                  seeds: tuple[int, ...] = RETURN_SEEDS) -> dict:
    """The closed-loop return the integer controller keeps: deterministic episodes on task
    ``seeds``, the float controller (numpy) and the integer one (numpy-int8, which NAME_act
    matches bit for bit, as verify checks) each driving its own."""
    from hcexport.sim.rollout import rollout, single

    f = [rollout(policy.env, s, single(NumpyPolicy(policy)), policy.observation_keys).ret for s in seeds]
    q = [rollout(policy.env, s, single(QuantNumpyPolicy(qp)), policy.observation_keys).ret for s in seeds]
    consecutive = seeds == tuple(range(seeds[0], seeds[-1] + 1))
    where = f"task seeds {seeds[0]}-{seeds[-1]}" if consecutive else f"task seeds {list(seeds)}"
    kept = sum(q) / sum(f) if sum(f) else float("nan")
    return {"return_kept": (f"{100 * kept:.2f}% of the float controller's closed-loop return (int8 {sum(q) / len(q):.1f} "
                            f"vs float {sum(f) / len(f):.1f} per episode, {where}; int8 as numpy-int8, bit-identical "
                            "to NAME_act)"),
            "return_per_seed": "int8/float " + " ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(q, f))}


def quant_report(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy) -> qcal.QuantReport:
    """Agreement with the float policy on held-out visited, random-in-range and boundary sets."""
    from hcexport.commands.verify.probe import boundary_pairs

    r = policy.need_ranges("the int8 report")
    rng = np.random.default_rng(REPORT_SEED)
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    random = (lo + rng.random((REPORT_RANDOM, policy.obs_dim)) * (hi - lo)).astype(np.float32)
    k_random = qcal.float_forward(policy, random)[1][-1].argmax(axis=1)
    boundary = boundary_pairs(policy, random.astype(np.float64), k_random, REPORT_BOUNDARY, rng)
    sets = {"visited": visited_states(policy, REPORT_SEEDS), "random": random, "boundary": boundary}
    witnesses = reachability_witnesses(policy)
    if len(witnesses):
        sets["witnesses"] = witnesses
    return qcal.report(policy, qp, sets)


WITNESS_TIME_LIMIT = 20.0
"""Seconds compile gives the reachability verdicts whose witnesses join the int8 report."""


def reachability_witnesses(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """float32 [W, n]: one certified witness per sub-policy proven reachable over the training box
    (analysis.reach, as `hcexport prove` finds them), where the float gate must choose it."""
    from hcexport.analysis import reach
    from hcexport.analysis.domain import training_domain
    from hcexport.sim import contract, envs

    circles = contract.circles(policy.env) if policy.env in envs.TASKS else ()
    return reach.decide(policy, training_domain(policy, circles), WITNESS_TIME_LIMIT).witnesses()


def report_record(rep: qcal.QuantReport, command: str) -> dict:
    """The report's summary as the manifest and NAME.h's comment keep it."""
    seeds = f"task seeds {REPORT_SEEDS[0]}-{REPORT_SEEDS[-1]}"
    what = {"visited": f"visited states of the float controller, {seeds}, held out",
            "random": f"uniform in the training ranges, seed {REPORT_SEED}", "boundary": "on sub-policy boundaries",
            "witnesses": "one witness per sub-policy proven reachable (hcexport prove)"}
    out: dict = {}
    for s in rep.sets:
        out[f"agreement_{s.name}"] = (f"{100 * s.agreement:.2f}% same k as float of {s.count} "
                                      f"({what.get(s.name, s.name)}); flips {s.flips}, explained by the bound "
                                      f"{s.flips - s.unexplained}; max action error {s.max_action_error:.3g}")
    out["measured_by"] = command
    return out


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False, tanh: str = "builtin",
                   notices: tuple[str, ...] = (), quant: QuantizedPolicy | None = None,
                   quant_lines: tuple[str, ...] = (), packages: bool = True) -> CompileResult:
    check_options(target, name, tanh)
    out_dir = Path(out_dir)
    # before the staging folder: an error leaves nothing
    files = render_files(policy, target, name, tanh=tanh, quant=quant, packages=packages)
    with atomic_dir(out_dir, force=force) as stage:
        for file_name in sorted(files, key=lambda f: f == artifact.MANIFEST):  # manifest last
            with open(stage / file_name, "xb") as f:
                f.write(files[file_name])
                f.flush()
                os.fsync(f.fileno())
    manifest = json.loads(files[artifact.MANIFEST])
    return CompileResult(out_dir=out_dir, policy=policy, manifest=manifest, files=tuple(sorted(files)),
                         notices=notices, quant=quant, quant_lines=quant_lines)


def compile_file(source: str | Path | trusted.Source, out_dir: str | Path, target: str = "c", name: str = DEFAULT_NAME,
                 force: bool = False, safe_action: list[float] | None = None,
                 ranges_from_episodes: int | None = None, range_guard: str | None = None,
                 tanh: str = "builtin", precision: str = "float32", packages: bool = True) -> CompileResult:
    """``safe_action``: the action written on every error, one value per action inside its
    range (default: kept from an artifact source, else the middle of the range).
    ``ranges_from_episodes``: measure the training ranges from that many episodes (task seeds
    0 ..), replacing any the source holds. ``range_guard``: "safe" makes NAME_act refuse an
    observation outside them (default: kept from an artifact source, else "off"). ``tanh``:
    "builtin" (hc_runtime.h's) or "libm". ``precision``: "float32", or "int8" (the fixed-point C,
    calibrated here: needs the training ranges and --target c). ``packages``: the build-system
    files beside the C (targets.render.PACKAGES; --no-packages leaves them out). ``source``: a
    checkpoint file, an artifact folder, or either as ``trusted.open_source`` read it."""
    check_options(target, name, tanh)
    check_precision(precision)
    if precision != "float32" and target != "c":
        raise BadInput(f"--precision {precision} is a C target: use --target c")
    if safe_action is not None and not isinstance(safe_action, (list, tuple)):
        raise BadInput(f"safe action {safe_action!r} is not a list of numbers")
    if range_guard is not None and range_guard not in RANGE_GUARDS:
        raise BadInput(f"--range-guard is {range_guard!r}; expected one of {', '.join(RANGE_GUARDS)}")
    # A tampered artifact is refused as a source too; one of another hcexport version is read from
    # its hash-checked arrays, which is how an old artifact is upgraded.
    src = source if isinstance(source, trusted.Source) else trusted.open_source(source, other_versions=True)
    source = src.path
    policy = src.policy
    if precision != "float32" and policy.tree is not None:
        raise BadInput(f"--precision {precision} quantises the neural gate's arithmetic; {Path(source).name} is tree-gated, "
                       "and a tree only compares float32 values: compile it as float32")
    if safe_action is not None:
        policy = dataclasses.replace(policy, chosen_safe_action=np.asarray(safe_action, np.float64))
    if policy.sensors is None:
        policy = dataclasses.replace(policy, sensors=recorded.for_policy(policy))
    if ranges_from_episodes is not None:
        from hcexport.sim import ranges as measured_ranges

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
    quant: QuantizedPolicy | None = None
    lines: tuple[str, ...] = ()
    if precision != "float32":
        quant = calibrate_policy(policy)
        rep = quant_report(policy, quant)
        command = (f"hcexport compile {Path(source).name} --target c --precision {precision}"
                   + (" --range-guard safe" if policy.range_guard else ""))
        returns = return_record(policy, quant)
        record = report_record(rep, command)
        record = {**{k: v for k, v in record.items() if k != "measured_by"}, **returns, "measured_by": record["measured_by"]}
        quant = dataclasses.replace(quant, calibration={**quant.calibration, **record})
        lines = tuple(rep.lines()) + (f"return kept: {returns['return_kept']}", f"  {returns['return_per_seed']}")
    result = compile_policy(policy, out_dir, target=target, name=name, force=force, tanh=tanh, notices=tuple(notices),
                            quant=quant, quant_lines=lines, packages=packages)
    return dataclasses.replace(result, source=src.path, source_kind=src.kind)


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
