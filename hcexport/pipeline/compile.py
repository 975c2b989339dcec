"""The artifact of a policy: a checkpoint (or an artifact) in, a frozen artifact and its C out
(`hcexport compile`, and every command and test that compiles).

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

``--precision int8`` calibrates the integer controller first (hcexport.pipeline.int8: the
recipe, its report and the closed-loop return it keeps).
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
from hcexport.pipeline.int8 import calibrate_policy, quant_report, report_record, return_record
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.sim import recorded
from hcexport.targets.render import DEFAULT_NAME, check_options, render_files

# dm_control and MuJoCo (hcexport.sim.envs, .contract, .rollout, .ranges, and the int8 recipe's
# episodes) are imported where episodes are run or a contract is derived, not here: compiling a
# checkpoint of a bundled task needs neither (its contract is hcexport.sim.recorded's), nor torch,
# nor onnx.

PRECISIONS = artifact.PRECISIONS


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


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False, tanh: str = "builtin",
                   notices: tuple[str, ...] = (), quant: QuantizedPolicy | None = None,
                   quant_lines: tuple[str, ...] = (), packages: bool = True, fma: bool = False) -> CompileResult:
    check_options(target, name, tanh)
    out_dir = Path(out_dir)
    # before the staging folder: an error leaves nothing
    files = render_files(policy, target, name, tanh=tanh, quant=quant, packages=packages, fma=fma)
    with atomic_dir(out_dir, force=force) as stage:
        for file_name in sorted(files, key=lambda f: f == artifact.MANIFEST):  # manifest last
            with open(stage / file_name, "xb") as f:
                f.write(files[file_name])
                f.flush()
                os.fsync(f.fileno())
    manifest = json.loads(files[artifact.MANIFEST])
    return CompileResult(out_dir=out_dir, policy=policy, manifest=manifest, files=tuple(sorted(files)),
                         notices=notices, quant=quant, quant_lines=quant_lines)


def in_memory_artifact(policy: PiecewiseLinearPolicy, int8: bool = False) -> trusted.Trusted:
    """The C artifact of ``policy`` as compile writes it, held in memory (``trusted.from_policy``),
    with the sensor contract derived from its task now (hcexport.sim.contract) and, with ``int8``,
    calibrated as ``--precision int8`` does (hcexport.pipeline.int8): what verify checks a
    checkpoint through when no artifact folder is given."""
    from hcexport.sim import contract

    policy = dataclasses.replace(policy, sensors=contract.for_policy(policy))
    return trusted.from_policy(policy, "c", quant=calibrate_policy(policy) if int8 else None)


def compile_file(source: str | Path | trusted.Source, out_dir: str | Path, target: str = "c", name: str = DEFAULT_NAME,
                 force: bool = False, safe_action: list[float] | None = None,
                 ranges_from_episodes: int | None = None, range_guard: str | None = None,
                 tanh: str = "builtin", precision: str = "float32", packages: bool = True,
                 fma: bool = False) -> CompileResult:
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
    if fma and (target != "c" or precision != "float32"):
        raise BadInput(f"--fma fuses the float32 C's multiply-adds; it cannot go with --target {str(target)[:20]} "
                       f"--precision {str(precision)[:20]}: use --target c --precision float32")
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
                            quant=quant, quant_lines=lines, packages=packages, fma=fma)
    return dataclasses.replace(result, source=src.path, source_kind=src.kind)
