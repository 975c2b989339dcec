/*
 * startup_aarch64.c - bare-metal start-up and semihosting for firmware on QEMU's AArch64 virt
 * board (Cortex-A53), at EL1 with the MMU and caches off.
 *
 * No C library: the entry (_start: stack pointer, FP/SIMD enable, exception vectors), the reset
 * handler (.data copy, .bss clear), two semihosting calls (SYS_WRITE0, SYS_EXIT) and the four
 * memory functions GCC may call even in freestanding code (memcpy, memmove, memset, memcmp) are
 * here; libgcc supplies the rest. Semihosting is `hlt #0xf000` with the operation in w0 and its
 * argument in x1; QEMU serves it with -semihosting-config enable=on,target=native. A64's
 * SYS_EXIT takes a block of two 64-bit words: the reason and the exit status.
 *
 * With the MMU off every data access is to Device memory, where an unaligned access faults: the
 * board builds with -mstrict-align.
 */
#include <stddef.h>
#include <stdint.h>

#define SYS_WRITE0 0x04u
#define SYS_EXIT 0x18u
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023u

int main(void);
void hc_write(const char *text); /* also declared in hc_measure.h and the test mains */
void hc_exit(int failed);
void hc_reset_handler(void);
void hc_fault_handler(void);
void *memcpy(void *dst, const void *src, size_t n);
void *memmove(void *dst, const void *src, size_t n);
void *memset(void *dst, int c, size_t n);
int memcmp(const void *a, const void *b, size_t n);

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss;

/* The entry, first in .text (link_aarch64.ld.j2 keeps .text.start at the flash origin, the ELF
 * entry QEMU starts at EL1). CPACR_EL1.FPEN = 0b11: FP/SIMD does not trap at EL1 (GCC uses the
 * vector registers for floats and for copies). VBAR_EL1: every exception goes to
 * hc_fault_handler. */
__asm__(".section .text.start, \"ax\", %progbits\n"
        ".globl _start\n"
        "_start:\n"
        "    ldr x0, =_estack\n"
        "    mov sp, x0\n"
        "    mrs x0, cpacr_el1\n"
        "    orr x0, x0, #(3 << 20)\n"
        "    msr cpacr_el1, x0\n"
        "    ldr x0, =hc_vectors\n"
        "    msr vbar_el1, x0\n"
        "    isb\n"
        "    bl hc_reset_handler\n"
        "1:  b 1b\n"
        /* 16 entries of 128 bytes, 2 KiB aligned: (current EL with SP0, with SPx, lower EL A64,
         * lower EL A32) x (synchronous, IRQ, FIQ, SError). */
        ".balign 2048\n"
        "hc_vectors:\n"
        ".rept 16\n"
        "    b hc_fault_handler\n"
        ".balign 128\n"
        ".endr\n"
        ".ltorg\n"
        ".text\n");

static uintptr_t semihost(uintptr_t op, const void *arg)
{
    register uintptr_t x0 __asm__("x0") = op;
    register const void *x1 __asm__("x1") = arg;
    __asm__ volatile("hlt #0xf000" : "+r"(x0) : "r"(x1) : "memory");
    return x0;
}

void hc_write(const char *text)
{
    (void)semihost(SYS_WRITE0, text);
}

void hc_exit(int failed)
{
    uint64_t block[2];
    block[0] = failed ? ADP_STOPPED_RUN_TIME_ERROR : ADP_STOPPED_APPLICATION_EXIT;
    block[1] = failed ? 1u : 0u;
    (void)semihost(SYS_EXIT, block);
    for (;;) {
    }
}

void hc_fault_handler(void)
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

/* Byte loops through volatile pointers: GCC cannot turn them back into calls of themselves. */
void *memcpy(void *dst, const void *src, size_t n)
{
    volatile unsigned char *d = dst;
    const volatile unsigned char *s = src;
    while (n-- > 0u) {
        *d++ = *s++;
    }
    return dst;
}

void *memmove(void *dst, const void *src, size_t n)
{
    volatile unsigned char *d = dst;
    const volatile unsigned char *s = src;
    if ((uintptr_t)d < (uintptr_t)s) {
        while (n-- > 0u) {
            *d++ = *s++;
        }
    } else {
        while (n-- > 0u) {
            d[n] = s[n];
        }
    }
    return dst;
}

void *memset(void *dst, int c, size_t n)
{
    volatile unsigned char *d = dst;
    while (n-- > 0u) {
        *d++ = (unsigned char)c;
    }
    return dst;
}

int memcmp(const void *a, const void *b, size_t n)
{
    const volatile unsigned char *p = a, *q = b;
    for (; n > 0u; --n, ++p, ++q) {
        if (*p != *q) {
            return *p < *q ? -1 : 1;
        }
    }
    return 0;
}
