"""The emulated boards hcexport builds firmware for, and the toolchain of each architecture.

Cortex-M (qemu-system-arm, arm-none-eabi-gcc and newlib): code and constant tables from address
0 and RAM at 0x20000000, the sizes the board's own (MPS2 FPGA images: 4 MiB of SSRAM at each;
BBC micro:bit, nRF51822: 256 KiB of flash and 16 KiB of RAM).

RISC-V (qemu-system-riscv32, riscv64-unknown-elf-gcc and picolibc, whose multilibs
rv32imac/ilp32 and rv32imafc/ilp32f Debian ships): ``sifive-e`` is QEMU's sifive_e (SiFive E31,
rv32imac, no FPU, HiFive1-class): XIP flash from 0x20400000, where its mask ROM jumps, and 16 KiB
of DTIM RAM at 0x80000000. ``riscv32-virt`` is QEMU's virt with ``-cpu rv32,d=off``
(rv32imafc): DRAM from 0x80000000 (``-bios none``: no OpenSBI, the reset vector jumps there),
whose first 4 MiB the link script calls flash (code, tables, .data's initial values) and the
next 4 MiB RAM, so flash and RAM are counted as on an MCU.

AArch64 (qemu-system-aarch64, aarch64-linux-gnu-gcc -ffreestanding -nostdlib with libgcc):
``aarch64-virt`` is QEMU's virt with ``-cpu cortex-a53`` at EL1, bare metal, the MMU off (so
``-mstrict-align``: every access is to Device memory); DRAM from 0x40000000, 4 MiB called flash
and 4 MiB RAM, as on riscv32-virt.

``cflags`` select the core and its floating point; ``Toolchain`` names the tools, the C library
and the hand-written start-up of each architecture.
"""

from __future__ import annotations

from dataclasses import dataclass

from hcexport.errors import BadInput


@dataclass(frozen=True)
class Toolchain:
    """What builds, measures and runs firmware for one architecture."""

    arch: str
    """"cortex-m", "riscv32" or "aarch64"."""
    cc: str
    size: str
    nm: str
    qemu: str
    libc: str
    """What the firmware links for its C library, in the reports' words."""
    c_flags: tuple[str, ...]
    """Compiler flags every build of the architecture takes (besides build.C_FLAGS)."""
    link_flags: tuple[str, ...]
    """Link flags of ``build_elf`` (the tests' and PIL's firmware)."""
    project_link_flags: tuple[str, ...]
    """Link flags of a firmware project's Makefile (newlib-nano on Cortex-M)."""
    libs: tuple[str, ...]
    startup: str
    """The start-up file in c_runtime/firmware/."""
    link_template: str
    """The memory map's template in templates/firmware/."""
    libc_file: str | None = None
    """A file the compiler must find for ``libc`` (gcc -print-file-name), or None."""


CORTEX_M = Toolchain("cortex-m", "arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm", "qemu-system-arm",
                     "newlib-nano", (), (), ("--specs=nano.specs",), ("-lm", "-lc", "-lgcc"), "startup.c",
                     "firmware/link.ld.j2")
RISCV32 = Toolchain("riscv32", "riscv64-unknown-elf-gcc", "riscv64-unknown-elf-size", "riscv64-unknown-elf-nm",
                    "qemu-system-riscv32", "picolibc", (), ("--specs=picolibc.specs",), ("--specs=picolibc.specs",),
                    ("-lm", "-lc", "-lgcc"), "startup_riscv.c", "firmware/link_riscv.ld.j2", "picolibc.specs")
AARCH64 = Toolchain("aarch64", "aarch64-linux-gnu-gcc", "aarch64-linux-gnu-size", "aarch64-linux-gnu-nm",
                    "qemu-system-aarch64", "no C library (-ffreestanding -nostdlib, libgcc)",
                    ("-ffreestanding", "-fno-pie", "-fno-asynchronous-unwind-tables", "-fno-unwind-tables"),
                    ("-nostdlib", "-static", "-no-pie", "-Wl,--build-id=none"),
                    ("-nostdlib", "-static", "-no-pie", "-Wl,--build-id=none"), ("-lgcc",), "startup_aarch64.c",
                    "firmware/link_aarch64.ld.j2")

TIMERS = {
    "systick": ("SysTick", "HC_TIMER_SYSTICK"),
    "nrf51-timer0": ("nRF51 TIMER0", "HC_TIMER_NRF51_TIMER0"),
    "minstret": ("minstret CSR", "HC_TIMER_RISCV_MINSTRET"),
    "pmccntr": ("PMCCNTR_EL0", "HC_TIMER_AARCH64_PMCCNTR"),
}
"""timer: (its name in reports, the macro that selects it in c_runtime/firmware/hc_measure.c)."""


@dataclass(frozen=True)
class Board:
    name: str
    """The board's name in hcexport (for Cortex-M the qemu-system-arm machine itself)."""
    core: str
    """"cortex-m4f", "rv32imac" etc.: what the README and reports call it."""
    cflags: tuple[str, ...]
    flash_bytes: int
    ram_bytes: int
    fpu: bool
    """A hardware single-precision FPU (hard-float ABI)."""
    systick_hz: int | None
    """SysTick's clock, if the board has one (MPS2: the 25 MHz system clock; the nRF51's
    Cortex-M0 has no SysTick, though QEMU 7.2 models one at 16 MHz)."""
    timer: str = "systick"
    """The timer the firmware project times a step with: "systick", "nrf51-timer0" (TIMER0,
    32 bits, prescaler 0: 16 MHz), "minstret" (RISC-V's instructions-retired CSR) or "pmccntr"
    (AArch64's PMU cycle counter)."""
    timer_hz: int = 25_000_000
    """That timer's clock. Under qemu -icount shift=0 (1 instruction = 1 ns) one tick is
    1e9 / timer_hz emulated instructions: 40 on MPS2, 62.5 on the micro:bit. QEMU 7.2 counts
    minstret and PMCCNTR_EL0 in nanoseconds of virtual time, so under -icount shift=0 they count
    one per instruction: 1e9."""
    toolchain: Toolchain = CORTEX_M
    machine: str = ""
    """The QEMU machine (-M); the board's name when empty."""
    qemu_extra: tuple[str, ...] = ()
    """More QEMU arguments (-cpu, -bios)."""
    flash_origin: int = 0x00000000
    ram_origin: int = 0x20000000

    @property
    def FLASH_ORIGIN(self) -> int:  # noqa: N802 (the templates' and reports' name)
        return self.flash_origin

    @property
    def RAM_ORIGIN(self) -> int:  # noqa: N802
        return self.ram_origin

    @property
    def qemu_machine(self) -> str:
        return self.machine or self.name

    @property
    def arch(self) -> str:
        return self.toolchain.arch

    @property
    def insns_per_tick(self) -> float:
        """Emulated instructions (QEMU -icount shift=0) per tick of ``timer``."""
        return 1e9 / self.timer_hz

    @property
    def timer_name(self) -> str:
        return TIMERS[self.timer][0]

    @property
    def timer_defines(self) -> tuple[str, ...]:
        """The compiler flags that select ``timer`` in c_runtime/firmware/hc_measure.c."""
        return (f"-D{TIMERS[self.timer][1]}", f"-DHC_TIMER_HZ={self.timer_hz}")

    @property
    def pil_timer_hz(self) -> int | None:
        """The clock of the counter c_runtime/firmware/pil_main.c reads: SysTick on Cortex-M (the
        micro:bit's too: QEMU models one), else the board's timer."""
        return self.systick_hz if self.arch == "cortex-m" else self.timer_hz

    @property
    def pil_timer_name(self) -> str:
        return "SysTick" if self.arch == "cortex-m" else self.timer_name

    @property
    def fma(self) -> bool:
        """A hardware single-precision fused multiply-add, which a --fma header needs: every board
        here with an FPU has one (Cortex-M4F's fpv4-sp VFMA.F32, the M7's fpv5, RISC-V F's
        fmadd.s, AArch64's fmadd); the M0, M3 and rv32imac boards have none (fmaf in software)."""
        return self.fpu


MIB = 1024 * 1024
BOARDS: dict[str, Board] = {
    "mps2-an385": Board("mps2-an385", "cortex-m3", ("-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft"),
                        4 * MIB, 4 * MIB, False, 25_000_000),
    "mps2-an386": Board("mps2-an386", "cortex-m4f", ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard",
                                                     "-mfpu=fpv4-sp-d16"), 4 * MIB, 4 * MIB, True, 25_000_000),
    "mps2-an500": Board("mps2-an500", "cortex-m7", ("-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard",
                                                     "-mfpu=fpv5-d16"), 4 * MIB, 4 * MIB, True, 25_000_000),
    "microbit": Board("microbit", "cortex-m0", ("-mcpu=cortex-m0", "-mthumb", "-mfloat-abi=soft"),
                      256 * 1024, 16 * 1024, False, None, "nrf51-timer0", 16_000_000),
    "sifive-e": Board("sifive-e", "rv32imac", ("-march=rv32imac", "-mabi=ilp32"), 12 * MIB, 16 * 1024, False,
                      None, "minstret", 1_000_000_000, RISCV32, "sifive_e", (), 0x20400000, 0x80000000),
    "riscv32-virt": Board("riscv32-virt", "rv32imafc", ("-march=rv32imafc", "-mabi=ilp32f"), 4 * MIB, 4 * MIB,
                          True, None, "minstret", 1_000_000_000, RISCV32, "virt",
                          ("-cpu", "rv32,d=off", "-bios", "none"), 0x80000000, 0x80400000),
    "aarch64-virt": Board("aarch64-virt", "cortex-a53", ("-mcpu=cortex-a53", "-mstrict-align"), 4 * MIB, 4 * MIB,
                          True, None, "pmccntr", 1_000_000_000, AARCH64, "virt", ("-cpu", "cortex-a53"),
                          0x40000000, 0x40400000),
}


def check_fma(b: Board, what: str) -> None:
    """Refuse (BadInput, one line) an --fma header (``what``) for a board without a hardware FMA."""
    if not b.fma:
        raise BadInput(f"{what} was compiled with --fma, and {b.name} ({b.core}) has no hardware fused multiply-add "
                       f"(fmaf would run in software); compile it without --fma for this board, or use one of "
                       f"{', '.join(n for n, x in BOARDS.items() if x.fma)}")


def board(name: str) -> Board:
    """The board called ``name``, or a one-line error listing the boards."""
    if name not in BOARDS:
        raise BadInput(f"unknown board {name!r}; boards: {', '.join(BOARDS)}")
    return BOARDS[name]
