/*
 * The register-blocked hc_dense (hc_runtime.h) against the axpy kernel it replaced
 * (dense_reference.h), bit for bit, on one layer of compile-time size IN_DIM -> OUT_DIM
 * (-DIN_DIM=.. -DOUT_DIM=.. -DRELU=0|1). Built and run by tests/test_c_runtime.py.
 *
 * argv[1] is a file of float32: W^T [IN][OUT] (the reference's layout), the same weights in the
 * generator's panel layout [IN * OUT], the bias [OUT], then observations [n][IN] to the end.
 * Prints "N inputs, M differ" and, for the first difference, where and both bit patterns. Two
 * NaNs count as equal whatever their payloads (a compiler may commute an add, which changes
 * which NaN survives and nothing else); every other value must match in all 32 bits.
 */
#include <stdio.h>
#include <stdlib.h>

#include "../hc_runtime.h"
#include "dense_reference.h"

#if !defined(IN_DIM) || !defined(OUT_DIM) || !defined(RELU)
#error "define IN_DIM, OUT_DIM and RELU"
#endif

static int same(float a, float b)
{
    const uint32_t ua = hc_float_bits(a), ub = hc_float_bits(b);
    const int nan_a = (ua & 0x7fffffffu) > 0x7f800000u, nan_b = (ub & 0x7fffffffu) > 0x7f800000u;
    return (nan_a && nan_b) || ua == ub;
}

#if defined(PLANT_REVERSED_INPUTS) || defined(PLANT_BIAS_LAST)
/* Planted faults for tests/test_c_runtime.py: the same sums in another order must be caught. */
static void hc_dense_planted(size_t in_dim, size_t out_dim, const float *wt, const float *b, const float *x,
                             float *y, int relu)
{
    size_t i, j;
    for (j = 0; j < out_dim; ++j) {
        y[j] = 0.0f;
    }
    for (i = 0; i < in_dim; ++i) {
#ifdef PLANT_REVERSED_INPUTS
        const size_t ii = in_dim - 1 - i;
#else
        const size_t ii = i;
#endif
        for (j = 0; j < out_dim; ++j) {
            y[j] += wt[ii * out_dim + j] * x[ii];
        }
    }
    for (j = 0; j < out_dim; ++j) {
#ifdef PLANT_REVERSED_INPUTS
        y[j] = b[j] + y[j];   /* 0 + ... then bias: reversed inputs dominate the difference */
#else
        y[j] = y[j] + b[j];   /* the bias added last */
#endif
        y[j] = (relu && y[j] < 0.0f) ? 0.0f : y[j];
    }
}
#define hc_dense(in, out, wp, b, x, y, relu) hc_dense_planted(in, out, wt, b, x, y, relu)
#endif

static float wt[IN_DIM * OUT_DIM], wp[IN_DIM * OUT_DIM], bias[OUT_DIM], x[IN_DIM];

int main(int argc, char **argv)
{
    FILE *f;
    float y_ref[OUT_DIM], y_new[OUT_DIM];
    long n = 0, bad = 0;
    size_t j;
    if (argc != 2 || (f = fopen(argv[1], "rb")) == NULL) {
        return 2;
    }
    if (fread(wt, sizeof wt, 1, f) != 1 || fread(wp, sizeof wp, 1, f) != 1 || fread(bias, sizeof bias, 1, f) != 1) {
        return 2;
    }
    while (fread(x, sizeof x, 1, f) == 1) {
        hc_dense_reference(IN_DIM, OUT_DIM, wt, bias, x, y_ref, RELU);
        hc_dense(IN_DIM, OUT_DIM, wp, bias, x, y_new, RELU);
        for (j = 0; j < OUT_DIM; ++j) {
            if (!same(y_ref[j], y_new[j])) {
                if (bad == 0) {
                    printf("first difference: input %ld, output %lu: reference 0x%08lx, blocked 0x%08lx\n", n,
                           (unsigned long)j, (unsigned long)hc_float_bits(y_ref[j]),
                           (unsigned long)hc_float_bits(y_new[j]));
                }
                ++bad;
                break;
            }
        }
        ++n;
    }
    fclose(f);
    printf("%ld inputs, %ld differ\n", n, bad);
    return bad != 0;
}
