/*
 * hc_runtime.h - the arithmetic of an hcexport controller (hand-written, unit-tested).
 *
 * A generated NAME.h holds the policy's constants and thin glue; every loop that does
 * arithmetic lives here, so it is written and tested once (c_runtime/tests/test_hc_runtime.c).
 *
 * Rules kept by every kernel:
 *   - C99, no allocation, no I/O, no global state: each kernel works on the caller's buffers.
 *   - Sizes are parameters, but the generated code passes compile-time constants, so after
 *     inlining every loop bound is a constant (no data-dependent loop).
 *   - float32 arithmetic only (float literals carry an f suffix, tanhf not tanh), so nothing is
 *     silently promoted to double.
 *   - No sum is reordered. hc_dense runs in "axpy" order: y = b, then for each input i,
 *     y += W^T[i] * x[i]. Each output is still accumulated in input order (the same rounding as
 *     a sequential dot product), but the inner loop runs over independent outputs, so compilers
 *     vectorise it at plain -O2 without -ffast-math (a row-major dot product would need
 *     reassociation to vectorise).
 *   - Non-finite values are found by testing the float's bits as an integer, which keeps
 *     working under -ffast-math / -ffinite-math-only, where isnan() may be folded to 0.
 */
#ifndef HC_RUNTIME_H
#define HC_RUNTIME_H

#include <stdint.h>
#include <stddef.h>
#include <math.h>

/* The bit tests below assume IEEE-754 binary32 floats; refuse to build otherwise. */
typedef char hc_float_must_be_32_bits[(sizeof(float) == sizeof(uint32_t)) ? 1 : -1];

/* C99's restrict; C++ has none, so there it is the compilers' own spelling (or nothing). */
#ifndef HC_RESTRICT
#  if !defined(__cplusplus)
#    define HC_RESTRICT restrict
#  elif defined(__GNUC__) || defined(__clang__)
#    define HC_RESTRICT __restrict__
#  elif defined(_MSC_VER)
#    define HC_RESTRICT __restrict
#  else
#    define HC_RESTRICT
#  endif
#endif

#if defined(__GNUC__)
#define HC_INLINE static inline __attribute__((always_inline))
#else
#define HC_INLINE static inline
#endif

/* The bits of a float, through a union (well defined in C99 TC3 and C11, 6.5.2.3). */
HC_INLINE uint32_t hc_float_bits(float x)
{
    union { float f; uint32_t u; } v;
    v.f = x;
    return v.u;
}

/* 1 when x is NaN or +-Inf: all exponent bits set. */
HC_INLINE int hc_is_nonfinite(float x)
{
    return (hc_float_bits(x) & 0x7f800000u) == 0x7f800000u;
}

/* 1 when any of x[0..n) is NaN or +-Inf. Scans all n elements (no early exit). */
HC_INLINE int hc_any_nonfinite(size_t n, const float *HC_RESTRICT x)
{
    uint32_t bad = 0u;
    size_t i;
    for (i = 0; i < n; ++i) {
        bad |= (uint32_t)((hc_float_bits(x[i]) & 0x7f800000u) == 0x7f800000u);
    }
    return bad != 0u;
}

/*
 * y[j] = b[j] + sum_i wt[i * out_dim + j] * x[i], optionally followed by ReLU.
 * wt is the layer's weight TRANSPOSED, [in_dim][out_dim] row-major. x and y must not overlap.
 * ReLU keeps a NaN a NaN (y < 0 is false for NaN), as torch's relu does.
 */
HC_INLINE void hc_dense(size_t in_dim, size_t out_dim, const float *HC_RESTRICT wt,
                        const float *HC_RESTRICT b, const float *HC_RESTRICT x, float *HC_RESTRICT y,
                        int relu)
{
    size_t i, j;
    for (j = 0; j < out_dim; ++j) {
        y[j] = b[j];
    }
    for (i = 0; i < in_dim; ++i) {
        const float xi = x[i];
        const float *HC_RESTRICT row = wt + i * out_dim;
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

/*
 * Index of the FIRST maximal element of x[0..n), n >= 1: strict '>' so a later equal value
 * never wins (torch.argmax, numpy.argmax and ONNX ArgMax with select_last_index=0 agree).
 * The caller has checked that x holds no NaN.
 */
HC_INLINE size_t hc_argmax_first(size_t n, const float *HC_RESTRICT x)
{
    size_t best = 0, i;
    float best_value = x[0];
    for (i = 1; i < n; ++i) {
        if (x[i] > best_value) {
            best_value = x[i];
            best = i;
        }
    }
    return best;
}

/* sum_i w[i] * x[i], accumulated in index order from 0.0f. */
HC_INLINE float hc_dot(size_t n, const float *HC_RESTRICT w, const float *HC_RESTRICT x)
{
    float s = 0.0f;
    size_t i;
    for (i = 0; i < n; ++i) {
        s += w[i] * x[i];
    }
    return s;
}

/* The action map low + (tanh(pre) + 1) / 2 * (high - low), in this order, in float32. */
HC_INLINE float hc_tanh_action(float pre, float low, float high)
{
    return low + (tanhf(pre) + 1.0f) / 2.0f * (high - low);
}

/* out[i] = w[i] * x[i] (the per-feature terms of one dot product). */
HC_INLINE void hc_mul(size_t n, const float *HC_RESTRICT w, const float *HC_RESTRICT x,
                      float *HC_RESTRICT out)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        out[i] = w[i] * x[i];
    }
}

/*
 * CRC-32 (IEEE 802.3: reflected, polynomial 0xEDB88320) of the bit patterns of x[0..n), each
 * float fed as its 4 bytes, least significant first, so the value is the same on little- and
 * big-endian cores. Continues from crc: start at 0xFFFFFFFF and finish with ^ 0xFFFFFFFF (then
 * it equals zlib.crc32 of the little-endian float32 bytes). Bitwise, no table: 32 rounds a float.
 */
HC_INLINE uint32_t hc_crc32_floats(uint32_t crc, size_t n, const float *x)
{
    size_t i;
    unsigned byte, bit;
    for (i = 0; i < n; ++i) {
        const uint32_t bits = hc_float_bits(x[i]);
        for (byte = 0u; byte < 4u; ++byte) {
            crc ^= (bits >> (8u * byte)) & 0xFFu;
            for (bit = 0u; bit < 8u; ++bit) {
                crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
            }
        }
    }
    return crc;
}

HC_INLINE void hc_copy(size_t n, const float *HC_RESTRICT src, float *HC_RESTRICT dst)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        dst[i] = src[i];
    }
}

HC_INLINE void hc_fill(size_t n, float value, float *HC_RESTRICT dst)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        dst[i] = value;
    }
}

#endif /* HC_RUNTIME_H */
