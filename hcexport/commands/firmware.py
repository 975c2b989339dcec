"""`hcexport firmware`: an artifact in, a make project for an emulated board (Cortex-M, RISC-V or
AArch64) out, and (--run) what the controller costs on that board.

    ARTIFACT --trusted.open_artifact--> the checked C --Project.files--> DIR/ (atomically)
                                                      --run_project--> make, the board's size and nm,
                                                                       its qemu-system-* -icount shift=0
                                                      --> one table, --json, DIR/README.md's figures

A tampered artifact is refused (every file regenerated and compared) before anything is
written or built. With --run the project is built and run in its staging folder, so a board
that fails to build or does not answer within the limit leaves no DIR; a board that runs but
fails its self-test or CRC check leaves DIR (with its figures) and exits 1.

Instructions are emulated instructions (QEMU -icount shift=0: one instruction per ns of virtual
time, read with a timer whose clock is known), not cycles.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hcexport import trusted
from hcexport.errors import BadInput, CompileError
from hcexport.formats.fsutil import atomic_dir, atomic_write_bytes
from hcexport.targets.firmware import build, project
from hcexport.targets.firmware.boards import Board, board

CONTROLLER_METHOD = ("firmware.elf minus baseline.elf: the same main.c built with -DHC_FIRMWARE_BASELINE, the "
                     "controller and its self-test replaced by stubs (so it counts what they pull in from libgcc "
                     "and libm too)")
STACK_METHOD = ("stack painting: 4,096 B below the stack pointer filled with a pattern, one NAME_act step called "
                "through a volatile pointer, the deepest overwritten word found")


@dataclass(frozen=True)
class FirmwareOptions:
    artifact: Path
    board: str
    output: Path
    opt: str = "-Os"
    run: bool = False
    json: Path | None = None
    force: bool = False
    timeout_s: float = 120.0
    """How long the board may run under qemu before it is stopped."""
    command: str = ""
    """The command line, for the project's README."""


def check_options(opts: FirmwareOptions) -> Board:
    """Every refusal that needs no artifact: before anything is read, written or built."""
    b = board(opts.board)
    project.check_opt(opts.opt)
    if not (isinstance(opts.timeout_s, (int, float)) and math.isfinite(opts.timeout_s) and opts.timeout_s > 0):
        raise BadInput(f"--timeout is {opts.timeout_s!r}; expected a finite number of seconds > 0")
    if opts.json is not None:
        if not opts.run:
            raise BadInput("--json needs --run: the figures are measured on the board")
        j = Path(opts.json)
        if j.is_dir():
            raise BadInput(f"--json {str(j)!r} is a folder; expected a file name")
        if not (j.parent if str(j.parent) else Path(".")).is_dir():
            raise BadInput(f"--json: output folder {str(j.parent)!r} does not exist")
    a, o = Path(opts.artifact).resolve(), Path(opts.output).resolve()
    if a == o or a in o.parents or o in a.parents:
        raise BadInput(f"output {str(opts.output)!r} and artifact {str(opts.artifact)!r} overlap; "
                       "write the project elsewhere")
    if opts.run:
        build.tools(b, make_too=True)
    return b


def _first_line(cmd: list[str]) -> str:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.splitlines()[0].strip() if out.strip() else "unknown"


def _regions(b: Board, sections: dict[str, tuple[int, int]]) -> dict[str, dict[str, int]]:
    """Flash: what is loaded from it (code, constants, .data's initial values); RAM: what lives
    there (.data, .bss). The stack is measured apart."""
    flash = {s: n for s, (n, addr) in sections.items() if addr < b.RAM_ORIGIN or s == ".data"}
    ram = {s: n for s, (n, addr) in sections.items() if addr >= b.RAM_ORIGIN}
    return {"flash": flash, "ram": ram}


def run_project(folder: Path, b: Board, name: str, timeout_s: float = 120.0, int8: bool = False) -> dict:
    """Build a project folder with its Makefile, measure its ELFs and run it on the emulated
    board. Returns the report; raises CompileError (one line) when it does not build, does not
    answer within ``timeout_s`` or prints no result. ``int8``: a --precision int8 header (its
    self-test pins the integer bits; it passes, as float32, on the self-test and the CRC)."""
    folder = Path(folder)
    build.make(folder, board=b)
    elf, base = folder / project.ELF, folder / project.BASELINE_ELF
    full, baseline = _regions(b, build.section_sizes(elf, b)), _regions(b, build.section_sizes(base, b))
    symbols = build.symbol_sizes(elf, b)
    vectors = f"{name}_firmware_obs"
    rc, text = build.run_qemu(b, elf, timeout_s)
    figures = project.parse_output(text)
    if "pass" not in figures:
        fault = " after an unexpected exception (FAULT)" if "FAULT" in text else ""
        raise CompileError(f"the firmware on {b.name} printed no result{fault} (qemu exit status {rc})")
    memory = {}
    for region in ("flash", "ram"):
        total, base_total = sum(full[region].values()), sum(baseline[region].values())
        memory[region] = {"sections": full[region], "total": total, "baseline": base_total,
                          "controller": total - base_total}
    memory["flash"]["controller_symbols"] = sum(n for s, n in symbols.items() if s.startswith(name + "_")
                                                and s != vectors)
    memory["flash"]["selftest_symbols"] = sum(n for s, n in symbols.items() if s.startswith(name + "_selftest"))
    selftest, crc = figures.get("selftest"), figures.get("crc32")
    passed = bool(figures["pass"] and rc == 0 and selftest and selftest["failed"] == 0 and crc and crc["match"])
    timer = figures.get("timer", {})
    return {
        "board": b.name, "core": b.core, "project": str(folder), "name": name, "unit": project.UNIT,
        **({"precision": "int8"} if int8 else {}),
        "selftest": selftest, "crc32": crc, **memory, "controller_method": CONTROLLER_METHOD,
        "stack_bytes": figures.get("stack_bytes"), "stack_method": STACK_METHOD.replace("NAME", name),
        "timer": {**timer, "resolution_insns": timer.get("insns_per_tick")},
        "steps": figures.get("steps", {}), "qemu_exit_status": rc, "pass": passed,
        "compiler": b.toolchain.cc, "libc": b.toolchain.libc, "qemu_machine": b.qemu_machine,
        "toolchain": _first_line([build.tool(b.toolchain.cc), "--version"]),
        "qemu": _first_line([build.tool(b.toolchain.qemu), "--version"]),
    }


def _n(v: int | None) -> str:
    return "?" if v is None else f"{v:,}"


def _steps(s: dict | None) -> str:
    return "not measured" if not s else \
        f"min {_n(s['min'])}, median {_n(s['median'])}, max {_n(s['max'])} emulated instructions"


def figure_rows(report: dict) -> list[tuple[str, str]]:
    """(what, figure) rows: the printed table and the project README's."""
    st, crc, f, r = report["selftest"], report["crc32"], report["flash"], report["ram"]
    steps, timer = report["steps"], report["timer"]
    sections = ", ".join(f"{s} {_n(n)}" for s, n in f["sections"].items())
    ram_sections = ", ".join(f"{s} {_n(n)}" for s, n in r["sections"].items()) or "none"
    vec = next((k for k in steps if k not in project.STEPS_NOT_VECTORS), "in_range")
    vec_what = "in range" if vec == "in_range" else "random, no ranges"
    overhead = steps.get("overhead", {})
    instructions = ("instructions", (f"QEMU -icount shift=0, not cycles: {timer['name']} at {_n(timer['hz'])} Hz, "
                                     f"{timer['insns_per_tick']:g} per tick (the resolution); timer reads and call "
                                     f"{_n(overhead.get('min'))} to {_n(overhead.get('max'))}, included")
                    if timer else "?")
    return [
        ("self-test", f"{st['failed']} of {st['vectors']} vectors failed"
         + (f", first {st['first_failure']}" if st["failed"] else "") + (": pass" if st["failed"] == 0 else ": FAIL")),
        ("tables CRC-32", f"{crc['computed']}, expected {crc['expected']}: {'pass' if crc['match'] else 'FAIL'}"),
        ("flash", f"{_n(f['total'])} B ({sections}); the controller's {_n(f['controller'])} B "
                  f"(firmware minus baseline), {_n(f['selftest_symbols'])} B of it the self-test"),
        ("RAM", f"{_n(r['total'])} B ({ram_sections}); the controller's {_n(r['controller'])} B"),
        ("stack, one step", f"{_n(report['stack_bytes'])} B (stack painting)"),
        (f"step, {st['vectors']} self-test vectors", _steps(steps.get("selftest"))),
        (f"step, {_n(steps.get(vec, {}).get('n'))} obs. {vec_what}", _steps(steps.get(vec))),
        *([(f"step, act_q (integers), {_n(steps.get(vec, {}).get('n'))} obs. {vec_what}", _steps(steps.get("act_q")))]
          if report.get("precision") == "int8" else []),
        instructions,
    ]


def failure(report: dict) -> str | None:
    """One line saying what failed on the board, or None."""
    if report["pass"]:
        return None
    st, crc = report["selftest"], report["crc32"]
    parts = []
    if st and st["failed"]:
        parts.append(f"the self-test failed ({st['failed']} of {st['vectors']} vectors, first {st['first_failure']})")
    if crc and not crc["match"]:
        parts.append(f"the tables' CRC-32 is {crc['computed']}, the header expects {crc['expected']}")
    if not parts:
        parts.append(f"the firmware exited with status {report['qemu_exit_status']}")
    return f"on {report['board']}: " + "; ".join(parts)


def write_project(opts: FirmwareOptions) -> tuple[Path, dict | None]:
    """Check, render and write the project (and, with ``run``, build, run and measure it in its
    staging folder). Returns (DIR, report or None)."""
    b = check_options(opts)
    art = trusted.open_artifact(opts.artifact)
    if art.c_name is None:
        raise BadInput(f"artifact {opts.artifact} holds no C; compile it with --target c")
    int8 = art.quant is not None
    proj = project.Project(art.policy, art.files, art.c_name, b, opts.opt, opts.command, int8=int8)
    files = proj.files()
    out = Path(opts.output)
    report = None
    with atomic_dir(out, force=opts.force) as stage:
        for file_name, data in files.items():
            with open(stage / file_name, "xb") as f:
                f.write(data)
        if opts.run:
            report = run_project(stage, b, art.c_name, opts.timeout_s, int8=int8)
            report.update({"project": str(out), "artifact": str(opts.artifact), "opt": opts.opt,
                           "command": opts.command})
            readme = proj.files(figure_rows(report), report["toolchain"], report["qemu"])["README.md"]
            (stage / "README.md").write_bytes(readme)
            (stage / proj.device_header).write_bytes(proj.device_text(report).encode("ascii"))
    return out, report


def show(report: dict, json_path: Path | None = None, say: Callable[[str], None] = print) -> int:
    """Print the table (and write ``json_path``); 0 when the board passed, else 1 with one line
    on stderr saying what failed."""
    say(f"hcexport firmware: {report['name']} on {report['board']} ({report['core']}), "
        f"{report.get('compiler', 'arm-none-eabi-gcc')} {report.get('opt', '')}, {report.get('libc', 'newlib-nano')} "
        f"-> {report['project']}/")
    rows = figure_rows(report)
    width = max(len(what) for what, _ in rows)
    for what, figure in rows:
        say(f"  {what:<{width}}  {figure}")
    if json_path is not None:
        atomic_write_bytes(Path(json_path), (json.dumps(report, indent=2) + "\n").encode())
    problem = failure(report)
    if problem:
        print(f"hcexport firmware: FAIL {problem}", file=sys.stderr)
        return 1
    return 0


def run(opts: FirmwareOptions, say: Callable[[str], None] = print) -> int:
    """The command: 0 when the project was written (and, with --run, passed on the board)."""
    out, report = write_project(opts)
    if report is None:
        b = board(opts.board)
        say(f"wrote {out}/ for {b.name} ({b.core}): build it with `make -C {out}`, run it with `make -C {out} run` "
            f"({b.toolchain.qemu}); or pass --run")
        return 0
    return show(report, opts.json, say)
