"""What the controller costs a Cortex-M firmware: flash, RAM, peak stack, emulated instructions.

    .venv/bin/python benchmarks/bench_cortex_m.py [--model examples/cartpole_swingup_hc8.pt]

For the built-in tanh (the default) and `--tanh libm`, on Cortex-M4F (qemu mps2-an386) and
Cortex-M0 (qemu microbit), at -Os and -O2 (arm-none-eabi-gcc, newlib), it links two firmwares
with the repository's bare-metal start-up (c_runtime/tests/cortex_m):

* ondevice_main.c, which runs hc_policy_selftest() and has no variables of its own: its
  .data + .bss is what the controller and the C library it pulls in take from RAM, and its
  .text + .rodata the flash (start-up and semihosting included, about 200 B);
* stack_main.c, which paints the stack and reports the peak of hc_policy_act, _explain,
  _selftest and _out_of_range, each called through a function pointer.

Prints one table, and the built-in tanh against the baseline, --tanh libm. (Emulated
instructions per step are measured by tests/test_cortex_m.py and benchmarks/tanh_cortex_m.py.)
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
FIRMWARE = REPO / "c_runtime" / "tests" / "cortex_m"
STARTUP = REPO / "c_runtime" / "firmware" / "startup.c"
CPUS = {
    "cortex-m4f": ("mps2-an386", ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]),
    "cortex-m0": ("microbit", ["-mcpu=cortex-m0", "-mthumb"]),
}


def link(cpu: str, opt: str, art: Path, main: str, elf: Path) -> None:
    cmd = ["arm-none-eabi-gcc", *CPUS[cpu][1], "-std=c99", opt, "-ffp-contract=off", "-ffunction-sections",
           "-fdata-sections", "-nostartfiles", "-T", str(FIRMWARE / "link.ld"), "-Wl,--gc-sections", "-I", str(art),
           str(STARTUP), str(FIRMWARE / main), "-lm", "-lc", "-lgcc", "-o", str(elf)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def sections(elf: Path) -> dict[str, int]:
    out = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], check=True, capture_output=True, text=True).stdout
    sizes = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\.(\w+)\s+(\d+)", out, re.M)}
    return {"flash": sizes.get("text", 0) + sizes.get("ARM", 0), "ram": sizes.get("data", 0) + sizes.get("bss", 0)}


def emulate(cpu: str, elf: Path) -> str:
    """What the firmware printed through semihosting (QEMU writes it on stderr)."""
    cmd = ["qemu-system-arm", "-M", CPUS[cpu][0], "-nodefaults", "-display", "none", "-monitor", "none", "-serial",
           "null", "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120).stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "examples" / "cartpole_swingup_hc8.pt")
    args = ap.parse_args()
    from hcexport.commands.compile import compile_file

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for tanh in ("builtin", "libm"):
            art = work / tanh
            compile_file(args.model, art, tanh=tanh)
            for cpu in CPUS:
                for opt in ("-Os", "-O2"):
                    elf = work / f"{tanh}-{cpu}{opt}.elf"
                    link(cpu, opt, art, "ondevice_main.c", elf)
                    size = sections(elf)
                    ok = "ondevice: 0 failed" in emulate(cpu, elf)
                    stack_elf = work / f"stack-{tanh}-{cpu}{opt}.elf"
                    link(cpu, opt, art, "stack_main.c", stack_elf)
                    m = re.search(r"stack: act (\d+), explain (\d+), selftest (\d+), out_of_range (-?\d+)",
                                  emulate(cpu, stack_elf))
                    assert m, f"no stack line from {stack_elf.name}"
                    rows.append((tanh, cpu, opt, size["flash"], size["ram"], *map(int, m.groups()), ok))
    print(f"{'tanh':8} {'cpu':11} {'opt':4} {'flash B':>8} {'RAM B':>6} {'stack: act':>11} {'explain':>8} "
          f"{'selftest':>9} {'out_of_range':>13}  self-test")
    for tanh, cpu, opt, flash, ram, act, explain, selftest, oor, ok in rows:
        print(f"{tanh:8} {cpu:11} {opt:4} {flash:>8,} {ram:>6,} {act:>11,} {explain:>8,} {selftest:>9,} {oor:>13,}  "
              f"{'pass' if ok else 'FAIL'}")
    base = {(r[1], r[2]): r for r in rows if r[0] == "libm"}
    for r in rows:
        if r[0] == "builtin":
            b = base[(r[1], r[2])]
            print(f"builtin vs libm, {r[1]} {r[2]}: flash {r[3] - b[3]:+,} B, RAM {r[4] - b[4]:+,} B, "
                  f"act stack {r[5] - b[5]:+,} B")


if __name__ == "__main__":
    main()
