/*
 * dsp_main.c - the gate's layer kernels of hc_runtime_q.h on an emulated board, against numpy, for
 * tests/test_int8_dsp.py. dsp_cases.h (written by the test) holds HC_DC_N random layer pairs of
 * every shape class (widths with and without a tail of n % 4, one row or many, weights at +-127,
 * inputs at -32768 and 32767, accumulators that push the requantised value past 32767 and below 0,
 * shifts 0 to 31, multipliers from 0 to 2^31 - 1) and, for each, what hcexport/quant/scheme.py
 * computes:
 *
 *   logits  = requantize(b1 + w1 h, m1, e1)   (int32, in order)
 *   h       = clamp(requantize(b0 + w0 x, m0, e0), 0, 32767)
 *
 * The board runs them as the generated gate does, hc_q_gate_relu (the observation's layer,
 * hidden = 0) then hc_q_gate_logits (hidden = 1, reading the hidden layer's own layout), and also
 * hc_q_gate_logits straight on x (hidden = 0): on a core with __ARM_FEATURE_DSP the SMLAD path,
 * elsewhere (or with -DHC_Q_PORTABLE) the portable C. It prints the first differences, then
 *     dsp: N cases, M differ, path P
 * (P: dsp or portable) and exits 0 only if M == 0.
 */
#include <stdint.h>
#include <stddef.h>

#include "hc_runtime_q.h"
#include "dsp_cases.h"

void hc_write(const char *text);  /* startup.c: semihosting SYS_WRITE0 */
int main(void);

static char *put_str(char *p, const char *s)
{
    while (*s != '\0') {
        *p++ = *s++;
    }
    return p;
}

static char *put_int(char *p, int32_t v)
{
    char digits[10];
    uint32_t u = v < 0 ? 0u - (uint32_t)v : (uint32_t)v;
    int n = 0;
    if (v < 0) {
        *p++ = '-';
    }
    do {
        digits[n++] = (char)('0' + (char)(u % 10u));
        u /= 10u;
    } while (u != 0u);
    while (n > 0) {
        *p++ = digits[--n];
    }
    return p;
}

static uint32_t differ = 0u;

static void check(int c, const char *what, int j, int32_t got, int32_t want)
{
    char line[160], *p;
    if (got == want) {
        return;
    }
    if (differ < 8u) {
        p = put_str(line, "differ: case ");
        p = put_int(p, c);
        p = put_str(p, " ");
        p = put_str(p, what);
        p = put_str(p, "[");
        p = put_int(p, j);
        p = put_str(p, "] got ");
        p = put_int(p, got);
        p = put_str(p, " want ");
        p = put_int(p, want);
        p = put_str(p, "\n");
        *p = '\0';
        hc_write(line);
    }
    ++differ;
}

int main(void)
{
    char line[96], *p;
    int c, j;
    for (c = 0; c < HC_DC_N; ++c) {
        const hc_dc_case *k = &hc_dc_cases[c];
        int16_t h[HC_DC_MAX];
        int32_t z[HC_DC_MAX];
        /* The observation's layer, then a layer on the hidden output (the generated gate's order). */
        hc_q_gate_relu(k->in, k->mid, k->w0, k->b0, k->m0, k->e0, k->stride0, 0, k->x, h);
        hc_q_gate_logits(k->mid, k->out, k->w1, k->b1, k->m1, k->e1, k->stride1, 1, h, z);
        for (j = 0; j < (int)k->out; ++j) {
            check(c, "logits after the hidden layer", j, z[j], k->logits[j]);
        }
        /* One layer, straight on the observation. */
        hc_q_gate_logits(k->in, k->mid, k->w0, k->b0, k->m0, k->e0, k->stride0, 0, k->x, z);
        for (j = 0; j < (int)k->mid; ++j) {
            check(c, "logits of the first layer", j, z[j], k->direct[j]);
        }
    }
    p = put_str(line, "dsp: ");
    p = put_int(p, HC_DC_N);
    p = put_str(p, " cases, ");
    p = put_int(p, (int32_t)differ);
    p = put_str(p, HC_Q_DSP ? " differ, path dsp\n" : " differ, path portable\n");
    *p = '\0';
    hc_write(line);
    return differ != 0u;
}
