"""Wall time of `hcexport compile` (a fresh process: imports, load, ONNX, C, self-test header).

    .venv/bin/python benchmarks/bench_compile.py [--baseline PATH] [--repeats 5]

Each run is `python -m hcexport compile examples/cartpole_swingup_hc8.pt --target c -o TMP`
in a new process, so the figure includes Python's start-up and every import the command makes.
With ``--baseline PATH`` (another checkout of hcexport, say a git worktree of an older commit)
both are timed in the same run, interleaved, and the ratio is printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def once(repo: Path, out: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(repo)}
    cmd = [sys.executable, "-m", "hcexport", "compile", str(REPO / "examples" / "cartpole_swingup_hc8.pt"),
           "--target", "c", "-o", str(out), "--force"]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=repo, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path, help="another hcexport checkout to time in the same run")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    repos = {"this": REPO, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    times: dict[str, list[float]] = {k: [] for k in repos}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for name, repo in repos.items():
                times[name].append(once(repo, Path(tmp) / f"{name}{i}"))
    for name, ts in times.items():
        print(f"hcexport compile ({name}: {repos[name]}): median {statistics.median(ts):.2f} s over {len(ts)} runs "
              f"(min {min(ts):.2f}, max {max(ts):.2f})")
    if "baseline" in times:
        print(f"ratio this / baseline: {statistics.median(times['this']) / statistics.median(times['baseline']):.2f}")


if __name__ == "__main__":
    main()
