"""Board names for `firmware --board` and `verify --backends pil:BOARD` (issue 28: the RISC-V
and AArch64 boards sifive-e, riscv32-virt and aarch64-virt).

An unknown board is refused before anything is read, written or built: exit 2, one stderr line
listing every board. QEMU's own machine names for the new boards (sifive_e, virt) are not board
names here: virt is two boards (riscv32-virt, aarch64-virt), so neither spelling is guessed.
The runs on the boards themselves are tests/test_boards_riscv_aarch64.py's.
"""

from __future__ import annotations

from cases import Case, verify_argv

BOARDS = r"boards: mps2-an385, mps2-an386, mps2-an500, microbit, sifive-e, riscv32-virt, aarch64-virt$"


def _fw(*extra):
    return lambda e: ["firmware", str(e.art()), "-o", str(e.out), *extra]


def _v(*extra):
    return lambda e: [*verify_argv(e, e.ckpt()), *extra]


def cases() -> list[Case]:
    rows = [
        ("firmware-board-unknown-lists-every-board", _fw("--board", "nope"), r"unknown board 'nope'; " + BOARDS),
        ("firmware-board-qemu-machine-sifive_e", _fw("--board", "sifive_e"), r"unknown board 'sifive_e'; " + BOARDS),
        ("firmware-board-qemu-machine-virt", _fw("--board", "virt", "--run"), r"unknown board 'virt'; " + BOARDS),
        ("firmware-board-riscv-upper-case", _fw("--board", "SIFIVE-E"), r"unknown board 'SIFIVE-E'; " + BOARDS),
        ("firmware-board-aarch64-opt-unknown", _fw("--board", "aarch64-virt", "--opt", "-O9"),
         r"--opt is '-O9'; expected one of"),
        ("firmware-board-riscv-timeout-0", _fw("--board", "riscv32-virt", "--run", "--timeout", "0"),
         r"--timeout is 0\.0"),
        ("verify-backends-pil-unknown-lists-every-board", _v("--backends", "torch,pil:nope"),
         r"backend 'pil:nope': unknown board 'nope'; " + BOARDS),
        ("verify-backends-pil-qemu-machine-virt", _v("--backends", "torch,pil:virt"),
         r"backend 'pil:virt': unknown board 'virt'; " + BOARDS),
        ("verify-backends-pil-empty-board-lists-every-board", _v("--backends", "torch,pil:"),
         r"unknown board ''; " + BOARDS),
    ]
    return [Case(f"boards-{name}", build, 2, says) for name, build, says in rows]
