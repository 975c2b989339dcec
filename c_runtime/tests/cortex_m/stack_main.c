/*
 * stack_main.c - the peak stack of each controller call on an emulated Cortex-M, by painting.
 *
 * For each call: fill PAINT_BYTES below the current stack pointer with a pattern, make the
 * call through a volatile function pointer (so it is not inlined into this frame), then find
 * the deepest word the call overwrote. The figure is the bytes from the stack pointer at the
 * call to that word: the call's whole frame, its callees' (hc_runtime.h is inlined) and
 * anything libm adds. Reported through semihosting as
 *     stack: act N, explain N, selftest N, out_of_range N
 * (out_of_range is -1 when the policy has no ranges).
 */
#include <stdint.h>
#include <stddef.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"

#define PAINT_BYTES 4096u
#define PAINT 0xC5A5C5A5u

void hc_write(const char *text);  /* startup.c: semihosting SYS_WRITE0 */
int main(void);

static float obs[HC_POLICY_OBS_DIM];
static float action[HC_POLICY_ACT_DIM];
static hc_policy_explanation explanation;
static int first;

static int call_act(void) { return hc_policy_act(obs, action); }
static int call_explain(void) { return hc_policy_explain(obs, &explanation); }
static int call_selftest(void) { return hc_policy_selftest(&first); }
#if HC_POLICY_HAS_RANGES
static int call_out_of_range(void) { return hc_policy_out_of_range(obs); }
#endif

/* Paints below its own frame, calls fn, and returns the bytes fn used below the caller's sp. */
static __attribute__((noinline)) uint32_t peak(int (*volatile fn)(void))
{
    uint32_t sp, *p, *deepest;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    /* everything below this frame's sp is free: no interrupt is enabled in this firmware */
    for (p = (uint32_t *)(sp - 4u); p >= (uint32_t *)(sp - PAINT_BYTES); --p) {
        *(volatile uint32_t *)p = PAINT;
    }
    (void)fn();
    deepest = (uint32_t *)sp;
    for (p = (uint32_t *)(sp - PAINT_BYTES); p < (uint32_t *)sp; ++p) {
        if (*(volatile uint32_t *)p != PAINT) {
            deepest = p;
            break;
        }
    }
    return sp - (uint32_t)(uintptr_t)deepest;
}

static char *put(char *p, const char *s)
{
    while (*s) {
        *p++ = *s++;
    }
    return p;
}

static char *put_int(char *p, int32_t v)
{
    char digits[11];
    int n = 0;
    uint32_t u = v < 0 ? 0u - (uint32_t)v : (uint32_t)v;
    if (v < 0) {
        *p++ = '-';
    }
    do {
        digits[n++] = (char)('0' + (int)(u % 10u));
        u /= 10u;
    } while (u != 0u);
    while (n > 0) {
        *p++ = digits[--n];
    }
    return p;
}

int main(void)
{
    char line[96], *p = line;
    size_t i;
    for (i = 0; i < HC_POLICY_OBS_DIM; ++i) {
        obs[i] = 0.125f * (float)i - 0.25f;
    }
    p = put(p, "stack: act ");
    p = put_int(p, (int32_t)peak(call_act));
    p = put(p, ", explain ");
    p = put_int(p, (int32_t)peak(call_explain));
    p = put(p, ", selftest ");
    p = put_int(p, (int32_t)peak(call_selftest));
    p = put(p, ", out_of_range ");
#if HC_POLICY_HAS_RANGES
    p = put_int(p, (int32_t)peak(call_out_of_range));
#else
    p = put_int(p, -1);
#endif
    p = put(p, "\n");
    *p = '\0';
    hc_write(line);
    return 0;
}
