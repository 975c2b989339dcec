/*
 * hc_measure.h - what a controller step costs on an emulated board: a step timer, stack
 * painting and the text the firmware prints (through the start-up's semihosting hc_write).
 *
 * The timer is chosen when building, with the board's clock in Hz:
 *   -DHC_TIMER_SYSTICK -DHC_TIMER_HZ=25000000        SysTick on the processor clock (MPS2 boards)
 *   -DHC_TIMER_NRF51_TIMER0 -DHC_TIMER_HZ=16000000   nRF51 TIMER0, 32 bits, prescaler 0 (micro:bit;
 *                                                    the nRF51's Cortex-M0 has no SysTick)
 *   -DHC_TIMER_RISCV_MINSTRET -DHC_TIMER_HZ=1000000000   RISC-V's minstret CSR (low 32 bits)
 *   -DHC_TIMER_AARCH64_PMCCNTR -DHC_TIMER_HZ=1000000000  AArch64's PMU cycle counter (low 32 bits)
 * Under QEMU's -icount shift=0 one emulated instruction takes 1 ns of virtual time, so a tick is
 * 1e9 / HC_TIMER_HZ instructions (40 on MPS2, 62.5 on the micro:bit; QEMU 7.2 counts minstret and
 * PMCCNTR_EL0 in ns of virtual time, so there a tick is one instruction): the figures are
 * emulated instructions (QEMU -icount), not cycles.
 */
#ifndef HC_MEASURE_H
#define HC_MEASURE_H

#include <stddef.h>
#include <stdint.h>

#if !defined(HC_TIMER_HZ) || (HC_TIMER_HZ % 1000000) != 0
#error "define HC_TIMER_HZ, a whole number of MHz (the Makefile does)"
#endif
#if (defined(HC_TIMER_SYSTICK) + defined(HC_TIMER_NRF51_TIMER0) + defined(HC_TIMER_RISCV_MINSTRET) \
     + defined(HC_TIMER_AARCH64_PMCCNTR)) != 1
#error "define exactly one of HC_TIMER_SYSTICK, HC_TIMER_NRF51_TIMER0, HC_TIMER_RISCV_MINSTRET and HC_TIMER_AARCH64_PMCCNTR (the Makefile does)"
#endif

void hc_write(const char *text); /* the start-up: semihosting SYS_WRITE0 */

/* A controller step as the measurements call it: NAME_act's signature. */
typedef int (*hc_step_fn)(const float *obs, float *action);

/* Starts the timer; call once before hc_time_steps. Returns its name ("SysTick", ...). */
const char *hc_timer_start(void);

/* Emulated instructions per timer tick, times 1000 (40000 on MPS2, 62500 on the micro:bit, 1000
 * with minstret or PMCCNTR_EL0). */
uint32_t hc_milli_insns_per_tick(void);

/* Times step(obs + i * obs_dim, action) for i < count, one call at a time, through a function
 * pointer, and writes each call's emulated instructions to insns[i] (the timer reads and the
 * call itself included; resolution one tick). */
void hc_time_steps(hc_step_fn step, const float *obs, size_t count, size_t obs_dim, float *action,
                   uint32_t *insns);

/* Sorts insns[0 .. count) and prints "steps LABEL: n N, min A, median B, max C". */
void hc_print_summary(const char *label, uint32_t *insns, size_t count);

/* The peak stack of fn() in bytes: paints up to HC_PAINT_BYTES below the caller's stack
 * pointer (never below the end of .bss), calls fn through a volatile pointer, and finds the
 * deepest word it overwrote. No interrupt is enabled in this firmware, so nothing else writes
 * there. */
#define HC_PAINT_BYTES 4096u
uint32_t hc_stack_peak(int (*volatile fn)(void));

/* Text: each appends at p and returns the new end (no terminator). */
char *hc_put_str(char *p, const char *s);
char *hc_put_u32(char *p, uint32_t v);
char *hc_put_int(char *p, int v);
char *hc_put_hex(char *p, uint32_t v); /* 0x and 8 hex digits */

#endif /* HC_MEASURE_H */
