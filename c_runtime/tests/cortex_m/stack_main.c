/*
 * stack_main.c - the peak stack of each controller call on an emulated Cortex-M, by painting.
 *
 * Each call is measured by hc_stack_peak (c_runtime/firmware/hc_measure.c, the firmware
 * project's own): paint below the stack pointer, make the call through a volatile function
 * pointer (so it is not inlined into this frame), find the deepest word it overwrote. The
 * figure is the call's whole frame, its callees' (hc_runtime.h is inlined) and anything libm
 * adds. Reported through semihosting as
 *     stack: act N, explain N, selftest N, out_of_range N
 * (out_of_range is -1 when the policy has no ranges). Built with hc_measure.c and the board's
 * timer flags (Board.timer_defines).
 */
#include <stdint.h>
#include <stddef.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"
#include "hc_measure.h"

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

int main(void)
{
    char line[96], *p = line;
    size_t i;
    for (i = 0; i < HC_POLICY_OBS_DIM; ++i) {
        obs[i] = 0.125f * (float)i - 0.25f;
    }
    p = hc_put_str(p, "stack: act ");
    p = hc_put_u32(p, hc_stack_peak(call_act));
    p = hc_put_str(p, ", explain ");
    p = hc_put_u32(p, hc_stack_peak(call_explain));
    p = hc_put_str(p, ", selftest ");
    p = hc_put_u32(p, hc_stack_peak(call_selftest));
    p = hc_put_str(p, ", out_of_range ");
#if HC_POLICY_HAS_RANGES
    p = hc_put_u32(p, hc_stack_peak(call_out_of_range));
#else
    p = hc_put_int(p, -1);
#endif
    p = hc_put_str(p, "\n");
    *p = '\0';
    hc_write(line);
    return 0;
}
