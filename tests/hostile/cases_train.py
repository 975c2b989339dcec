"""`train`'s outputs (issue 24, N9): a symbolic link at -o or at the lock is refused, and so
are names that collide with a side file. The runs that exit 0 (links planted as side files,
a second run into a held output) are tests/hostile/test_train_outputs.py.
"""

from __future__ import annotations

import os
from collections.abc import Callable

from cases import ENV, Case, Env

STEPS = 40
SNAPSHOT_STEP = 20


def flags(steps: int = STEPS, snapshot_every: int = SNAPSHOT_STEP) -> list[str]:
    """A tiny run (tiny networks, torch's kernels: no compiler)."""
    return ["--env", ENV, "--subpolicies", "2", "--steps", str(steps), "--seed", "0", "--seed-steps", "10",
            "--eval-every", "10", "--eval-episodes", "1", "--final-eval-episodes", "1", "--batch-size", "4",
            "--gate-hidden", "4", "--critic-hidden", "4", "--logstd-hidden", "4", "--snapshot-every",
            str(snapshot_every), "--kernels", "torch", "--quiet"]


def _output_cases() -> list[Case]:
    def symlinked_output(e: Env) -> list[str]:
        (e.tmp / "victim.pt").write_text("not yours")
        os.symlink(e.tmp / "victim.pt", e.tmp / "t.pt")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def symlinked_lock(e: Env) -> list[str]:
        (e.tmp / "victim.txt").write_text("not yours")
        os.symlink(e.tmp / "victim.txt", e.tmp / "t.lock")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def hardlinked_lock(e: Env) -> list[str]:
        (e.tmp / "victim.txt").write_text("not yours")
        os.link(e.tmp / "victim.txt", e.tmp / "t.lock")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def named(name: str) -> Callable[[Env], list[str]]:
        return lambda e: ["train", *flags(), "-o", str(e.tmp / name)]

    def folder(e: Env) -> list[str]:
        (e.tmp / "d.pt").mkdir()
        return ["train", *flags(), "-o", str(e.tmp / "d.pt")]

    return [
        Case("train-output-symlink", symlinked_output, 2, r"output '[^']*t\.pt' is a symbolic link; train writes",
             keeps=("victim.pt",)),
        Case("train-lock-symlink", symlinked_lock, 2, r"lock file '[^']*t\.lock' is a symbolic link",
             keeps=("victim.txt",)),
        Case("train-lock-hardlink", hardlinked_lock, 2, r"lock file '[^']*t\.lock' is linked 2 times",
             keeps=("victim.txt",)),
        Case("train-output-folder", folder, 2, r"output '[^']*d\.pt' is a folder"),
        *[Case(f"train-output-named-{suffix.strip('.').replace('.', '-')}", named("t" + suffix), 2,
               rf"ends in '{suffix.replace('.', r'[.]')}', the name of a file train writes beside a checkpoint")
          for suffix in (".snapshot.pt", ".train.jsonl", ".curve.png", ".lock")],
    ]


def cases() -> list[Case]:
    return _output_cases()
