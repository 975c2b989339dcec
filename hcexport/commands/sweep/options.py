"""A sweep's grid and options: the cells (task x seed x d_G), the flags shared by every cell's
training, the parsers of --envs, --seeds and --subpolicies, and ``check``, which refuses a bad grid
before Ray starts (each cell's TrainConfig validated as train does). hcexport.commands.sweep.run
runs it."""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hcexport.errors import BadInput
from hcexport.learn.config import TrainConfig
from hcexport.sim import envs

SWEPT = ("env", "seed", "subpolicies", "steps", "threads")
"""TrainConfig fields the sweep sets itself (every other field is a flag shared by all cells)."""
MAX_RETRIES = 3
"""Times Ray reruns a cell whose worker died (each retry resumes from the snapshot)."""
MAX_CELLS = 10_000
CELL_FORMAT = "hcexport-sweep-cell/1"
"""result.json's format (its "format" key); a result.json of any other is run again."""
MAX_STATE_BYTES = 1 << 20
"""The largest result.json, status.json or attempts file read back (hcexport writes ~2 kB)."""


@dataclass(frozen=True)
class Cell:
    env: str
    seed: int
    subpolicies: int

    @property
    def id(self) -> str:
        return f"{self.env}-seed{self.seed}-hc{self.subpolicies}"


@dataclass(frozen=True)
class SweepOptions:
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    subpolicies: tuple[int, ...]
    steps: int
    output: Path
    address: str | None = None
    cpus_per_trial: float = 1.0
    verify_episodes: int = 2
    train: dict[str, Any] = field(default_factory=dict)
    """Every other TrainConfig field, the same for all cells."""

    def cells(self) -> list[Cell]:
        return [Cell(e, s, d) for e in self.envs for s in self.seeds for d in self.subpolicies]


def parse_seeds(text: str) -> tuple[int, ...]:
    """"0-4" (inclusive) or "0,3,7"."""
    text = text.strip()
    m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", text)
    if m:
        lo, hi = int(m.group(1)), int(m.group(2))
        if lo > hi:
            raise BadInput(f"--seeds {text!r}: the range runs backwards ({lo} > {hi}); write it as {hi}-{lo}")
        seeds = tuple(range(lo, hi + 1))
    else:
        try:
            seeds = tuple(int(w) for w in text.split(",") if w.strip())
        except ValueError:
            raise BadInput(f"--seeds {text!r}: expected a range A-B or comma-separated integers") from None
    if not seeds:
        raise BadInput("--seeds is empty")
    if len(set(seeds)) != len(seeds):
        raise BadInput(f"--seeds {text!r} repeats a seed")
    for s in seeds:
        envs.check_seeds(s, 1, "--seeds")
    return seeds


def parse_subpolicies(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(w) for w in text.split(",") if w.strip())
    except ValueError:
        raise BadInput(f"--subpolicies {text!r}: expected comma-separated integers") from None
    if not out:
        raise BadInput("--subpolicies is empty")
    bad = next((d for d in out if d < 1), None)
    if bad is not None:
        raise BadInput(f"--subpolicies {text!r} holds {bad}; every d_G must be >= 1")
    if len(set(out)) != len(out):
        raise BadInput(f"--subpolicies {text!r} repeats a value")
    return out


def parse_envs(text: str) -> tuple[str, ...]:
    out = tuple(w.strip() for w in text.split(",") if w.strip())
    if not out:
        raise BadInput("--envs is empty")
    for e in out:
        envs.resolve(e)  # one line naming an unknown task
    if len(set(out)) != len(out):
        raise BadInput(f"--envs {text!r} repeats a task")
    return out


def config(opts: SweepOptions, cell: Cell) -> TrainConfig:
    threads = max(1, int(math.floor(opts.cpus_per_trial)))
    return TrainConfig(**{**opts.train, "env": cell.env, "seed": cell.seed, "subpolicies": cell.subpolicies,
                          "steps": opts.steps, "threads": threads})


def check(opts: SweepOptions) -> None:
    """Refuse a bad grid before Ray starts (each cell's TrainConfig is validated as train does)."""
    from hcexport.learn.train import validate

    if isinstance(opts.cpus_per_trial, bool) or not isinstance(opts.cpus_per_trial, (int, float)) \
            or not math.isfinite(opts.cpus_per_trial) or opts.cpus_per_trial <= 0:
        raise BadInput(f"--cpus-per-trial is {opts.cpus_per_trial!r}, expected a number > 0")
    if isinstance(opts.verify_episodes, bool) or not isinstance(opts.verify_episodes, int) or opts.verify_episodes < 1:
        raise BadInput(f"--verify-episodes is {opts.verify_episodes!r}, expected an integer >= 1")
    cells = opts.cells()
    if len(cells) > MAX_CELLS:
        raise BadInput(f"the grid has {len(cells)} cells, over the limit of {MAX_CELLS}")
    for cell in cells:
        validate(config(opts, cell))
    out = Path(opts.output)
    if out.exists() and not out.is_dir():
        raise BadInput(f"-o {str(out)!r} exists and is not a folder")
    if not out.parent.is_dir():
        raise BadInput(f"-o {str(out)!r}: folder {str(out.parent)!r} does not exist")
    # the cells' folders are written into: never through a symlink, never over a file
    for d in [out / "cells", *(out / "cells" / c.id for c in cells)]:
        if d.is_symlink() or (os.path.lexists(d) and not d.is_dir()):
            what = "a symlink" if d.is_symlink() else "not a folder"
            raise BadInput(f"-o {str(out)!r}: {d.relative_to(out)} is {what}; a sweep writes its cells into "
                           "plain folders (remove it)")
        if d.name == "cells" and not d.exists():
            break
        for name in ("result.json", "attempts"):  # replaced or removed by a rerun: files only
            if d.name != "cells" and (d / name).is_dir() and not (d / name).is_symlink():
                raise BadInput(f"-o {str(out)!r}: {(d / name).relative_to(out)} is a folder; remove it")
