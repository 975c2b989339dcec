"""Instructions per call of hc_tanhf and of newlib's tanhf on emulated Cortex-M0 and Cortex-M4F,
over a range of inputs: does the count depend on the input?

    .venv/bin/python benchmarks/tanh_cortex_m.py [--repeat 256]

Builds c_runtime/tests/cortex_m/tanh_main.c with -DHC_TANH_COUNT (arm-none-eabi-gcc -O2
-ffp-contract=off, newlib's libm) and runs it under qemu-system-arm -icount shift=0, where the
virtual clock advances 1 ns per instruction, so SysTick ticks count instructions: the firmware
times REPEAT calls of each function per input, and a block of 65,536 nops gives the
instructions per tick. Reported per call: (ticks(f) - ticks(empty function)) * instructions
per tick / REPEAT. Each function is called through a noinline wrapper (libm's through one more
call, tanhf itself), so the figures include a call and return.
"""

from __future__ import annotations

import argparse
import math
import re
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FIRMWARE = REPO / "c_runtime" / "tests" / "cortex_m"
STARTUP = REPO / "c_runtime" / "firmware" / "startup.c"
sys.path.insert(0, str(REPO))

from hcexport.targets.firmware.boards import board  # noqa: E402  (after the path)
from hcexport.targets.firmware.build import link_script  # noqa: E402

# cpu -> (QEMU machine, compiler flags), as tests/test_cortex_m.py builds them.
TARGETS = {
    "cortex-m0": ("microbit", ["-mcpu=cortex-m0", "-mthumb"]),
    "cortex-m4f": ("mps2-an386", ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]),
}
COUNT = re.compile(r"count ([0-9a-f]{8}) (\d+) (\d+) (\d+)")
CALIBRATION = re.compile(r"calibration: 65536 nops (\d+) ticks")


def bits(x: float) -> int:
    return struct.unpack("<I", struct.pack("<f", x))[0]


def inputs() -> list[int]:
    """+-0, a subnormal, 2^-12 and its neighbours, 64 log-spaced magnitudes from 2^-14 to 16 (so
    each of hc_tanhf's ranges and libm's), the 0.3 split, the saturation threshold 9.0109..., big
    values, +-Inf and a NaN; a few negatives."""
    xs = [0.0, -0.0, 1e-40, 2.0**-12, math.nextafter(2.0**-12, 0), 0.3, 0.29999998, 9.010913848876953,
          9.0109129, 20.0, 100.0, 1e30, math.inf, -math.inf, -0.5, -3.0]
    xs += [2.0 ** (-14 + 18 * i / 63) for i in range(64)]
    return [bits(x) for x in xs] + [0x7FC00000]


def write_vectors(folder: Path, patterns: list[int]) -> None:
    body = ", ".join(f"0x{p:08x}u" for p in patterns)
    (folder / "tanh_vectors.h").write_text(
        f"#define HC_TANH_N {len(patterns)}\n"
        f"static const uint32_t hc_tanh_in[HC_TANH_N] = {{{body}}};\n"
        f"static const uint32_t hc_tanh_want[HC_TANH_N] = {{{', '.join('0u' for _ in patterns)}}};\n")


def measure(cpu: str, folder: Path, repeat: int) -> tuple[float, dict[int, tuple[float, float]]]:
    """(instructions per tick, {input: (hc_tanhf, tanhf) instructions per call})."""
    machine, flags = TARGETS[cpu]
    elf = folder / f"count-{cpu}.elf"
    link_ld = folder / f"count-{cpu}.ld"  # the product's memory map for the board
    link_ld.write_text(link_script(board(machine)), encoding="ascii")
    subprocess.run(["arm-none-eabi-gcc", *flags, "-std=c99", "-O2", "-ffp-contract=off", "-DHC_TANH_COUNT",
                    f"-DHC_TANH_REPEAT={repeat}", "-ffunction-sections", "-fdata-sections", "-nostartfiles", "-T",
                    str(link_ld), "-Wl,--gc-sections", "-I", str(REPO / "c_runtime"), "-I", str(folder),
                    str(STARTUP), str(FIRMWARE / "tanh_main.c"), "-lm", "-lc", "-lgcc", "-o", str(elf)],
                   check=True)
    proc = subprocess.run(["qemu-system-arm", "-M", machine, "-nodefaults", "-display", "none", "-monitor", "none",
                           "-serial", "null", "-semihosting-config", "enable=on,target=native", "-icount", "shift=0",
                           "-kernel", str(elf)], capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    cal = CALIBRATION.search(out)
    if proc.returncode != 0 or not cal:
        raise SystemExit(f"{cpu}: the firmware failed (exit {proc.returncode}):\n{out[-3000:]}")
    per_tick = 65536 / int(cal.group(1))
    counts = {}
    for m in COUNT.finditer(out):
        builtin, libm, empty = (int(g) for g in m.groups()[1:])
        counts[int(m.group(1), 16)] = ((builtin - empty) * per_tick / repeat, (libm - empty) * per_tick / repeat)
    return per_tick, counts


def describe(pattern: int) -> str:
    return f"{struct.unpack('<f', struct.pack('<I', pattern))[0]:.9g}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=256, help="calls timed per input and function")
    p.add_argument("--table", action="store_true", help="also print the count of every input")
    args = p.parse_args()
    patterns = inputs()
    with tempfile.TemporaryDirectory() as tmp:
        write_vectors(Path(tmp), patterns)
        for cpu in TARGETS:
            per_tick, counts = measure(cpu, Path(tmp), args.repeat)
            print(f"{cpu} ({TARGETS[cpu][0]}, -icount shift=0: {per_tick:.2f} instructions per SysTick tick), "
                  f"{len(counts)} inputs, instructions per call:")
            for i, name in enumerate(("hc_tanhf", "newlib tanhf")):
                values = {u: c[i] for u, c in counts.items()}
                lo, hi = min(values, key=values.get), max(values, key=values.get)
                finite = [v for u, v in values.items() if 0x39800000 <= u & 0x7FFFFFFF < 0x41102CB4]
                print(f"  {name:13s} min {values[lo]:7.1f} (x = {describe(lo)}), max {values[hi]:7.1f} "
                      f"(x = {describe(hi)}); over 2^-12 <= |x| < 9.0109: {min(finite):.1f} .. {max(finite):.1f}")
            if args.table:
                for u in sorted(counts, key=lambda u: (u >> 31, u & 0x7FFFFFFF)):
                    print(f"    x = {describe(u):>16s}  hc_tanhf {counts[u][0]:7.1f}  tanhf {counts[u][1]:7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
