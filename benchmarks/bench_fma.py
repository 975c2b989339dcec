"""compile --fma against the default header, per target (issue 28): the bundled cartpole's step.

    .venv/bin/python benchmarks/bench_fma.py [--rounds 9] [--no-boards]

Host (x86-64): ns per hc_policy_act, the C loop of benchmarks/bench_kernels.py (best of 20 passes
over 2,000 observations), each build of the default header and of the --fma header timed once
a round, interleaved, medians over the rounds (min-max) and the median of the per-round ratios
fma/default (< 1: the fused header is faster). Builds: gcc -O2 (no -mfma: fmaf is glibc's, a
call), gcc -O2 -mfma, gcc -O3 -march=native, clang -O2 -mfma (all -std=c99 -ffp-contract=off).

Boards: `hcexport firmware ARTIFACT --board B --run` of both artifacts on every emulated board
with a hardware FMA (Cortex-M4F mps2-an386, M7 mps2-an500, rv32imafc riscv32-virt, AArch64
aarch64-virt) at -O2 and -Os: the median emulated instructions per step over 1,000 observations
in the training ranges (QEMU -icount, or the core's instret / cycle counter as the report
labels it), and whether the board's self-test passed (the fused bits there).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))

import bench_kernels as bk  # noqa: E402

HOST = {
    "gcc -O2 (fmaf: libm call)": ["gcc", "-std=c99", "-O2", "-ffp-contract=off"],
    "gcc -O2 -mfma": ["gcc", "-std=c99", "-O2", "-ffp-contract=off", "-mfma"],
    "gcc -O3 -march=native": ["gcc", "-std=c99", "-O3", "-march=native", "-ffp-contract=off"],
    "clang -O2 -mfma": ["clang", "-std=c99", "-O2", "-ffp-contract=off", "-mfma"],
}
BOARDS = ["mps2-an386", "mps2-an500", "riscv32-virt", "aarch64-virt"]


def host(work: Path, arts: dict[str, Path], rounds: int) -> None:
    obs = (np.random.default_rng(0).standard_normal((2000, 5)) * 0.7).astype(np.float32)
    obs_file = work / "obs.bin"
    obs_file.write_bytes(obs.tobytes())
    exes = {(b, kind): bk.build_as_user(arts[kind], cmd, work / f"t-{kind}-{i}")
            for i, (b, cmd) in enumerate(HOST.items()) for kind in arts}
    times: dict = {k: [] for k in exes}
    for _ in range(rounds):
        for key, exe in exes.items():
            times[key].append(bk.run(exe, obs_file, len(obs)))
    cc = {c: subprocess.run([c, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
          for c in ("gcc", "clang")}
    print(f"host: {cc['gcc']}; {cc['clang']}; {rounds} interleaved rounds; cartpole, ns per hc_policy_act, "
          "median (min-max)")
    print(f"{'build':30s} {'default':>22s} {'--fma':>22s} {'fma/default':>20s}")
    for b in HOST:
        d, f = times[(b, "default")], times[(b, "fma")]
        r = [y / x for x, y in zip(d, f)]
        print(f"{b:30s} {bk.spread(d):>22s} {bk.spread(f):>22s} {statistics.median(r):9.3f}x "
              f"({min(r):.2f}-{max(r):.2f})")


def boards(work: Path, arts: dict[str, Path]) -> None:
    print("boards: hcexport firmware --run, median emulated instructions per step (1,000 obs. in range)")
    print(f"{'board':14s} {'opt':4s} {'default':>9s} {'--fma':>9s} {'fma/default':>12s}  self-test (default, fma)")
    for board in BOARDS:
        for opt in ("-O2", "-Os"):
            got = {}
            for kind, art in arts.items():
                out, js = work / f"fw-{board}{opt}-{kind}", work / f"fw-{board}{opt}-{kind}.json"
                subprocess.run([sys.executable, "-m", "hcexport", "firmware", str(art), "--board", board, "-o",
                                str(out), "--opt", opt, "--run", "--json", str(js)], check=True,
                               capture_output=True, text=True)
                got[kind] = json.loads(js.read_text())
            d, f = (got[k]["steps"]["in_range"]["median"] for k in ("default", "fma"))
            st = ", ".join("pass" if got[k]["selftest"]["failed"] == 0 else "FAIL" for k in ("default", "fma"))
            print(f"{board:14s} {opt:4s} {d:9,d} {f:9,d} {f / d:11.3f}x  {st}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--no-boards", action="store_true")
    args = ap.parse_args()
    from hcexport.commands.compile import compile_file

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        ckpt = REPO / "examples" / "cartpole_swingup_hc8.pt"
        arts = {"default": work / "default", "fma": work / "fma"}
        compile_file(ckpt, arts["default"])
        compile_file(ckpt, arts["fma"], fma=True)
        host(work, arts, args.rounds)
        if not args.no_boards:
            boards(work, arts)


if __name__ == "__main__":
    main()
