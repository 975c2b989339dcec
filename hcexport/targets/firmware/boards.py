"""The emulated Cortex-M boards hcexport builds firmware for (qemu-system-arm machines).

Every board has code and constant tables from address 0 and RAM at 0x20000000; the sizes are
the board's own (MPS2 FPGA images: 4 MiB of SSRAM at each; BBC micro:bit, nRF51822: 256 KiB of
flash and 16 KiB of RAM). ``cflags`` select the core and its floating point for
arm-none-eabi-gcc; the multilib that matches them supplies newlib.
"""

from __future__ import annotations

from dataclasses import dataclass

from hcexport.errors import BadInput


@dataclass(frozen=True)
class Board:
    name: str
    """The qemu-system-arm machine (-M)."""
    core: str
    """"cortex-m4f" etc.: what the README and reports call it."""
    cflags: tuple[str, ...]
    flash_bytes: int
    ram_bytes: int
    fpu: bool
    """A hardware single-precision FPU (hard-float ABI)."""
    systick_hz: int | None
    """SysTick's clock, if the board has one (MPS2: the 25 MHz system clock; the nRF51's
    Cortex-M0 has no SysTick, though QEMU 7.2 models one at 16 MHz)."""
    timer: str = "systick"
    """The timer the firmware project times a step with: "systick", or "nrf51-timer0" (TIMER0,
    32 bits, prescaler 0: 16 MHz)."""
    timer_hz: int = 25_000_000
    """That timer's clock. Under qemu -icount shift=0 (1 instruction = 1 ns) one tick is
    1e9 / timer_hz emulated instructions: 40 on MPS2, 62.5 on the micro:bit."""

    FLASH_ORIGIN = 0x00000000
    RAM_ORIGIN = 0x20000000

    @property
    def insns_per_tick(self) -> float:
        """Emulated instructions (QEMU -icount shift=0) per tick of ``timer``."""
        return 1e9 / self.timer_hz

    @property
    def timer_name(self) -> str:
        return {"systick": "SysTick", "nrf51-timer0": "nRF51 TIMER0"}[self.timer]

    @property
    def timer_defines(self) -> tuple[str, ...]:
        """The compiler flags that select ``timer`` in c_runtime/firmware/hc_measure.c."""
        macro = {"systick": "HC_TIMER_SYSTICK", "nrf51-timer0": "HC_TIMER_NRF51_TIMER0"}[self.timer]
        return (f"-D{macro}", f"-DHC_TIMER_HZ={self.timer_hz}")


BOARDS: dict[str, Board] = {
    "mps2-an385": Board("mps2-an385", "cortex-m3", ("-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft"),
                        4 * 1024 * 1024, 4 * 1024 * 1024, False, 25_000_000),
    "mps2-an386": Board("mps2-an386", "cortex-m4f", ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard",
                                                     "-mfpu=fpv4-sp-d16"), 4 * 1024 * 1024, 4 * 1024 * 1024,
                        True, 25_000_000),
    "mps2-an500": Board("mps2-an500", "cortex-m7", ("-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard",
                                                     "-mfpu=fpv5-d16"), 4 * 1024 * 1024, 4 * 1024 * 1024,
                        True, 25_000_000),
    "microbit": Board("microbit", "cortex-m0", ("-mcpu=cortex-m0", "-mthumb", "-mfloat-abi=soft"),
                      256 * 1024, 16 * 1024, False, None, "nrf51-timer0", 16_000_000),
}


def board(name: str) -> Board:
    """The board called ``name``, or a one-line error listing the boards."""
    if name not in BOARDS:
        raise BadInput(f"unknown board {name!r}; boards: {', '.join(BOARDS)}")
    return BOARDS[name]
