/*
 * tanh_main.c - hc_tanhf (hc_runtime.h) on the emulated Cortex-M, reporting through
 * semihosting (startup.c). Built by tests/test_tanh.py and benchmarks/tanh_cortex_m.py in one
 * of three modes:
 *
 *   (default)        for each input of tanh_vectors.h (generated: HC_TANH_N, hc_tanh_in[] and
 *                    hc_tanh_want[], the host build's output bits) compare the bits; print one
 *                    "tanh: differ at ..." line for each of the first 8 differences, then
 *                        tanh: N inputs, crc C, M differ, first I
 *                    with C the CRC-32 (zlib.crc32) of the target's output floats and I the
 *                    index of the first difference (-1 if none). Exit status 0 only if M == 0.
 *   -DHC_TANH_ACTION a minimal firmware: one hc_tanh_action call (hc_action_map of the C
 *                    library's tanhf with -DHC_TANH_LIBM too, as a --tanh libm header calls it),
 *                    to see what the tanh pulls in from the C library.
 *   -DHC_TANH_COUNT  SysTick ticks of HC_TANH_REPEAT calls of hc_tanhf, of the C library's
 *                    tanhf and of an empty function, for each input of tanh_vectors.h, and of
 *                    8 x 8192 nops: under QEMU's -icount, ticks count instructions.
 */
#include <stdint.h>

#include "hc_runtime.h"

void hc_write(const char *text);  /* startup.c: semihosting SYS_WRITE0 */
int main(void);

/* Appends the decimal (or 8-digit hex) form of v at p; returns the new end. */
static char *put_u32(char *p, uint32_t v, int hex)
{
    char digits[10];
    int n = 0;
    do {
        digits[n++] = "0123456789abcdef"[hex ? v % 16u : v % 10u];
        v = hex ? v / 16u : v / 10u;
    } while (v != 0u || (hex && n < 8));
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

#if defined(HC_TANH_ACTION)

#if defined(HC_TANH_LIBM)
#include <math.h>
#endif

int main(void)
{
    char line[64], *p;
    const float pre = hc_keep(0.5f);  /* unknown to the compiler: the call is not folded away */
    float action;
#if defined(HC_TANH_LIBM)
    action = hc_action_map(tanhf(pre), -1.0f, 1.0f);
#else
    action = hc_tanh_action(pre, -1.0f, 1.0f);
#endif
    p = put_str(line, "tanh action: ");
    p = put_u32(p, hc_float_bits(action), 1);
    p = put_str(p, "\n");
    *p = '\0';
    hc_write(line);
    return 0;
}

#elif defined(HC_TANH_COUNT)

#include <math.h>

#include "tanh_vectors.h"

#ifndef HC_TANH_REPEAT
#define HC_TANH_REPEAT 256
#endif

typedef float (*unary_t)(float);

/* noinline: each call is a real call, timed the same way for the three functions. */
__attribute__((noinline)) static float builtin(float x)
{
    return hc_tanhf(x);
}

__attribute__((noinline)) static float libm(float x)
{
    return tanhf(x);
}

__attribute__((noinline)) static float empty(float x)
{
    return x;
}

/* 8192 nops in one function of its own: no branch or literal pool has to reach across them. */
__attribute__((noinline)) static void nops(void)
{
    __asm__ volatile(".rept 8192\n\tnop\n\t.endr");
}

static volatile uint32_t *const systick = (volatile uint32_t *)0xE000E010u; /* CSR, RVR, CVR */

/* SysTick ticks of HC_TANH_REPEAT calls of f(x); the counter runs down, 24 bits. */
static uint32_t ticks(unary_t f, float x)
{
    volatile float in = x, out;
    uint32_t start, end;
    int r;
    start = systick[2];
    for (r = 0; r < HC_TANH_REPEAT; ++r) {
        out = f(in);
    }
    end = systick[2];
    (void)out;
    return (start - end) & 0x00ffffffu;
}

int main(void)
{
    char line[96], *p;
    uint32_t start, end;
    int i;
    systick[1] = 0x00ffffffu;  /* reload: the 24-bit maximum */
    systick[2] = 0u;           /* any write clears the current value */
    systick[0] = 5u;           /* enable, processor clock, no interrupt */
    start = systick[2];
    for (i = 0; i < 8; ++i) {
        nops();
    }
    end = systick[2];
    p = put_str(line, "calibration: 65536 nops ");
    p = put_u32(p, (start - end) & 0x00ffffffu, 0);
    p = put_str(p, " ticks\n");
    *p = '\0';
    hc_write(line);
    for (i = 0; i < HC_TANH_N; ++i) {
        const float x = hc_bits_float(hc_tanh_in[i]);
        p = put_str(line, "count ");
        p = put_u32(p, hc_tanh_in[i], 1);
        p = put_str(p, " ");
        p = put_u32(p, ticks(builtin, x), 0);
        p = put_str(p, " ");
        p = put_u32(p, ticks(libm, x), 0);
        p = put_str(p, " ");
        p = put_u32(p, ticks(empty, x), 0);
        p = put_str(p, "\n");
        *p = '\0';
        hc_write(line);
    }
    return 0;
}

#else

#include "tanh_vectors.h"

int main(void)
{
    char line[96], *p;
    uint32_t crc = 0xFFFFFFFFu, differ = 0u, first = 0xFFFFFFFFu;
    int i;
    for (i = 0; i < HC_TANH_N; ++i) {
        const float y = hc_tanhf(hc_bits_float(hc_tanh_in[i]));
        const uint32_t got = hc_float_bits(y);
        crc = hc_crc32_floats(crc, 1u, &y);
        if (got != hc_tanh_want[i]) {
            if (differ < 8u) {
                p = put_str(line, "tanh: differ at ");
                p = put_u32(p, (uint32_t)i, 0);
                p = put_str(p, ": input ");
                p = put_u32(p, hc_tanh_in[i], 1);
                p = put_str(p, " got ");
                p = put_u32(p, got, 1);
                p = put_str(p, " host ");
                p = put_u32(p, hc_tanh_want[i], 1);
                p = put_str(p, "\n");
                *p = '\0';
                hc_write(line);
            }
            if (differ == 0u) {
                first = (uint32_t)i;
            }
            differ++;
        }
    }
    p = put_str(line, "tanh: ");
    p = put_u32(p, (uint32_t)HC_TANH_N, 0);
    p = put_str(p, " inputs, crc ");
    p = put_u32(p, crc ^ 0xFFFFFFFFu, 1);
    p = put_str(p, ", ");
    p = put_u32(p, differ, 0);
    p = put_str(p, " differ, first ");
    p = differ == 0u ? put_str(p, "-1") : put_u32(p, first, 0);
    p = put_str(p, "\n");
    *p = '\0';
    hc_write(line);
    return differ != 0u;
}

#endif
