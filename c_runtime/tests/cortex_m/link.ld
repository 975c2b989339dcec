/*
 * link.ld - memory map for the QEMU Cortex-M self-test (c_runtime/tests/cortex_m).
 *
 * One map that fits every machine the test runs on: code and const tables from 0x00000000,
 * RAM at 0x20000000. The sizes are those of the smallest machine (BBC micro:bit, nRF51:
 * 256 KiB flash, 16 KiB RAM); the MPS2 boards (AN385 Cortex-M3, AN386 Cortex-M4) have 4 MiB
 * of SSRAM at both addresses, so the same map is valid there.
 */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 256K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 16K
}

ENTRY(hc_reset_handler)
_estack = ORIGIN(RAM) + LENGTH(RAM);   /* full-descending stack from the top of RAM */

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))              /* the vector table must sit at address 0 */
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    .data : ALIGN(4)
    {
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    _sidata = LOADADDR(.data);

    .bss (NOLOAD) : ALIGN(4)
    {
        _sbss = .;
        *(.bss .bss.* COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    /* Fail the link, not the run, if the stack has less than 4 KiB left. */
    ASSERT(_estack - _ebss >= 4096, "cortex_m selftest: less than 4 KiB of RAM left for the stack")
}
