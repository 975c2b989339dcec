/*
 * quant_main.c - a generated integer controller (hc_policy.h) on an emulated Cortex-M, for
 * tests/test_quant.py and benchmarks/bench_quant.py; it reports through semihosting
 * (c_runtime/firmware/startup.c). quant_vectors.h (written by the test) holds
 * HC_QV_N observations and, for each, what the numpy reference (hcexport/quant/scheme.py)
 * returns.
 *
 *   (default)        hc_policy_act_q on every vector, compared bit for bit: one line for each
 *                    of the first 8 differences, then
 *                        quant: N vectors, M differ, first I, crc C
 *                    (C: CRC-32 of every k as int32 and action_q as int16, little-endian, as
 *                    zlib.crc32 computes it). Exit status 0 only if M == 0. It calls no float
 *                    code, so the linked firmware holds none (the test checks its symbols).
 *   -DHC_Q_LOGITS    also hc_policy_logits_q on every vector: its int32 logits must be
 *                    hc_qv_logits (the gate's every output bit, not only the k it chooses).
 *   -DHC_Q_EDGES     also hc_policy_act on hc_qv_obs_f (float observations): k and the float
 *                    action bits must be hc_qv_k_f and hc_qv_action_f. Its firmware does hold
 *                    soft-float routines: the positive control of that check.
 *   -DHC_Q_COUNT     SysTick ticks of each hc_policy_act_q call (with -DHC_Q_FLOAT: of each
 *                    hc_policy_act call on the float observations, which builds with the float
 *                    header of `hcexport compile` as well as with this one) and of 65,536 nops:
 *                        calibration: 65536 nops T ticks
 *                        count: N calls, min A, max B, total C ticks
 *                    Under QEMU's -icount shift=0, ticks count instructions.
 */
#include <stdint.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include "quant_vectors.h"

void hc_write(const char *text);  /* startup.c: semihosting SYS_WRITE0 */
int main(void);

static char *put_u32(char *p, uint32_t v)
{
    char digits[10];
    int n = 0;
    do {
        digits[n++] = (char)('0' + (char)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (n > 0) {
        *p++ = digits[--n];
    }
    return p;
}

static char *put_str(char *p, const char *s)
{
    while (*s != '\0') {
        *p++ = *s++;
    }
    return p;
}

static void put_line(char *line, char *end)
{
    *end++ = '\n';
    *end = '\0';
    hc_write(line);
}

#if defined(HC_Q_COUNT)

/* 8192 nops in one function of its own (as tanh_main.c). */
__attribute__((noinline)) static void nops(void)
{
    __asm__ volatile(".rept 8192\n\tnop\n\t.endr");
}

static volatile uint32_t *const systick = (volatile uint32_t *)0xE000E010u; /* CSR, RVR, CVR */

/* Each step is called through a volatile function pointer: a real call the compiler can
 * neither inline nor move across the SysTick reads (it might touch any volatile object). */
#if defined(HC_Q_FLOAT)
static int (*volatile step)(const float *, float *) = hc_policy_act;
#else
static int (*volatile step)(const int16_t *, int16_t *) = hc_policy_act_q;
#endif

int main(void)
{
    char line[128], *p;
    uint32_t start, end, t, lo = 0xffffffffu, hi = 0u, total = 0u;
    int i;
    systick[1] = 0x00ffffffu;
    systick[2] = 0u;
    systick[0] = 5u;  /* enable, processor clock, no interrupt */
    start = systick[2];
    for (i = 0; i < 8; ++i) {
        nops();
    }
    end = systick[2];
    p = put_str(line, "calibration: 65536 nops ");
    p = put_u32(p, (start - end) & 0x00ffffffu);
    put_line(line, put_str(p, " ticks"));
    for (i = 0; i < HC_QV_N; ++i) {
#if defined(HC_Q_FLOAT)
        float action[HC_POLICY_ACT_DIM];
        start = systick[2];
        (void)step(hc_qv_obs_f[i], action);
#else
        int16_t action_q[HC_POLICY_ACT_DIM];
        start = systick[2];
        (void)step(hc_qv_obs[i], action_q);
#endif
        end = systick[2];
        t = (start - end) & 0x00ffffffu;
        lo = t < lo ? t : lo;
        hi = t > hi ? t : hi;
        total += t;
    }
    p = put_str(line, "count: ");
    p = put_u32(p, (uint32_t)HC_QV_N);
    p = put_str(p, " calls, min ");
    p = put_u32(p, lo);
    p = put_str(p, ", max ");
    p = put_u32(p, hi);
    p = put_str(p, ", total ");
    p = put_u32(p, total);
    put_line(line, put_str(p, " ticks"));
    return 0;
}

#else

static char *put_int(char *p, int32_t v)
{
    if (v < 0) {
        *p++ = '-';
        return put_u32(p, 0u - (uint32_t)v);
    }
    return put_u32(p, (uint32_t)v);
}

static uint32_t crc32_bytes(uint32_t crc, const void *data, uint32_t n)
{
    const unsigned char *b = (const unsigned char *)data;
    uint32_t i;
    int bit;
    for (i = 0; i < n; ++i) {
        crc ^= b[i];
        for (bit = 0; bit < 8; ++bit) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return crc;
}

static uint32_t report_difference(uint32_t differ, int i, const char *what, int32_t got, int32_t want)
{
    char line[128], *p;
    if (differ < 8u) {
        p = put_str(line, "differ at ");
        p = put_int(p, i);
        p = put_str(p, ": ");
        p = put_str(p, what);
        p = put_str(p, " got ");
        p = put_int(p, got);
        p = put_str(p, " want ");
        put_line(line, put_int(p, want));
    }
    return differ + 1u;
}

int main(void)
{
    char line[128], *p;
    uint32_t crc = 0xffffffffu, differ = 0u;
    int32_t first = -1;
    int i, a;
    for (i = 0; i < HC_QV_N; ++i) {
        int16_t action_q[HC_POLICY_ACT_DIM];
        const int32_t k = hc_policy_act_q(hc_qv_obs[i], action_q);
        const uint32_t before = differ;
        crc = crc32_bytes(crc, &k, 4u);
        crc = crc32_bytes(crc, action_q, (uint32_t)sizeof action_q);
        if (k != hc_qv_k[i]) {
            differ = report_difference(differ, i, "k", k, hc_qv_k[i]);
        }
        for (a = 0; a < HC_POLICY_ACT_DIM; ++a) {
            if (action_q[a] != hc_qv_action[i][a]) {
                differ = report_difference(differ, i, "action_q", action_q[a], hc_qv_action[i][a]);
                break;
            }
        }
#if defined(HC_Q_LOGITS)
        {
            int32_t logits[HC_POLICY_NUM_SUBPOLICIES];
            (void)hc_policy_logits_q(hc_qv_obs[i], logits);
            for (a = 0; a < HC_POLICY_NUM_SUBPOLICIES; ++a) {
                if (logits[a] != hc_qv_logits[i][a]) {
                    differ = report_difference(differ, i, "logit", logits[a], hc_qv_logits[i][a]);
                    break;
                }
            }
        }
#endif
#if defined(HC_Q_EDGES)
        {
            float action[HC_POLICY_ACT_DIM];
            const int32_t kf = hc_policy_act(hc_qv_obs_f[i], action);
            union { float f; uint32_t u; } v;
            if (kf != hc_qv_k_f[i]) {
                differ = report_difference(differ, i, "k of the float step", kf, hc_qv_k_f[i]);
            }
            for (a = 0; a < HC_POLICY_ACT_DIM; ++a) {
                v.f = action[a];
                if (v.u != hc_qv_action_f[i][a]) {
                    differ = report_difference(differ, i, "float action bits (low 31)", (int32_t)(v.u & 0x7fffffffu),
                                               (int32_t)(hc_qv_action_f[i][a] & 0x7fffffffu));
                    break;
                }
            }
        }
#endif
        if (differ != before && first < 0) {
            first = i;
        }
    }
    p = put_str(line, "quant: ");
    p = put_u32(p, (uint32_t)HC_QV_N);
    p = put_str(p, " vectors, ");
    p = put_u32(p, differ);
    p = put_str(p, " differ, first ");
    p = put_int(p, first);
    p = put_str(p, ", crc ");
    put_line(line, put_u32(p, crc ^ 0xffffffffu));
    return differ != 0u;
}

#endif
