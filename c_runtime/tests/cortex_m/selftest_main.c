/*
 * selftest_main.c - run the generated controller on an emulated Cortex-M and compare every
 * result with the host's, bit for bit.
 *
 * vectors.h (written by tests/cortex_m_vectors.py) holds the observations and, for
 * each, the k and the action float bits that the HOST build of the same hc_policy.h returned.
 * One line is printed (semihosting) per mismatch, then
 *     selftest: N passed, M failed
 * and the exit status is 0 only when M == 0. k must match exactly. An action passes when its
 * bits equal the host's, or when both are finite and |target - host| <= hc_selftest_action_tol[a]
 * (vectors.h: a 1-2 ulp difference between newlib's and glibc's tanhf, amplified by the
 * cancellation in low + (tanhf(pre) + 1) / 2 * (high - low)). Every vector whose bits differ is
 * printed; the count of bit-exact vectors ends the summary line.
 *
 * With -DHC_SELFTEST_SYSTICK the hc_policy_act calls are timed with SysTick (processor clock)
 * and a line `selftest: N calls took T systick ticks` is printed.
 */
#include <stdint.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include "vectors.h"
#include "hc_measure.h"  /* the product's text formatting (c_runtime/firmware/hc_measure.c) */

#if HC_SELFTEST_OBS_DIM != HC_POLICY_OBS_DIM || HC_SELFTEST_ACT_DIM != HC_POLICY_ACT_DIM
#error "vectors.h was generated for another policy"
#endif

int main(void);


/* 1 when the target's action is the host's, bit for bit or within the tolerance. */
static int close_enough(float got, uint32_t got_bits, uint32_t want_bits, float tol)
{
    union { uint32_t u; float f; } want;
    float diff;
    want.u = want_bits;
    if (got_bits == want_bits) {
        return 1;
    }
    if (hc_is_nonfinite(got) || hc_is_nonfinite(want.f)) {
        return 0;
    }
    diff = got > want.f ? got - want.f : want.f - got;
    return diff <= tol;
}

int main(void)
{
    char line[160];
    unsigned passed = 0u, failed = 0u, exact = 0u;
    size_t i, a;
    for (i = 0; i < HC_SELFTEST_N; ++i) {
        union { float f[HC_POLICY_ACT_DIM]; uint32_t u[HC_POLICY_ACT_DIM]; } act;
        const int k = hc_policy_act(hc_selftest_obs[i], act.f);
        int ok = k == hc_selftest_k[i], same = 1;
        for (a = 0; a < HC_POLICY_ACT_DIM; ++a) {
            const uint32_t want = hc_selftest_action_bits[i][a];
            same &= act.u[a] == want;
            ok &= close_enough(act.f[a], act.u[a], want, hc_selftest_action_tol[a]);
            if (act.u[a] != want || k != hc_selftest_k[i]) {
                char *p = hc_put_str(line, "mismatch: vector ");
                p = hc_put_u32(p, (uint32_t)i);
                p = hc_put_str(p, " k ");
                p = hc_put_int(p, k);
                p = hc_put_str(p, " (host ");
                p = hc_put_int(p, hc_selftest_k[i]);
                p = hc_put_str(p, ") action[");
                p = hc_put_u32(p, (uint32_t)a);
                p = hc_put_str(p, "] ");
                p = hc_put_hex(p, act.u[a]);
                p = hc_put_str(p, " (host ");
                p = hc_put_hex(p, want);
                p = hc_put_str(p, ok ? ") within tolerance\n" : ")\n");
                *p = '\0';
                hc_write(line);
            }
        }
        passed += (unsigned)ok;
        failed += (unsigned)!ok;
        exact += (unsigned)(k == hc_selftest_k[i] && same);
    }
#if defined(HC_SELFTEST_SYSTICK)
    {
        volatile uint32_t *const systick = (volatile uint32_t *)0xE000E010u; /* CSR, RVR, CVR */
        volatile int sink = 0;
        uint32_t start, end;
        float out[HC_POLICY_ACT_DIM];
        systick[1] = 0x00ffffffu;  /* reload: the 24-bit maximum */
        systick[2] = 0u;           /* any write clears the current value */
        systick[0] = 5u;           /* enable, processor clock, no interrupt */
        start = systick[2];
        for (i = 0; i < HC_SELFTEST_N; ++i) {
            sink += hc_policy_act(hc_selftest_obs[i], out);
        }
        end = systick[2];
        {
            char *p = hc_put_str(line, "selftest: ");
            p = hc_put_u32(p, (uint32_t)HC_SELFTEST_N);
            p = hc_put_str(p, " calls took ");
            p = hc_put_u32(p, (start - end) & 0x00ffffffu);
            p = hc_put_str(p, " systick ticks\n");
            *p = '\0';
            hc_write(line);
        }
        (void)sink;
    }
#endif
    {
        char *p = hc_put_str(line, "selftest: ");
        p = hc_put_u32(p, passed);
        p = hc_put_str(p, " passed, ");
        p = hc_put_u32(p, failed);
        p = hc_put_str(p, " failed, ");
        p = hc_put_u32(p, exact);
        p = hc_put_str(p, " bit-exact\n");
        *p = '\0';
        hc_write(line);
    }
    return failed != 0u;
}
