"""What the controller costs a Cortex-M firmware: flash, RAM, peak stack, emulated instructions.

    .venv/bin/python benchmarks/bench_cortex_m.py [--model examples/cartpole_swingup_hc8.pt]

For the built-in tanh (the default) and `--tanh libm`, on Cortex-M4F (qemu mps2-an386) and
Cortex-M0 (qemu microbit), at -Os and -O2 (arm-none-eabi-gcc, newlib), everything built and run
as the product builds and runs firmware (hcexport.targets.firmware: the board's flags, the
strict warnings, c_runtime/firmware/startup.c, the board's memory map, qemu with a time limit):

* ondevice_main.c (c_runtime/tests/cortex_m), which runs hc_policy_selftest() and has no
  variables of its own: its .data + .bss is what the controller and the C library it pulls in
  take from RAM, and its .text + .rodata the flash (start-up and semihosting included, about
  200 B);
* stack_main.c, which paints the stack (hc_measure.c's hc_stack_peak) and reports the peak of
  hc_policy_act, _explain, _selftest and _out_of_range, each called through a function pointer;
* the firmware project of `hcexport firmware ART --board B --opt O --run` (newlib-nano): the
  controller's flash and RAM (the firmware less its baseline, the same main.c without the
  controller) and the emulated instructions (QEMU -icount, not cycles) of each step over the
  1,000 observations drawn inside the training ranges.

Prints two tables, and the built-in tanh against the baseline, --tanh libm.

    .venv/bin/python benchmarks/bench_cortex_m.py --contraction --base REV

--contraction: what the contraction-proofing costs a Cortex-M4F (issue 25): emulated instructions
(QEMU -icount shift=0, counted by SysTick, not cycles) per hc_policy_act over the ~200 vectors of
tests/cortex_m_vectors.py (those test_cortex_m pins), base (the header REV's checkout generates)
against new (this checkout's), at -O2, -Os and -O0 (CMake's default), and for each with the product's flags (-std=c99
-ffp-contract=off, targets.firmware.build) and with gcc's defaults as a CMake project gets them
(-std=gnu17 -ffp-contract=fast, given after); and how many of the vectors each build computes
bit for bit as the host build of the same header.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
FIRMWARE = REPO / "c_runtime" / "tests" / "cortex_m"
PRODUCT_FIRMWARE = REPO / "c_runtime" / "firmware"
BOARDS = {"cortex-m4f": "mps2-an386", "cortex-m0": "microbit"}


CONTRACTION_OPTS = ("-O2", "-Os", "-O0")  # -O0: a CMake project's empty build type
CONTRACTION_FLAGS = {"product's -std=c99 -ffp-contract=off": (), "gcc's defaults (gnu17, contract=fast)":
                     ("-std=gnu17", "-ffp-contract=fast")}


def contraction(args) -> None:
    import subprocess

    sys.path.insert(0, str(REPO / "tests"))
    import cortex_m_vectors as cv

    from hcexport.commands.compile import compile_file
    from hcexport.targets.firmware import build
    from hcexport.targets.firmware.boards import board

    b = board("mps2-an386")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        base = work / "base-checkout"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), args.base], check=True,
                       capture_output=True)
        try:
            code = ("import sys; sys.path.insert(0, sys.argv[1]); from pathlib import Path;"
                    "from hcexport.formats import checkpoint; from hcexport.targets.c import generate as g;"
                    "import hcexport; assert hcexport.__file__.startswith(sys.argv[1]), hcexport.__file__;"
                    "g.write_c(checkpoint.to_policy(checkpoint.load(Path(sys.argv[2]))), Path(sys.argv[3]))")
            (work / "base").mkdir()
            subprocess.run([sys.executable, "-c", code, str(base), str(args.model), str(work / "base")], check=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], check=False,
                           capture_output=True)
        compile_file(args.model, work / "new")
        (work / "vec").mkdir()
        n = cv.write_vectors(work / "new", cv.default_observations(args.model), work / "vec" / "vectors.h")
        rows = {}
        for kind in ("base", "new"):
            for opt in CONTRACTION_OPTS:
                for fl, extra in CONTRACTION_FLAGS.items():
                    elf = build.build_elf(b, [FIRMWARE / "selftest_main.c", PRODUCT_FIRMWARE / "hc_measure.c"],
                                          [work / kind, work / "vec", PRODUCT_FIRMWARE],
                                          work / f"{kind}{opt}{len(extra)}.elf", opt,
                                          (*b.timer_defines, "-DHC_SELFTEST_SYSTICK", *extra))
                    out = build.run_qemu(b, elf, 120, icount=True)[1]
                    t = re.search(r"selftest: (\d+) calls took (\d+) systick ticks", out)
                    s = re.search(r"selftest: \d+ passed, \d+ failed, (\d+) bit-exact", out)
                    assert t and s, out[-2000:]
                    rows[(kind, opt, fl)] = (int(t.group(2)) * b.insns_per_tick / int(t.group(1)), int(s.group(1)))
    print(f"Cortex-M4F (qemu mps2-an386, -icount), base {args.base}: emulated instructions per hc_policy_act over "
          f"{n} vectors, and how many of them give the host build's bits")
    print(f"{'opt':4} {'flags':40} {'base':>10} {'new':>10} {'new/base':>9}  bit-exact base, new")
    for opt in CONTRACTION_OPTS:
        for fl in CONTRACTION_FLAGS:
            (bi, be), (ni, ne) = rows[("base", opt, fl)], rows[("new", opt, fl)]
            print(f"{opt:4} {fl:40} {bi:>10,.1f} {ni:>10,.1f} {ni / bi:>8.4f}x  {be}/{n}, {ne}/{n}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "examples" / "cartpole_swingup_hc8.pt")
    ap.add_argument("--contraction", action="store_true", help="the barrier's cost on the M4F (see above)")
    ap.add_argument("--base", default="HEAD~1", help="with --contraction: the checkout before the barrier")
    args = ap.parse_args()
    if args.contraction:
        contraction(args)
        return
    from hcexport import trusted
    from hcexport.commands.compile import compile_file
    from hcexport.commands.firmware import run_project
    from hcexport.targets.firmware import build
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.project import Project

    def sections(elf: Path) -> dict[str, int]:
        sizes = {s: n for s, (n, _) in build.section_sizes(elf).items()}
        return {"flash": sizes.get(".text", 0) + sizes.get(".ARM.exidx", 0),
                "ram": sizes.get(".data", 0) + sizes.get(".bss", 0)}

    rows, project_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for tanh in ("builtin", "libm"):
            art = work / tanh
            compile_file(args.model, art, tanh=tanh)
            checked = trusted.open_artifact(art)
            for cpu, name in BOARDS.items():
                b = board(name)
                for opt in ("-Os", "-O2"):
                    elf = build.build_elf(b, [FIRMWARE / "ondevice_main.c"], [art], work / f"{tanh}-{cpu}{opt}.elf",
                                          opt)
                    size = sections(elf)
                    ok = "ondevice: 0 failed" in build.run_qemu(b, elf, 120, icount=False)[1]
                    stack_elf = build.build_elf(b, [FIRMWARE / "stack_main.c", PRODUCT_FIRMWARE / "hc_measure.c"],
                                                [art, PRODUCT_FIRMWARE], work / f"stack-{tanh}-{cpu}{opt}.elf", opt,
                                                b.timer_defines)
                    m = re.search(r"stack: act (\d+), explain (\d+), selftest (\d+), out_of_range (-?\d+)",
                                  build.run_qemu(b, stack_elf, 120, icount=False)[1])
                    assert m, f"no stack line from {stack_elf.name}"
                    rows.append((tanh, cpu, opt, size["flash"], size["ram"], *map(int, m.groups()), ok))
                    folder = work / f"project-{tanh}-{cpu}{opt}"
                    folder.mkdir()
                    for file_name, data in Project(checked.policy, checked.files, "hc_policy", b, opt).files().items():
                        (folder / file_name).write_bytes(data)
                    r = run_project(folder, b, "hc_policy", timeout_s=300)
                    steps = r["steps"]["in_range"]
                    project_rows.append((tanh, cpu, opt, r["flash"]["controller"], r["ram"]["controller"],
                                         r["stack_bytes"], steps["min"], steps["median"], steps["max"], r["pass"]))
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
    print()
    print("hcexport firmware --run (newlib-nano): the controller's flash and RAM (firmware minus baseline), the peak "
          "stack of one step, emulated instructions (QEMU -icount, not cycles) per step over 1,000 in-range "
          "observations")
    print(f"{'tanh':8} {'cpu':11} {'opt':4} {'flash B':>8} {'RAM B':>6} {'stack B':>8} {'min':>9} {'median':>9} "
          f"{'max':>9}  board")
    for tanh, cpu, opt, flash, ram, stack, lo, med, hi, ok in project_rows:
        print(f"{tanh:8} {cpu:11} {opt:4} {flash:>8,} {ram:>6,} {stack:>8,} {lo:>9,} {med:>9,} {hi:>9,}  "
              f"{'pass' if ok else 'FAIL'}")


if __name__ == "__main__":
    main()
