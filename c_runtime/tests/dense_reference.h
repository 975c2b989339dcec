/*
 * The dense kernel of hcexport 0.x before register blocking (c_runtime/hc_runtime.h at commit
 * f5a5b7a), kept as the reference the blocked hc_dense must match bit for bit: y = b, then for
 * each input i in ascending order, y += W^T[i] * x[i], with the partial sums in memory.
 * wt is [in_dim][out_dim] row-major (W transposed). Used by tests/test_c_runtime.py only.
 */
#ifndef HC_DENSE_REFERENCE_H
#define HC_DENSE_REFERENCE_H

#include <stddef.h>

static void hc_dense_reference(size_t in_dim, size_t out_dim, const float *wt, const float *b,
                               const float *x, float *y, int relu)
{
    size_t i, j;
    for (j = 0; j < out_dim; ++j) {
        y[j] = b[j];
    }
    for (i = 0; i < in_dim; ++i) {
        const float xi = x[i];
        const float *row = wt + i * out_dim;
        for (j = 0; j < out_dim; ++j) {
            y[j] += row[j] * xi;
        }
    }
    if (relu) {
        for (j = 0; j < out_dim; ++j) {
            y[j] = (y[j] < 0.0f) ? 0.0f : y[j];
        }
    }
}

#endif /* HC_DENSE_REFERENCE_H */
