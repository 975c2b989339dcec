"""Same-seed learning comparison of two trainers (issue 14: "learning must not change").

    git worktree add /tmp/oldtrain ca3764c^           # the unbatched trainer, say
    .venv/bin/python benchmarks/compare_learning.py --trainer old=/tmp/oldtrain \\
        [--trainer prev=/tmp/ca37 ...] [--seeds 0-5] [--steps 20000] [--out DIR]

Each trainer named with --trainer NAME=PATH is the hcexport in another checkout (a git worktree
of an earlier commit); "new" is this checkout's. For every seed, every trainer runs
``python -m hcexport train --env ENV --steps N --seed S`` with its default flags otherwise, in
a fresh process (its own checkout first on PYTHONPATH), one run at a time, the trainers'
order alternating from seed to seed. A run whose checkpoint and final log line are already in
DIR is read, not run again, so a long comparison can be stopped and continued.

Printed: each seed's final return (the mean over the final evaluation's deterministic
episodes, task seeds 0-9), whether its actor weights are bit-identical to new's, and per
trainer the mean and sample std over seeds; then, for each other trainer against new, Welch's
t (unequal variances) with its degrees of freedom and two-sided p. Runs take minutes each on a
loaded 2-core machine: the figure is the returns, not the time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def run_one(name: str, checkout: Path, env_name: str, steps: int, seed: int, out: Path) -> dict:
    """Train (unless DIR has the finished run) and return the final log row."""
    ckpt = out / f"{name}-s{seed}.pt"
    log = ckpt.with_suffix(".train.jsonl")
    if ckpt.exists() and log.exists():
        rows = [json.loads(line) for line in log.read_text().splitlines()]
        if rows and rows[-1]["step"] == steps:
            return rows[-1]
    cmd = [sys.executable, "-m", "hcexport", "train", "--env", env_name, "--steps", str(steps), "--seed", str(seed),
           "--quiet", "-o", str(ckpt)]
    env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONPATH": str(checkout)}
    t = time.perf_counter()
    with open(out / f"{name}-s{seed}.log", "w") as f:
        subprocess.run(cmd, cwd=checkout, env=env, stdout=f, stderr=subprocess.STDOUT, check=True)
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    print(f"  {name} seed {seed}: {rows[-1]['mean_return']:.1f} ({time.perf_counter() - t:.0f} s)", flush=True)
    return rows[-1]


def actor_of(path: Path) -> dict:
    import torch

    return torch.load(path, weights_only=True)["actor"]


def same_weights(a: Path, b: Path) -> bool:
    import torch

    x, y = actor_of(a), actor_of(b)
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Welch's t of mean(a) - mean(b), its degrees of freedom, and the two-sided p."""
    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    if va + vb == 0:
        return (0.0 if statistics.mean(a) == statistics.mean(b) else math.inf), math.nan, 1.0
    t = (statistics.mean(a) - statistics.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    from scipy import stats

    return t, df, float(2 * stats.t.sf(abs(t), df))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trainer", action="append", default=[], metavar="NAME=PATH",
                   help="another checkout's trainer to compare with this one's (repeatable)")
    p.add_argument("--seeds", default="0-5")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--env", default="cartpole_swingup")
    p.add_argument("--out", default="/tmp/logs/train_cmp")
    args = p.parse_args()
    trainers = {"new": REPO}
    for item in args.trainer:
        name, _, path = item.partition("=")
        if not name or not path or name == "new" or not (Path(path) / "hcexport").is_dir():
            p.error(f"--trainer {item!r}: expected NAME=PATH of a checkout holding hcexport/, NAME not 'new'")
        trainers[name] = Path(path).resolve()
    if len(trainers) < 2:
        p.error("name at least one --trainer to compare with")
    seeds = seeds_of(args.seeds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(trainers)
    final: dict[str, dict[int, float]] = {n: {} for n in names}
    for i, seed in enumerate(seeds):
        for name in (names if i % 2 == 0 else names[::-1]):
            row = run_one(name, trainers[name], args.env, args.steps, seed, out)
            final[name][seed] = row["mean_return"]
    print(f"\n{args.env}, default flags, {args.steps} steps; final return = mean over the final evaluation's "
          f"episodes; runs in {out}")
    print(f"{'seed':>4s} " + " ".join(f"{n:>10s}" for n in names) + "   actor weights bit-identical to new's")
    for seed in seeds:
        same = [n for n in names[1:] if same_weights(out / f"{n}-s{seed}.pt", out / f"new-s{seed}.pt")]
        print(f"{seed:>4d} " + " ".join(f"{final[n][seed]:>10.1f}" for n in names) + "   " + (", ".join(same) or "-"))
    for n in names:
        v = [final[n][s] for s in seeds]
        print(f"{n:>10s}: mean {statistics.mean(v):.1f}, std {statistics.stdev(v) if len(v) > 1 else 0.0:.1f} "
              f"over {len(v)} seeds")
    for n in names[1:]:
        if len(seeds) < 2:
            print(f"{n} - new: Welch's t needs two seeds or more")
            continue
        t, df, pval = welch([final[n][s] for s in seeds], [final["new"][s] for s in seeds])
        print(f"{n} - new: Welch t {t:.2f} (df {df:.1f}), two-sided p {pval:.3f}")


if __name__ == "__main__":
    main()
