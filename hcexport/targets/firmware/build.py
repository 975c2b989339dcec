"""Build a bare-metal ELF for a board and run it under QEMU.

    build_elf(board, [main.c], [header dirs], out.elf)  ->  out.elf    (the board's gcc and C library)
    run_qemu(board, elf, timeout_s)                      ->  (exit status, semihosting text)
    make(project dir)                                    ->  a firmware project's ELFs (its Makefile)
    section_sizes(elf), symbol_sizes(elf)                ->  SIZE -A, NM of the board's binutils

Cortex-M: arm-none-eabi-gcc, newlib (newlib-nano in a project), qemu-system-arm. RISC-V:
riscv64-unknown-elf-gcc with picolibc (--specs=picolibc.specs), qemu-system-riscv32. AArch64:
aarch64-linux-gnu-gcc -ffreestanding -nostdlib with libgcc, qemu-system-aarch64 (boards.Toolchain).
The start-up (vector table or trap vector, reset, FPU enable, semihosting write and exit) is
c_runtime/firmware/startup.c (Cortex-M), startup_riscv.c or startup_aarch64.c; the memory map is
the board's templates/firmware/link*.ld.j2. The firmware talks to the host through semihosting on
every board, so no UART model is needed. A run that does not finish within its limit is killed
with its whole process group: no qemu is left behind.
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
         "arm-none-eabi-size": "binutils-arm-none-eabi", "arm-none-eabi-nm": "binutils-arm-none-eabi",
         "qemu-system-arm": "qemu-system-arm", "make": "make",
         "riscv64-unknown-elf-gcc": "gcc-riscv64-unknown-elf (and picolibc-riscv64-unknown-elf)",
         "riscv64-unknown-elf-size": "binutils-riscv64-unknown-elf",
         "riscv64-unknown-elf-nm": "binutils-riscv64-unknown-elf", "qemu-system-riscv32": "qemu-system-misc",
         "aarch64-linux-gnu-gcc": "gcc-aarch64-linux-gnu", "aarch64-linux-gnu-size": "binutils-aarch64-linux-gnu",
         "aarch64-linux-gnu-nm": "binutils-aarch64-linux-gnu", "qemu-system-aarch64": "qemu-system-arm"}
LIBC_PACKAGES = {"picolibc.specs": "picolibc-riscv64-unknown-elf"}
"""Each tool and the Debian package that provides it."""
STRICT_FLAGS = ("-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wdouble-promotion", "-Wshadow",
                "-Wvla", "-Wstrict-prototypes", "-Wmissing-prototypes", "-Wcast-qual")
"""The project's strict warning list (as the host C is built in the tests)."""
C_FLAGS = ("-std=c99", "-ffp-contract=off", "-ffunction-sections", "-fdata-sections")
BASE_FLAGS = (*C_FLAGS, "-nostartfiles")
LINK_FLAGS = ("-Wl,--gc-sections",)
NANO_SPECS = "--specs=nano.specs"
"""newlib-nano: what a Cortex-M firmware project (hcexport firmware) links; build_elf links full newlib."""
LIBS = ("-lm", "-lc", "-lgcc")
"""Cortex-M's libraries (boards.Toolchain.libs: each architecture's)."""


def tool(name: str) -> str:
    """The path of ``name``, or a one-line error naming the Debian package to install."""
    path = shutil.which(name)
    if path is None:
        raise BadInput(f"{name} is not installed; install the Debian package {TOOLS[name]} "
                       "(scripts/setup.sh --dev does)")
    return path


def tools(board: Board, make_too: bool = False) -> None:
    """Every tool a board's --run needs, and its C library, or the one-line error naming the
    first that is missing and its Debian package."""
    t = board.toolchain
    for name in (t.cc, *(["make"] if make_too else []), t.size, t.nm, t.qemu):
        tool(name)
    if t.libc_file is not None:
        try:
            found = subprocess.run([tool(t.cc), f"-print-file-name={t.libc_file}"], capture_output=True, text=True,
                                   timeout=60).stdout.strip()
        except subprocess.TimeoutExpired:
            found = ""
        if not os.path.isabs(found) or not os.path.isfile(found):
            raise BadInput(f"{t.cc} finds no {t.libc_file}; install the Debian package "
                           f"{LIBC_PACKAGES[t.libc_file]} (scripts/setup.sh --dev does)")


def startup_c(board: Board | None = None) -> Path:
    """The board's hand-written start-up (Cortex-M's startup.c without a board)."""
    return resources.c_runtime_dir() / "firmware" / (board.toolchain.startup if board else "startup.c")


def link_script(board: Board) -> str:
    return render_template(board.toolchain.link_template, board=board)


def compile_command(board: Board, sources: list[Path], include_dirs: list[Path], out: Path, link_ld: Path,
                    opt: str = "-Os", extra: tuple[str, ...] = ()) -> list[str]:
    t = board.toolchain
    return [tool(t.cc), *board.cflags, *t.c_flags, *BASE_FLAGS, opt, *STRICT_FLAGS, *extra,
            "-T", str(link_ld), *t.link_flags, *LINK_FLAGS, *(f"-I{d}" for d in include_dirs),
            str(startup_c(board)), *map(str, sources), *t.libs, "-o", str(out)]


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
        raise CompileError(f"{board.toolchain.cc} failed for {board.name}: {first}")
    return out


def qemu_args(board: Board, icount: bool = True) -> list[str]:
    """QEMU's arguments before -kernel. -icount shift=0: one emulated instruction per ns of
    virtual time, so a timer counts instructions (not cycles), deterministically. (The MPS2
    boards' Ethernet model warns that it has no peer; nothing else is connected.)"""
    return ["-M", board.qemu_machine, *board.qemu_extra, "-nodefaults", "-display", "none", "-monitor", "none",
            "-serial", "null", "-semihosting-config", "enable=on,target=native",
            *(["-icount", "shift=0"] if icount else [])]


def qemu_command(board: Board, elf: Path, icount: bool = True) -> list[str]:
    return [tool(board.toolchain.qemu), *qemu_args(board, icount), "-kernel", str(elf)]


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


def make(project: Path, timeout_s: float = 300.0, board: Board | None = None) -> None:
    """Run ``make`` in a firmware project (hcexport firmware): its own Makefile, so what is
    built is what the project's README says. A failure is one CompileError line."""
    for name in ("make", board.toolchain.cc if board else "arm-none-eabi-gcc"):
        tool(name)
    try:
        proc = subprocess.run([tool("make"), "-C", str(project)], capture_output=True, text=True, timeout=timeout_s,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise CompileError(f"make in {project} ran over {timeout_s:g} s") from None
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).splitlines()
        first = next((line for line in lines if "error" in line.lower()), lines[0] if lines else "")
        raise CompileError(f"make failed in {project}: {first.strip()[:300]}")


NON_ALLOC = (".comment", ".ARM.attributes", ".debug", ".stab", ".gnu.attributes", ".riscv.attributes")
"""Sections of an ELF that are not loaded (SIZE -A lists them at address 0)."""


def section_sizes(elf: Path, board: Board | None = None) -> dict[str, tuple[int, int]]:
    """{section: (bytes, address)} of the loaded sections of ``elf`` (the board's SIZE -A;
    arm-none-eabi-size without a board)."""
    size = board.toolchain.size if board else "arm-none-eabi-size"
    out = subprocess.run([tool(size), "-A", str(elf)], capture_output=True, text=True, check=True,
                         timeout=60).stdout
    found = {}
    for line in out.splitlines():
        words = line.split()
        if len(words) == 3 and words[0].startswith(".") and words[1].isdigit() and words[2].isdigit():
            if not words[0].startswith(NON_ALLOC):
                found[words[0]] = (int(words[1]), int(words[2]))
    return found


def symbol_sizes(elf: Path, board: Board | None = None) -> dict[str, int]:
    """{symbol: bytes} of every sized symbol of ``elf`` (the board's NM --size-sort -S;
    arm-none-eabi-nm without a board)."""
    nm = board.toolchain.nm if board else "arm-none-eabi-nm"
    out = subprocess.run([tool(nm), "--size-sort", "-S", str(elf)], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    sizes: dict[str, int] = {}
    for line in out.splitlines():
        words = line.split()
        if len(words) == 4:
            sizes[words[3]] = sizes.get(words[3], 0) + int(words[1], 16)
    return sizes
