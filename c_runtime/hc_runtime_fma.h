/*
 * hc_runtime_fma.h - the fused kernels of a header compiled with --fma (hand-written, tested
 * by tests/test_fma.py). It is shipped beside hc_runtime.h only in an --fma artifact and
 * includes it; the default header never includes this file, so its bits and bytes are those
 * of hc_runtime.h alone.
 *
 * hc_dense_fma, hc_dot_fma, hc_action_map_fma and hc_tanh_action_fma are hc_dense, hc_dot and
 * hc_action_map in the same order of operations, but every multiply-add of the gate's layers,
 * of the sub-policy's dot product and of the action map is one explicit fused multiply-add,
 * acc = fmaf(w, x, acc): the product and the sum rounded ONCE. Their bits are so defined as
 * fused, and are the same on every core whose FMA is in hardware (x86-64 with FMA3, AArch64,
 * Cortex-M4F/M7, RISC-V F: there GCC and clang make __builtin_fmaf one instruction, and define
 * __FP_FAST_FMAF). Elsewhere __builtin_fmaf calls the C library's fmaf, which C99 (7.12.13.1)
 * requires to round once too, in software, and slowly (hcexport firmware refuses a board
 * without a hardware FMA). hc_tanhf is the same in both headers: its compensated sums are
 * written for separate roundings, and keep them. An fmaf is never split back into a multiply
 * and an add, nor regrouped, so the fused steps need no barrier. A compiler without
 * __builtin_fmaf gets these kernels where its includer defines HC_FMAF (the --fma NAME.h does,
 * as <math.h>'s fmaf).
 */
#ifndef HC_RUNTIME_FMA_H
#define HC_RUNTIME_FMA_H

#include "hc_runtime.h"

#if !defined(HC_FMAF) && defined(__GNUC__)
#  define HC_FMAF(a, b, c) __builtin_fmaf((a), (b), (c))
#endif
#if !defined(HC_FMAF)
#  error "hc_runtime_fma.h needs HC_FMAF: define it as C99's fmaf (after #include <math.h>)"
#endif

/* acc = fmaf(w, x, acc): HC_MAC_* with the multiply and the add fused (one rounding). */
#define HC_MAC_FMA(T, acc, w, x) { (acc) = HC_FMAF((w), (x), (acc)); }

/*
 * The gate's dense layer, fused: hc_dense's panels, blocks and order. Where the build's vectors
 * (HC_VECTOR_BYTES) have a fused multiply-add instruction, its accumulators are those vectors
 * and each lane is one fmaf (the lanes are independent outputs: the same bits as the scalar
 * kernel): x86-64 with FMA3 (-mfma, -march=haswell or later: VFMADD...PS on 16 and 32 bytes)
 * or AVX-512F with FMA3 (64), and AArch64's NEON (FMLA), through the compilers' own builtins (GCC's and
 * clang's x86 names are the same) and <arm_neon.h>. Elsewhere (Cortex-M, RISC-V, x86-64
 * without -mfma) one float per accumulator. -DHC_FMA_VECTORS=0 forces the scalar kernel.
 */
#if !defined(HC_FMA_VECTORS)
#  if defined(__GNUC__) && HC_VECTOR_BYTES == 64 && defined(__AVX512F__) && defined(__FMA__)
#    define HC_FMA_VECTORS 1
#  elif defined(__GNUC__) && (HC_VECTOR_BYTES == 16 || HC_VECTOR_BYTES == 32) && defined(__FMA__) && \
        (defined(__x86_64__) || defined(__i386__))
#    define HC_FMA_VECTORS 1
#  elif defined(__GNUC__) && HC_VECTOR_BYTES == 16 && defined(__aarch64__) && defined(__ARM_NEON)
#    define HC_FMA_VECTORS 1
#  else
#    define HC_FMA_VECTORS 0
#  endif
#endif

#if HC_FMA_VECTORS && defined(__aarch64__)
#  include <arm_neon.h>
/* acc = fma(w, x, acc) in each of 4 lanes: FMLA. */
#  define HC_MAC_FMA_V4(T, acc, w, x) \
    { (acc) = (T)vfmaq_f32((float32x4_t)(acc), (float32x4_t)(w), vdupq_n_f32(x)); }
#elif HC_FMA_VECTORS
typedef float hc_fma_v4sf __attribute__((vector_size(16)));
typedef float hc_fma_v8sf __attribute__((vector_size(32)));
#  define HC_MAC_FMA_V4(T, acc, w, x) \
    { (acc) = (T)__builtin_ia32_vfmaddps((hc_fma_v4sf)(w), __extension__ (hc_fma_v4sf){(x), (x), (x), (x)}, (hc_fma_v4sf)(acc)); }
#  if HC_VECTOR_BYTES >= 32
#    define HC_MAC_FMA_V8(T, acc, w, x) { const float x_ = (x);                                         \
        (acc) = (T)__builtin_ia32_vfmaddps256((hc_fma_v8sf)(w), __extension__ (hc_fma_v8sf){x_, x_, x_, x_, x_, x_, x_, x_}, \
                                              (hc_fma_v8sf)(acc)); }
#  endif
#  if HC_VECTOR_BYTES == 64
typedef float hc_fma_v16sf __attribute__((vector_size(64)));
#    if defined(__clang__)
#      define HC_FMA_ALL_LANES ((unsigned short)0xffffu)  /* the write mask: every lane */
#    else
#      define HC_FMA_ALL_LANES ((short)-1)               /* GCC's builtin takes it as a signed HImode */
#    endif
#    define HC_MAC_FMA_V16(T, acc, w, x) { const float x_ = (x);                                       \
        (acc) = (T)__builtin_ia32_vfmaddps512_mask((hc_fma_v16sf)(w), __extension__ (hc_fma_v16sf){x_, x_, x_, x_, x_, x_, x_, \
                    x_, x_, x_, x_, x_, x_, x_, x_, x_}, (hc_fma_v16sf)(acc), HC_FMA_ALL_LANES, 4); }
#  endif
#endif

#if HC_FMA_VECTORS && HC_VECTOR_BYTES == 16
HC_DEFINE_DENSE_BLOCK(hc_dense_block_fma_v4, , hc_v4f, hc_v4fu, 4, HC_RELU_V4, HC_MAC_FMA_V4)
HC_DEFINE_DENSE(hc_dense_fma, , hc_dense_block_fma_v4, 4, HC_NACC, hc_dense_block_fma_v4, 4, 16, hc_dense_block_fma_v4, 4,
                HC_MAC_FMA, 1)
#elif HC_FMA_VECTORS && HC_VECTOR_BYTES == 32
HC_DEFINE_DENSE_BLOCK(hc_dense_block_fma_v8, , hc_v8f, hc_v8fu, 8, HC_RELU_V8, HC_MAC_FMA_V8)
HC_DEFINE_DENSE(hc_dense_fma, , hc_dense_block_fma_v8, 8, HC_NACC, hc_dense_block_fma_v8, 8, 16, hc_dense_block_fma_v8, 8,
                HC_MAC_FMA, 1)
#elif HC_FMA_VECTORS && HC_VECTOR_BYTES == 64
HC_DEFINE_DENSE_BLOCK(hc_dense_block_fma_v16, , hc_v16f, hc_v16fu, 16, HC_RELU_V16, HC_MAC_FMA_V16)
HC_DEFINE_DENSE_BLOCK(hc_dense_block_fma_v8, , hc_v8f, hc_v8fu, 8, HC_RELU_V8, HC_MAC_FMA_V8)
HC_DEFINE_DENSE(hc_dense_fma, , hc_dense_block_fma_v16, 16, HC_NACC, hc_dense_block_fma_v8, 8, 8, hc_dense_block_fma_v8, 8,
                HC_MAC_FMA, 1)
#else
/* one float per accumulator (a compiler may still vectorise the block of scalars) */
HC_DEFINE_DENSE_BLOCK(hc_dense_block_fma, , float, float, 1, HC_RELU_SCALAR, HC_MAC_FMA)
HC_DEFINE_DENSE(hc_dense_fma, , hc_dense_block_fma, 1, HC_NACC, hc_dense_block_fma, 1, 16, hc_dense_block_fma, 1,
                HC_MAC_FMA, 0)
#endif

/* hc_dot with every multiply-add fused: s = fmaf(w[i], x[i], s) from 0.0f, in index order. */
HC_INLINE float hc_dot_fma(size_t n, const float *HC_RESTRICT w, const float *HC_RESTRICT x)
{
    float s = 0.0f;
    size_t i;
    for (i = 0; i < n; ++i) {
        s = HC_FMAF(w[i], x[i], s);
    }
    return s;
}

/* hc_action_map with its one multiply-add fused: fmaf((t + 1) / 2, high - low, low). */
HC_INLINE float hc_action_map_fma(float t, float low, float high)
{
    float u = t + 1.0f, d = high - low;
    HC_KEEP_F(u)
    u = u / 2.0f;
    HC_KEEP_F(u)
    HC_KEEP_F(d)
    return HC_FMAF(u, d, low);
}

HC_INLINE float hc_tanh_action_fma(float pre, float low, float high)
{
    return hc_action_map_fma(hc_tanhf(pre), low, high);
}

#endif /* HC_RUNTIME_FMA_H */
