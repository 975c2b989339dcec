"""Build a bare-metal ELF for a board and run it under qemu-system-arm.

    build_elf(board, [main.c], [header dirs], out.elf)  ->  out.elf    (arm-none-eabi-gcc, newlib)
    run_qemu(board, elf, timeout_s)                      ->  (exit status, semihosting text)

The start-up (vector table, reset handler, FPU enable, semihosting write and exit) is
c_runtime/firmware/startup.c; the memory map is templates/firmware/link.ld.j2 rendered for the
board. The firmware talks to the host through semihosting, so no UART model is needed. A run
that does not finish within its limit is killed with its whole process group: no qemu is left
behind.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from pathlib import Path

from hcexport import resources
from hcexport.errors import BadInput, CompileError
from hcexport.targets.c.generate import render_template
from hcexport.targets.firmware.boards import Board

TOOLS = {"arm-none-eabi-gcc": "gcc-arm-none-eabi (and libnewlib-arm-none-eabi)",
         "arm-none-eabi-size": "binutils-arm-none-eabi", "qemu-system-arm": "qemu-system-arm"}
"""Each tool and the Debian package that provides it."""
STRICT_FLAGS = ("-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wdouble-promotion", "-Wshadow",
                "-Wvla", "-Wstrict-prototypes", "-Wmissing-prototypes", "-Wcast-qual")
"""The project's strict warning list (as the host C is built in the tests)."""
BASE_FLAGS = ("-std=c99", "-ffp-contract=off", "-ffunction-sections", "-fdata-sections", "-nostartfiles")
LINK_FLAGS = ("-Wl,--gc-sections",)
LIBS = ("-lm", "-lc", "-lgcc")


def tool(name: str) -> str:
    """The path of ``name``, or a one-line error naming the Debian package to install."""
    path = shutil.which(name)
    if path is None:
        raise BadInput(f"{name} is not installed; install the Debian package {TOOLS[name]} "
                       "(scripts/setup.sh --dev does)")
    return path


def startup_c() -> Path:
    return resources.c_runtime_dir() / "firmware" / "startup.c"


def link_script(board: Board) -> str:
    return render_template("firmware/link.ld.j2", board=board)


def compile_command(board: Board, sources: list[Path], include_dirs: list[Path], out: Path, link_ld: Path,
                    opt: str = "-Os", extra: tuple[str, ...] = ()) -> list[str]:
    return [tool("arm-none-eabi-gcc"), *board.cflags, *BASE_FLAGS, opt, *STRICT_FLAGS, *extra,
            "-T", str(link_ld), *LINK_FLAGS, *(f"-I{d}" for d in include_dirs),
            str(startup_c()), *map(str, sources), *LIBS, "-o", str(out)]


def build_elf(board: Board, sources: list[Path], include_dirs: list[Path], out: Path, opt: str = "-Os",
              extra: tuple[str, ...] = ()) -> Path:
    """Compile and link ``sources`` (with startup.c and the board's memory map) into ``out``."""
    out = Path(out)
    link_ld = out.with_suffix(".ld")
    link_ld.write_text(link_script(board), encoding="ascii")
    proc = subprocess.run(compile_command(board, sources, include_dirs, out, link_ld, opt, extra),
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        first = next((line for line in proc.stderr.splitlines() if "error" in line), proc.stderr.strip()[:300])
        raise CompileError(f"arm-none-eabi-gcc failed for {board.name}: {first}")
    return out


def qemu_command(board: Board, elf: Path, icount: bool = True) -> list[str]:
    """-icount shift=0: one emulated instruction per ns of virtual time, so a timer counts
    instructions (not cycles), deterministically."""
    return [tool("qemu-system-arm"), "-M", board.name, "-nodefaults", "-display", "none", "-monitor", "none",
            "-serial", "null", "-semihosting-config", "enable=on,target=native",
            *(["-icount", "shift=0"] if icount else []), "-kernel", str(elf)]


def run_qemu(board: Board, elf: Path, timeout_s: float = 60.0, icount: bool = True) -> tuple[int, str]:
    """(exit status, what the firmware wrote through semihosting). A run past ``timeout_s`` is
    killed with its process group and reported as one CompileError line."""
    proc = subprocess.Popen(qemu_command(board, elf, icount), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise CompileError(f"{board.name} did not finish within {timeout_s:g} s; qemu was stopped") from None
    return proc.returncode, out + err
