/*
 * riscv_semihost.c - hc_write and hc_exit for matrix_main.c (-DHC_MATRIX_TABLE) on qemu-system-riscv32
 * virt, through RISC-V semihosting (the ebreak between the two marker instructions, operation in
 * a0, argument in a1; qemu -semihosting-config enable=on,target=native). picolibc's crt0 does the
 * rest (stack, .data, .bss, the FPU), linked with --specs=picolibc.specs.
 */
#include <stdint.h>

void hc_write(const char *text);
void hc_exit(int failed);

static uintptr_t semihost(uintptr_t op, const void *arg)
{
    register uintptr_t a0 __asm__("a0") = op;
    register const void *a1 __asm__("a1") = arg;
    __asm__ volatile(".option push\n\t.option norvc\n\tslli x0, x0, 0x1f\n\tebreak\n\tsrai x0, x0, 7\n\t.option pop"
                     : "+r"(a0) : "r"(a1) : "memory");
    return a0;
}

void hc_write(const char *text)
{
    (void)semihost(0x04u, text); /* SYS_WRITE0 */
}

void hc_exit(int failed)
{
    /* SYS_EXIT with the reason itself on a 32-bit core: qemu exits 0, or 1 for any other reason */
    (void)semihost(0x18u, (const void *)(uintptr_t)(failed ? 0x20023u : 0x20026u));
    for (;;) {
    }
}
