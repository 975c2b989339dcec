/*
 * startup.c - bare-metal start-up and semihosting for firmware on QEMU's Cortex-M boards.
 *
 * No newlib start-up files and no newlib I/O: the vector table, the reset handler
 * (.data copy, .bss clear, FPU enable on FPU builds) and two semihosting calls
 * (SYS_WRITE0, SYS_EXIT) are here. Semihosting is `bkpt 0xab` with the operation in r0
 * and its argument in r1; QEMU serves it with -semihosting-config enable=on,target=native.
 * Works on ARMv6-M (Cortex-M0) and ARMv7E-M (Cortex-M4F) alike.
 */
#include <stdint.h>

#define SYS_WRITE0 0x04u
#define SYS_EXIT 0x18u
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u  /* QEMU exits 0 */
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023u    /* any other reason: QEMU exits 1 */

int main(void);
void hc_write(const char *text);  /* also declared in hc_measure.h and the test mains */
void hc_exit(int failed);
void hc_reset_handler(void);
void hc_fault_handler(void);

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

static uint32_t semihost(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

void hc_write(const char *text)
{
    (void)semihost(SYS_WRITE0, text);
}

void hc_exit(int failed)
{
    /* A32/T32 SYS_EXIT takes the reason itself in r1 (not a parameter block). */
    (void)semihost(SYS_EXIT, (const void *)(uintptr_t)(failed ? ADP_STOPPED_RUN_TIME_ERROR
                                                                 : ADP_STOPPED_APPLICATION_EXIT));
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
#if defined(__ARM_FP)
    /* CPACR: full access to CP10 and CP11 (the FPU) before the first float instruction. */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm__ volatile("dsb\n\tisb" ::: "memory");
#endif
    for (dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0u;
    }
    hc_exit(main() != 0);
}

/* The first 16 entries (ARMv6-M/ARMv7-M system exceptions); no peripheral interrupt is enabled. */
__attribute__((section(".vectors"), used))
static void (*const hc_vectors[16])(void) = {
    (void (*)(void))(uintptr_t)&_estack,  /* initial SP */
    hc_reset_handler,
    hc_fault_handler,  /* NMI */
    hc_fault_handler,  /* HardFault */
    hc_fault_handler,  /* MemManage */
    hc_fault_handler,  /* BusFault */
    hc_fault_handler,  /* UsageFault */
    0, 0, 0, 0,
    hc_fault_handler,  /* SVCall */
    hc_fault_handler,  /* DebugMonitor */
    0,
    hc_fault_handler,  /* PendSV */
    hc_fault_handler,  /* SysTick */
};
