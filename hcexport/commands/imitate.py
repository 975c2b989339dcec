"""`hcexport imitate TEACHER --env ENV --subpolicies D -o MODEL.pt`: an HC controller that acts like
a trained policy (learn/imitate's DAgger), from a teacher read by formats/teachers (an SB3 zip, an
ONNX actor, an hcexport checkpoint) or, through the Python API ``hcexport.imitate``, a callable.

The checkpoint is `hcexport train`'s: compile, verify, prove and explain take it unchanged.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadInput
from hcexport.formats import teachers
from hcexport.formats.fsutil import atomic_write_bytes, check_json_path
from hcexport.learn.imitate import ImitateConfig, ImitateResult, imitate, validate


def teacher_for(source: str | Path | Callable[[np.ndarray], Any], env: str) -> teachers.Teacher:
    """The teacher ``source`` names (a file, or a callable obs -> action in the task's units),
    checked against task ``env``'s sizes."""
    from hcexport.sim import envs

    spec = envs.spec(env)
    if callable(source) and not isinstance(source, (str, Path)):
        return teachers.from_callable(source, spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high)
    if not isinstance(source, (str, Path)):
        raise BadInput(f"teacher is a {type(source).__name__}; expected a file path or a callable obs -> action")
    return teachers.read(source, spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high)


def run(teacher: str | Path | Callable[[np.ndarray], Any], *, env: str, subpolicies: int, out: str | Path,
        command: str = "", force: bool = False, progress: Callable[[dict[str, Any]], None] | None = None,
        **options: Any) -> ImitateResult:
    """``hcexport.imitate``: imitate ``teacher`` with an HC actor of ``subpolicies`` sub-policies in
    task ``env`` and write its checkpoint to ``out``; ``options`` are ImitateConfig's fields
    (iterations, episodes, epochs, seed, gate_hidden, ...)."""
    known = set(ImitateConfig.__dataclass_fields__) - {"env", "subpolicies"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise BadInput(f"imitate takes no option {unknown[0]!r}; its options are {', '.join(sorted(known))}")
    if "gate_hidden" in options:
        options["gate_hidden"] = tuple(options["gate_hidden"])
    cfg = ImitateConfig(env=env, subpolicies=subpolicies, **options)
    validate(cfg)  # flags before the teacher is read
    return imitate(teacher_for(teacher, env), cfg, out, command=command, force=force, progress=progress)


def row_line(row: dict[str, Any]) -> str:
    return (f"  iter {row['iteration']:>2} ({row['driver']:>7}): {row['states']:>7} states, loss {row['loss']:.4f}, "
            f"|da| {row['action_error']:.3f}, agree {100 * row['agreement']:5.1f} %, return {row['driver_return']:.1f}")


def lines(r: ImitateResult) -> list[str]:
    rep = r.report()
    s, t = rep["student_mean_return"], rep["teacher_mean_return"]
    seeds = f"task seeds {r.eval_seeds[0]}-{r.eval_seeds[-1]}"
    share = f", {100 * s / t:.1f} % of the teacher's" if t > 0 else ""
    return [f"wrote {r.output}: HC{r.config.subpolicies} imitating {r.teacher.kind} teacher {r.teacher.source}",
            f"  student return {s:.1f}, teacher {t:.1f} on {seeds} (held out){share}",
            f"  on the student's states: mean |da| {r.action_error:.4f} (scaled actions), "
            f"{100 * r.agreement:.1f} % within {r.config.tolerance}; sub-policies used {rep['distinct_subpolicies']} "
            f"of {r.config.subpolicies} {r.usage}; {r.seconds:.1f} s"] + _finetune_lines(r)


def _finetune_lines(r: ImitateResult) -> list[str]:
    ft = r.extra.get("finetune")
    if not ft:
        return []
    seeds = f"task seeds {ft['seeds'][0]}-{ft['seeds'][-1]}"
    return [f"  fine-tuned {ft['steps']} SAC steps from the imitated actor: return {np.mean(ft['returns']):.1f} "
            f"on {seeds} ({ft['seconds']:.1f} s)"]


def run_cli(teacher: str, cfg: ImitateConfig, out: Path, command: str, force: bool, json_path: Path | None,
            quiet: bool) -> int:
    check_json_path(json_path)
    validate(cfg)
    r = imitate(teacher_for(teacher, cfg.env), cfg, out, command=command, force=force,
                progress=None if quiet else lambda row: print(row_line(row), flush=True))
    for line in lines(r):
        print(line)
    if json_path is not None:
        atomic_write_bytes(json_path, (json.dumps(r.report(), indent=2, allow_nan=False) + "\n").encode())
    return 0
