"""Error of hc_tanhf (c_runtime/hc_runtime.h) over all 2^32 float32 inputs, and whether other
builds of it give the same bits.

    .venv/bin/python benchmarks/tanh_error.py [--threads 2] [--stride 97] [--no-scan]

1. Builds benchmarks/tanh_error.c with gcc -O2 -ffp-contract=off (the reference build) and
   scans every float32 bit pattern against a correctly rounded tanh (see tanh_error.c for how
   the reference is made correctly rounded): the histogram of the distance in ulps to it, the
   largest error in ulps of the exact tanh, and the NaN / Inf / sign / symmetry /
   monotonicity failures.
2. Builds it again with gcc and clang at -O0, -O2 and -O3, in GNU mode (-std=gnu11, where GCC
   contracts across statements by default), evaluating one form only (-DHC_TANHF_BOTH_FORMS=0,
   the soft-float default), with -ffp-contract=fast -mfma and -march=native when
   /proc/cpuinfo lists fma, and with -Ofast, and compares hc_tanhf's bits with the reference
   build's on every STRIDE-th pattern (44 million for 97). A difference is reported with its
   first input.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SOURCE = REPO / "benchmarks" / "tanh_error.c"
RUNTIME = REPO / "c_runtime"
REFERENCE = ["gcc", "-std=c11", "-O2", "-ffp-contract=off"]
LIBS = ["-lm", "-lpthread"]
CHUNK = 1 << 26  # one partial digest per 2^26 patterns


def has_fma() -> bool:
    try:
        return " fma " in f" {Path('/proc/cpuinfo').read_text()} ".replace("\n", " ")
    except OSError:
        return False


def variants() -> dict[str, list[str]]:
    """name -> compiler command (without the sources) for every build compared to the reference."""
    out: dict[str, list[str]] = {}
    for cc in ("gcc", "clang"):
        if shutil.which(cc) is None:
            continue
        for opt in ("-O0", "-O2", "-O3"):
            out[f"{cc} {opt}"] = [cc, "-std=c11", opt, "-ffp-contract=off"]
        out[f"{cc} -O2 -std=gnu11"] = [cc, "-std=gnu11", "-O2"]
        out[f"{cc} -O2 -DHC_TANHF_BOTH_FORMS=0"] = [cc, "-std=c11", "-O2", "-ffp-contract=off", "-DHC_TANHF_BOTH_FORMS=0"]
        if has_fma():
            out[f"{cc} -O2 -ffp-contract=fast -mfma"] = [cc, "-std=c11", "-O2", "-ffp-contract=fast", "-mfma"]
            out[f"{cc} -O3 -std=gnu11 -march=native"] = [cc, "-std=gnu11", "-O3", "-march=native"]
        out[f"{cc} -Ofast -std=gnu11{' -mfma' if has_fma() else ''}"] = [cc, "-std=gnu11", "-Ofast",
                                                                        *(["-mfma"] if has_fma() else [])]
    return out


def build(cmd: list[str], exe: Path, header_dir: Path = RUNTIME) -> None:
    proc = subprocess.run([*cmd, "-Wall", "-Wextra", "-Werror", "-I", str(header_dir), str(SOURCE), "-o", str(exe),
                           *LIBS], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"build failed: {' '.join(cmd)}\n{proc.stderr}")


def run(exe: Path, *args: str) -> str:
    return subprocess.run([str(exe), *args], capture_output=True, text=True, check=True).stdout


def scan(exe: Path, threads: int) -> dict[str, list[str]]:
    return {line.split()[0]: line.split()[1:] for line in run(exe, "scan", str(threads)).splitlines()}


def digest(exe: Path, stride: int, threads: int) -> list[str]:
    return run(exe, "digest", str(stride), str(threads)).split()[2:]


def first_difference(ref: Path, other: Path, chunk: int, stride: int) -> str:
    """The first pattern of the given digest chunk whose bits differ between the two builds."""
    lo = chunk * CHUNK
    start = str(lo + (-lo) % stride)
    args = ("dump", start, str(lo + CHUNK), str(stride))
    for a, b in zip(run(ref, *args).splitlines(), run(other, *args).splitlines()):
        if a != b:
            u, want = a.split()
            got = b.split()[1]
            return f"first at input 0x{u}: reference bits 0x{want}, this build 0x{got}"
    return "digests differ but no dumped pattern does (a digest collision?)"


def report_scan(s: dict[str, list[str]], seconds: float) -> bool:
    hist = [int(h) for h in s["hist"]]
    total = sum(hist)
    print(f"all 2^32 patterns scanned in {seconds:.1f} s ({total} non-NaN results checked, "
          f"{2**32 - total} NaN inputs)")
    print("distance to the correctly rounded float32 tanh:")
    for d, n in enumerate(hist):
        label = f"{d} ulp" if d < len(hist) - 1 else f">= {d} ulp"
        print(f"  {label:>8s}: {n:>10d}  ({100 * n / total:.6f} %)")
    busy = [int(h) for h in s["busy"]]
    print(f"  of which 2^-12 <= |x| < 9.0109 (where hc_tanhf computes): {sum(busy)}, correctly rounded "
          f"{100 * busy[0] / sum(busy):.4f} %, at 1 ulp {busy[1]}, further {sum(busy[2:])}")
    dist, at, x = s["max_dist"]
    print(f"max distance: {dist} ulp (first at input {at} = {x})")
    err, at, x, got, exact = s["max_err"]
    print(f"max error: {float(err):.4f} ulp of the exact tanh, at input {at} = {x} "
          f"(hc_tanhf {got}, tanh {exact})")
    print(f"midpoint cases decided with tanhl: {s['near_midpoint'][0]}, unresolved: {s['unresolved'][0]}")
    fails = {k: int(s[k][0]) for k in ("nan_fail", "inf_fail", "sign_fail", "symmetry_fail", "monotonic_fail")}
    print("failures: " + ", ".join(f"{k.removesuffix('_fail')} {v}" for k, v in fails.items()))
    return not any(fails.values()) and int(s["unresolved"][0]) == 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--stride", type=int, default=97, help="compare builds on every STRIDE-th pattern")
    p.add_argument("--no-scan", action="store_true", help="only compare the builds")
    args = p.parse_args()
    ok = True
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        ref = Path(tmp) / "reference"
        build(REFERENCE, ref)
        print(f"reference build: {' '.join(REFERENCE)} {' '.join(LIBS)}")
        if not args.no_scan:
            t0 = time.perf_counter()
            s = scan(ref, args.threads)
            ok = report_scan(s, time.perf_counter() - t0) and ok
        t0 = time.perf_counter()
        want = digest(ref, args.stride, args.threads)
        print(f"builds compared with the reference on every {args.stride}th pattern "
              f"({(2**32 - 1) // args.stride + 1} inputs):")
        for name, cmd in variants().items():
            exe = Path(tmp) / name.replace(" ", "_")
            build(cmd, exe)
            got = digest(exe, args.stride, args.threads)
            bad = [c for c, (a, b) in enumerate(zip(want, got)) if a != b]
            if bad:
                ok = False
                print(f"  {name:36s} DIFFERENT BITS in {len(bad)} of {len(want)} chunks; "
                      f"{first_difference(ref, exe, bad[0], args.stride)}")
            else:
                print(f"  {name:36s} identical")
        print(f"(build comparison took {time.perf_counter() - t0:.1f} s)")
    if not has_fma():
        print("this CPU has no fma: the -ffp-contract=fast -mfma builds were not run")
    print(f"total wall time {time.perf_counter() - start:.1f} s; {'all checks passed' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
