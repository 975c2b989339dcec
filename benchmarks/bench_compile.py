"""Wall time of `hcexport compile` (a fresh process: imports, load, ONNX, C, self-test header).

    .venv/bin/python benchmarks/bench_compile.py [--baseline PATH] [--repeats 7]

Each run is `python -m hcexport compile examples/cartpole_swingup_hc8.pt --target c -o TMP` in a
new process, so the figure includes Python's start-up and every import the command makes. Each
round times, in a fresh interpreter each:

* the compile, for its wall time and CPU time (user + system, from the child's rusage);
* the same compile under ``python -X importtime``, for its import time (the sum of the top-level
  imports' cumulative times, which includes what importtime itself adds);

and it lists the heavy packages the compile imported (torch, onnx, onnxruntime, dm_control,
mujoco, scipy). Python's bytecode cache is on, in a private folder (PYTHONPYCACHEPREFIX, written
by a warm-up run), as for an installed package, whose .pyc files pip writes; ``--no-bytecode``
sets PYTHONDONTWRITEBYTECODE=1 instead, so every hcexport module is compiled from source on each
run. With ``--baseline PATH`` (another checkout of hcexport, say a git worktree of an older
commit) both are timed in the same rounds, interleaved, and the ratio of medians is printed.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "onnx", "onnxruntime", "dm_control", "mujoco", "scipy")


def command(out: Path, importtime: bool = False) -> list[str]:
    return [sys.executable, *(["-X", "importtime"] if importtime else []), "-m", "hcexport", "compile",
            str(REPO / "examples" / "cartpole_swingup_hc8.pt"), "--target", "c", "-o", str(out), "--force"]


def environment(repo: Path, pycache: Path | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["PYTHONPATH"] = str(repo)
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "disable")
    if pycache is None:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    else:
        env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def timed(repo: Path, out: Path, env: dict[str, str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one compile in a fresh interpreter."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(command(out), env=env, cwd=repo, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def imports(repo: Path, out: Path, env: dict[str, str]) -> tuple[float, set[str]]:
    """(seconds of top-level imports, the heavy packages among them) of one compile."""
    r = subprocess.run(command(out, importtime=True), env=env, cwd=repo, check=True, capture_output=True, text=True)
    total, heavy = 0.0, set()
    for line in r.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cumulative, name = line.split("|")
        if not name.startswith("  "):  # a top-level import: its cumulative time holds its children's
            total += int(cumulative) / 1e6
        if name.strip().split(".")[0] in HEAVY:
            heavy.add(name.strip().split(".")[0])
    return total, heavy


def spread(ts: list[float]) -> str:
    return f"median {statistics.median(ts):.3f} s (min {min(ts):.3f}, max {max(ts):.3f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path, help="another hcexport checkout to time in the same run")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--no-bytecode", action="store_true", help="compile hcexport's modules from source on each run")
    args = p.parse_args()
    repos = {"this": REPO, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    walls: dict[str, list[float]] = {k: [] for k in repos}
    cpus: dict[str, list[float]] = {k: [] for k in repos}
    itimes: dict[str, list[float]] = {k: [] for k in repos}
    heavy: dict[str, set[str]] = {k: set() for k in repos}
    with tempfile.TemporaryDirectory() as tmp:
        envs = {name: environment(repo, None if args.no_bytecode else Path(tmp) / f"pycache-{name}")
                for name, repo in repos.items()}
        for name, repo in repos.items():  # warm-up: writes the bytecode cache, fills the page cache
            timed(repo, Path(tmp) / f"{name}-warm", envs[name])
        print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; bytecode cache "
              f"{'off (PYTHONDONTWRITEBYTECODE=1)' if args.no_bytecode else 'on (a private PYTHONPYCACHEPREFIX)'}")
        for i in range(args.repeats):
            for name, repo in repos.items():
                wall, cpu = timed(repo, Path(tmp) / f"{name}{i}", envs[name])
                walls[name].append(wall)
                cpus[name].append(cpu)
                t, h = imports(repo, Path(tmp) / f"{name}{i}i", envs[name])
                itimes[name].append(t)
                heavy[name] |= h
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    for name in repos:
        print(f"hcexport compile ({name}: {repos[name]}), {len(walls[name])} runs, each a fresh interpreter:")
        print(f"  wall {spread(walls[name])}; CPU {spread(cpus[name])}")
        print(f"  imports (python -X importtime, top-level cumulative) {spread(itimes[name])}; heavy packages "
              f"imported: {', '.join(sorted(heavy[name])) or 'none'}")
    if "baseline" in walls:
        print(f"ratio this / baseline (wall, medians): "
              f"{statistics.median(walls['this']) / statistics.median(walls['baseline']):.2f}; "
              f"CPU: {statistics.median(cpus['this']) / statistics.median(cpus['baseline']):.2f}")


if __name__ == "__main__":
    main()
