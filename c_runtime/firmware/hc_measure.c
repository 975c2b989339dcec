/*
 * hc_measure.c - the step timer, stack painting and text of hc_measure.h.
 */
#include "hc_measure.h"

extern uint32_t _ebss; /* link.ld: the end of .bss, the lowest address the stack may reach */

#define MHZ ((uint32_t)(HC_TIMER_HZ / 1000000))

#if defined(HC_TIMER_SYSTICK)

/* SysTick (ARMv6-M/ARMv7-M system timer): CSR, RVR, CVR; a 24-bit down-counter. */
static volatile uint32_t *const systick = (volatile uint32_t *)0xE000E010u;
#define TIMER_MASK 0x00ffffffu

const char *hc_timer_start(void)
{
    systick[1] = TIMER_MASK; /* reload: the 24-bit maximum */
    systick[2] = 0u;         /* any write clears the current value */
    systick[0] = 5u;         /* enable, processor clock, no interrupt */
    return "SysTick";
}

/* Counting up, modulo 2^24. */
static uint32_t now(void)
{
    return TIMER_MASK - systick[2];
}

#elif defined(HC_TIMER_RISCV_MINSTRET)

/* minstret, the instructions-retired CSR, read in machine mode: its low 32 bits, counting up.
 * (`.option arch, +zicsr`: GCC 12's -march=rv32imac leaves Zicsr to the assembler's default.) */
#define TIMER_MASK 0xffffffffu

const char *hc_timer_start(void)
{
    return "minstret CSR";
}

static uint32_t now(void)
{
    uint32_t v;
    __asm__ volatile(".option push\n\t.option arch, +zicsr\n\tcsrr %0, minstret\n\t.option pop" : "=r"(v));
    return v;
}

#elif defined(HC_TIMER_AARCH64_PMCCNTR)

/* PMCCNTR_EL0, the PMU's cycle counter, read at EL1: PMCR_EL0.E enables the counters,
 * PMCNTENSET_EL0 bit 31 the cycle counter. Its low 32 bits, counting up. */
#define TIMER_MASK 0xffffffffu

const char *hc_timer_start(void)
{
    uint64_t pmcr;
    __asm__ volatile("mrs %0, pmcr_el0" : "=r"(pmcr));
    __asm__ volatile("msr pmcr_el0, %0\n\tmsr pmcntenset_el0, %1\n\tisb" : : "r"(pmcr | 1u),
                     "r"((uint64_t)1u << 31));
    return "PMCCNTR_EL0";
}

static uint32_t now(void)
{
    uint64_t v;
    __asm__ volatile("isb\n\tmrs %0, pmccntr_el0" : "=r"(v));
    return (uint32_t)v;
}

#else

/* nRF51 TIMER0 (nRF51 Series Reference Manual, TIMER): tasks START 0x000, CLEAR 0x00C,
 * CAPTURE[0] 0x040; MODE 0x504, BITMODE 0x508, PRESCALER 0x510, CC[0] 0x540. */
#define TIMER0(offset) (*(volatile uint32_t *)(0x40008000u + (offset)))
#define TIMER_MASK 0xffffffffu

const char *hc_timer_start(void)
{
    TIMER0(0x504u) = 0u; /* timer mode */
    TIMER0(0x508u) = 3u; /* 32 bits */
    TIMER0(0x510u) = 0u; /* prescaler 2^0: the 16 MHz clock */
    TIMER0(0x00Cu) = 1u; /* clear */
    TIMER0(0x000u) = 1u; /* start */
    return "nRF51 TIMER0";
}

static uint32_t now(void)
{
    TIMER0(0x040u) = 1u; /* capture the counter into CC[0] */
    return TIMER0(0x540u);
}

#endif

uint32_t hc_milli_insns_per_tick(void)
{
    return 1000000u / MHZ;
}

/* Ticks to instructions without overflow: ticks * 1000 / MHZ in two parts. */
static uint32_t insns_of(uint32_t ticks)
{
    return ticks / MHZ * 1000u + ticks % MHZ * 1000u / MHZ;
}

void hc_time_steps(hc_step_fn step, const float *obs, size_t count, size_t obs_dim, float *action,
                   uint32_t *insns)
{
    hc_step_fn volatile call = step; /* a real call every time, never inlined into the loop */
    size_t i;
    for (i = 0; i < count; ++i) {
        const uint32_t start = now();
        (void)call(obs + i * obs_dim, action);
        insns[i] = insns_of((now() - start) & TIMER_MASK);
    }
}

/* Shell sort (Ciura's gaps): no recursion, no library. */
static void sort(uint32_t *v, size_t n)
{
    static const size_t gaps[] = {701u, 301u, 132u, 57u, 23u, 10u, 4u, 1u};
    size_t g, i, j;
    for (g = 0; g < sizeof gaps / sizeof gaps[0]; ++g) {
        const size_t gap = gaps[g];
        for (i = gap; i < n; ++i) {
            const uint32_t x = v[i];
            for (j = i; j >= gap && v[j - gap] > x; j -= gap) {
                v[j] = v[j - gap];
            }
            v[j] = x;
        }
    }
}

void hc_print_summary(const char *label, uint32_t *insns, size_t count)
{
    char line[128], *p = line;
    uint32_t median;
    if (count == 0u) {
        return;
    }
    sort(insns, count);
    median = count % 2u ? insns[count / 2u]
                        : insns[count / 2u - 1u] + (insns[count / 2u] - insns[count / 2u - 1u]) / 2u;
    p = hc_put_str(p, "steps ");
    p = hc_put_str(p, label);
    p = hc_put_str(p, ": n ");
    p = hc_put_u32(p, (uint32_t)count);
    p = hc_put_str(p, ", min ");
    p = hc_put_u32(p, insns[0]);
    p = hc_put_str(p, ", median ");
    p = hc_put_u32(p, median);
    p = hc_put_str(p, ", max ");
    p = hc_put_u32(p, insns[count - 1u]);
    p = hc_put_str(p, "\n");
    *p = '\0';
    hc_write(line);
}

#define PAINT 0xC5A5C5A5u

__attribute__((noinline)) uint32_t hc_stack_peak(int (*volatile fn)(void))
{
    uintptr_t sp;
    uint32_t *p, *deepest, *bottom;
#if defined(__riscv)
    __asm__ volatile("mv %0, sp" : "=r"(sp));
#else /* Arm, A32/T32 and A64 */
    __asm__ volatile("mov %0, sp" : "=r"(sp));
#endif
    bottom = (uint32_t *)(sp - HC_PAINT_BYTES);
    if ((uintptr_t)bottom < (uintptr_t)&_ebss) {
        bottom = &_ebss;
    }
    for (p = (uint32_t *)(sp - 4u); p >= bottom; --p) {
        *(volatile uint32_t *)p = PAINT;
    }
    (void)fn();
    deepest = (uint32_t *)sp;
    for (p = bottom; p < (uint32_t *)sp; ++p) {
        if (*(volatile uint32_t *)p != PAINT) {
            deepest = p;
            break;
        }
    }
    return (uint32_t)(sp - (uintptr_t)deepest);
}

char *hc_put_str(char *p, const char *s)
{
    while (*s != '\0') {
        *p++ = *s++;
    }
    return p;
}

static char *put_digits(char *p, uint32_t v, uint32_t base, int min_digits)
{
    char digits[10];
    int n = 0;
    do {
        digits[n++] = "0123456789abcdef"[v % base];
        v /= base;
    } while (v != 0u || n < min_digits);
    while (n > 0) {
        *p++ = digits[--n];
    }
    return p;
}

char *hc_put_u32(char *p, uint32_t v)
{
    return put_digits(p, v, 10u, 1);
}

char *hc_put_int(char *p, int v)
{
    if (v < 0) {
        *p++ = '-';
        return put_digits(p, 0u - (uint32_t)v, 10u, 1);
    }
    return put_digits(p, (uint32_t)v, 10u, 1);
}

char *hc_put_hex(char *p, uint32_t v)
{
    p = hc_put_str(p, "0x");
    return put_digits(p, v, 16u, 8);
}
