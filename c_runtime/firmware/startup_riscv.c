/*
 * startup_riscv.c - bare-metal start-up and semihosting for firmware on QEMU's RV32 boards
 * (sifive_e: rv32imac; virt: rv32imafc), in machine mode.
 *
 * No picolibc start-up files (crt0) and no picolibc I/O: the entry (_start: global pointer,
 * stack pointer, trap vector, FPU enable on F builds), the reset handler (.data copy, .bss clear)
 * and two semihosting calls (SYS_WRITE0, SYS_EXIT) are here. RISC-V semihosting is the
 * uncompressed sequence `slli x0, x0, 0x1f; ebreak; srai x0, x0, 7` (16-byte aligned, so it never
 * straddles a page) with the operation in a0 and its argument in a1; QEMU serves it with
 * -semihosting-config enable=on,target=native. RV32's SYS_EXIT takes the reason itself in a1,
 * as A32/T32's does.
 */
#include <stdint.h>

#define SYS_WRITE0 0x04u
#define SYS_EXIT 0x18u
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u /* QEMU exits 0 */
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023u   /* any other reason: QEMU exits 1 */

int main(void);
void hc_write(const char *text); /* also declared in hc_measure.h and the test mains */
void hc_exit(int failed);
void hc_reset_handler(void);
void hc_fault_handler(void);

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss;

/* The entry, first in .text (link_riscv.ld.j2 keeps .text.start at the flash origin, where
 * sifive_e's mask ROM and virt's reset vector jump). gp is set without relaxation (a relaxed
 * `la gp` would be relative to gp itself). mtvec takes hc_fault_handler (direct mode, 4-byte
 * aligned). mstatus.FS = Initial before the first float instruction on F builds. */
__asm__(".section .text.start, \"ax\", @progbits\n"
        ".globl _start\n"
        "_start:\n"
        ".option push\n"
        ".option norelax\n"
        ".option arch, +zicsr\n"
        "    la gp, __global_pointer$\n"
        "    la sp, _estack\n"
        "    la t0, hc_fault_handler\n"
        "    csrw mtvec, t0\n"
#if defined(__riscv_flen)
        "    li t0, 0x2000\n"
        "    csrs mstatus, t0\n"
        "    csrwi fcsr, 0\n"
#endif
        "    call hc_reset_handler\n"
        "1:  j 1b\n"
        ".option pop\n"
        ".text\n");

static uintptr_t semihost(uintptr_t op, const void *arg)
{
    register uintptr_t a0 __asm__("a0") = op;
    register const void *a1 __asm__("a1") = arg;
    __asm__ volatile(".option push\n\t.option norvc\n\t.balign 16\n\t"
                     "slli x0, x0, 0x1f\n\tebreak\n\tsrai x0, x0, 7\n\t.option pop"
                     : "+r"(a0)
                     : "r"(a1)
                     : "memory");
    return a0;
}

void hc_write(const char *text)
{
    (void)semihost(SYS_WRITE0, text);
}

void hc_exit(int failed)
{
    (void)semihost(SYS_EXIT, (const void *)(uintptr_t)(failed ? ADP_STOPPED_RUN_TIME_ERROR
                                                                 : ADP_STOPPED_APPLICATION_EXIT));
    for (;;) {
    }
}

/* Any trap (no interrupt is enabled): an illegal instruction, a misaligned or faulting access. */
__attribute__((aligned(4))) void hc_fault_handler(void)
{
    hc_write("firmware: FAULT (unexpected exception)\n");
    hc_exit(1);
}

void hc_reset_handler(void)
{
    uint32_t *src = &_sidata, *dst;
    for (dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0u;
    }
    hc_exit(main() != 0);
}
