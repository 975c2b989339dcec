"""`hcexport train`: the trainer (hcexport.learn.train) with its progress bar."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hcexport.learn.config import TrainConfig
from hcexport.learn.train import train


def run(cfg: TrainConfig, out: Path, command: str = "", quiet: bool = False, resume: bool = False,
        tensorboard: Path | None = None) -> dict[str, Any]:
    """Train with a progress bar, a log line per evaluation and a line per snapshot written or
    resumed from; ``quiet``: none of them, so a run that succeeds prints nothing at all (its log
    is MODEL.train.jsonl). ``resume`` continues from the run's snapshot.
    The bar starts at the first step, after every check of the flags, the output and the
    snapshot: a run refused (exit 2) prints its one error line and nothing else.
    ``tensorboard``: also write TensorBoard event files there. Returns the final evaluation's log row."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn("[bold]train {task.fields[env]}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TextColumn("eval return {task.fields[ret]}"), TimeElapsedColumn(), TimeRemainingColumn()]
    bar = Progress(*columns, disable=quiet, transient=False)
    task = bar.add_task("train", total=cfg.steps, env=cfg.env, ret="-")
    started = False

    def say(line: str) -> None:
        """One plain line above the bar, whole at any console width (a log someone follows or greps)."""
        bar.console.print(line, soft_wrap=True, markup=False, highlight=False)

    def announce(line: str) -> None:
        if not quiet:
            say(line)

    def progress(step: int, row: dict[str, Any] | None) -> None:
        nonlocal started
        if not started:  # the first step: every check has passed
            bar.start()
            started = True
        if row is not None:
            bar.update(task, ret=f"{row['mean_return']:.1f}")
            if step < cfg.steps and not quiet:
                say(f"step {step}: eval return {row['mean_return']:.1f}, usage {row['subpolicy_usage']}")
        bar.update(task, completed=step)

    try:
        return train(cfg, Path(out), command=command, progress=progress, resume=resume, announce=announce,
                     tensorboard=tensorboard)
    finally:
        if started:
            bar.stop()
