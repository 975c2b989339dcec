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
 *   - float32 arithmetic only (float literals carry an f suffix), so nothing is silently
 *     promoted to double. tanh is this file's own hc_tanhf (no libm, no errno); the C library's
 *     tanhf, never tanh, is called only by hc_tanh_action_libm, for builds that ask for it.
 *   - Multiply-adds are never fused where it would change bits: hc_tanhf guards itself against
 *     contraction and -ffast-math (hc_keep); the other kernels need -ffp-contract=off, which
 *     hcexport passes, because GCC in its GNU modes fuses across statements by default.
 *   - No sum is reordered. hc_dense sums each output from its bias, inputs in ascending order
 *     (the rounding of a sequential dot product), but keeps a block of independent outputs in
 *     registers across the input loop, so it vectorises over outputs, without -ffast-math, at
 *     plain -O2 (a row-major dot product would need reassociation to vectorise).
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
 * The gate's dense layers, register-blocked.
 *
 * y[j] = b[j] + sum_i W[j][i] * x[i], optionally followed by ReLU, with each output summed in
 * exactly one order: from its bias, then inputs in ascending order i = 0, 1, ..., one multiply
 * and one add each (the same rounding as y = b; for i: y += W^T[i] * x[i], the "axpy" order of
 * earlier versions, bit for bit; -ffp-contract=off keeps the multiply and the add apart).
 *
 * What changed is only where the partial sums live: a block of outputs is held in local
 * variables (registers) across the WHOLE input loop and stored once at the end, instead of
 * being loaded and stored back for every input. The weights are laid out for that by the
 * generator (hcexport/targets/c/generate.py, panel_layout), in "panels" of HC_PANEL outputs:
 *
 *   wp = [panel 0: W^T[0][0..16), W^T[1][0..16), ..., W^T[in-1][0..16)]
 *        [panel 1: W^T[0][16..32), ...] ...
 *        [tail:    W^T[0][full..out), ..., W^T[in-1][full..out)]    full = out - out % 16
 *
 * so a block reads each of its panels as one forward stream. The tail (out % 16 outputs) is
 * [in][out % 16] row-major; for out < 16 the whole layout is plain W^T, [in][out].
 *
 * A block is HC_NACC accumulators of HC_LANES floats. With GCC or clang and SIMD in the target
 * (SSE2: 16 bytes; AVX and AVX-512: 32, which measured faster than 64 on the bundled gate, whose
 * 8 logits would leave a 64-byte build scalar; NEON: 16) an accumulator is a GNU vector of
 * HC_VECTOR_BYTES bytes, whose
 * lanes are independent outputs: the same IEEE operations in the same order as scalar code, so
 * the same bits from every width and every compiler (tests/test_c_runtime.py compares the
 * blocked kernel with the axpy one, c_runtime/tests/dense_reference.h, bit for bit). Elsewhere
 * (Cortex-M, MSVC) an accumulator is one float. -DHC_VECTOR_BYTES=0, 16, 32 or 64 and
 * -DHC_NACC=N (1, 2, 4, 8 or 16) override the choice.
 */
#define HC_PANEL 16

#ifndef HC_VECTOR_BYTES
#  if defined(__GNUC__) && defined(__AVX__)  /* AVX-512 too: 64-byte vectors leave 8-wide tails scalar */
#    define HC_VECTOR_BYTES 32
#  elif defined(__GNUC__) && (defined(__SSE2__) || defined(__ARM_NEON) || defined(__ARM_NEON__))
#    define HC_VECTOR_BYTES 16
#  else
#    define HC_VECTOR_BYTES 0
#  endif
#endif

#if HC_VECTOR_BYTES > 0
#  define HC_LANES (HC_VECTOR_BYTES / 4)
/* hc_vf is the accumulator; hc_vfu, the same vector at float alignment, is for loads and
 * stores (the tables and buffers are only float-aligned), and may alias float. */
typedef float hc_vf __attribute__((vector_size(HC_VECTOR_BYTES)));
typedef float hc_vfu __attribute__((vector_size(HC_VECTOR_BYTES), aligned(4), may_alias));
typedef int32_t hc_vi __attribute__((vector_size(HC_VECTOR_BYTES)));
#  define HC_VLOAD(p) (*(const hc_vfu *)(const void *)(p))
#  define HC_VSTORE(p, v) (*(hc_vfu *)(void *)(p) = (v))
/* ReLU of every lane, as the scalar (v < 0) ? 0 : v: the lanes where v < 0 (false for NaN and
 * for -0) are cleared to +0, all others keep their bits (NaN payloads and -0 included). */
#  define HC_RELU(v) ((hc_vf)((hc_vi)(v) & ~((v) < 0.0f)))
#else
#  define HC_LANES 1
typedef float hc_vf;
#  define HC_VLOAD(p) (*(p))
#  define HC_VSTORE(p, v) (*(p) = (v))
#  define HC_RELU(v) (((v) < 0.0f) ? 0.0f : (v))
#endif

/* 1: ReLU is applied to the accumulators before their store; 0: by a pass over y after the
 * blocks (the scalar build's way, whose emulated Cortex-M instruction counts the README quotes). */
#ifndef HC_RELU_IN_BLOCKS
#  define HC_RELU_IN_BLOCKS (HC_VECTOR_BYTES > 0)
#endif

/* Accumulators per block: half the register file (16 vector registers on x86 before AVX-512,
 * 32 with it and on NEON; a Cortex-M4F/M7 has 32 single-precision registers; soft float keeps
 * them in core registers, of which there are fewer). */
#ifndef HC_NACC
#  if defined(__AVX512F__) || defined(__aarch64__) || (HC_VECTOR_BYTES == 0 && !defined(__SOFTFP__))
#    define HC_NACC 16
#  else
#    define HC_NACC 8
#  endif
#endif

/* A block spans whole panels or lies inside one (so a power of two, at most 16 x 16 lanes). */
typedef char hc_block_shape_check[(HC_NACC >= 1 && HC_NACC <= 16 && HC_PANEL % HC_LANES == 0 &&
                                   ((HC_NACC * HC_LANES) % HC_PANEL == 0 ||
                                    HC_PANEL % (HC_NACC * HC_LANES) == 0)) ? 1 : -1];

/* Accumulator k's weight at input 0, from the block's first weight: accumulator k holds outputs
 * k*L .. k*L+L-1 of the block, in panel (k*L) / HC_PANEL at offset (k*L) % HC_PANEL. */
#define HC_ACC_OFFSET(k, pstride) ((((size_t)(k) * HC_LANES) / HC_PANEL) * (pstride) + \
                                   ((size_t)(k) * HC_LANES) % HC_PANEL)

/* Calls M(k) for k = 0..15; M tests k < nv itself, a constant once inlined. */
#define HC_EACH_ACC(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7) \
                       M(8) M(9) M(10) M(11) M(12) M(13) M(14) M(15)

/*
 * One block: nv <= HC_NACC accumulators, outputs y[0 .. nv*L), from b[0 .. nv*L). w is the
 * block's first weight; input i of accumulator k is at w[i * stride + HC_ACC_OFFSET(k, pstride)]
 * (stride HC_PANEL in whole panels, pstride = in_dim * HC_PANEL from one panel to the next; in
 * the tail, stride is the tail's width and every accumulator is in panel 0).
 */
HC_INLINE void hc_dense_block(size_t in_dim, size_t nv, size_t stride, size_t pstride,
                              const float *HC_RESTRICT w, const float *HC_RESTRICT b,
                              const float *HC_RESTRICT x, float *HC_RESTRICT y, int relu)
{
#define HC_STEP(k) if ((k) < nv) { a##k = a##k + HC_VLOAD(row + HC_ACC_OFFSET(k, pstride)) * xi; }
#define HC_STORE(k) if ((k) < nv) { HC_VSTORE(y + (k) * HC_LANES, relu ? HC_RELU(a##k) : a##k); }
    size_t i;
    /* Every accumulator starts from its bias (those past nv, never used, from a0's). */
    hc_vf a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15;
#define HC_INIT(k) a##k = a0; if ((k) < nv) { a##k = HC_VLOAD(b + (k) * HC_LANES); }
    a0 = HC_VLOAD(b);
    HC_INIT(1) HC_INIT(2) HC_INIT(3) HC_INIT(4) HC_INIT(5) HC_INIT(6) HC_INIT(7) HC_INIT(8)
    HC_INIT(9) HC_INIT(10) HC_INIT(11) HC_INIT(12) HC_INIT(13) HC_INIT(14) HC_INIT(15)
    for (i = 0; i < in_dim; ++i) {
        const float xi = x[i];
        const float *HC_RESTRICT row = w + i * stride;
        HC_EACH_ACC(HC_STEP)
    }
    HC_EACH_ACC(HC_STORE)
#undef HC_STEP
#undef HC_STORE
#undef HC_INIT
}

/*
 * y = W x + b (then ReLU if relu), W given as wp in the panel layout above. x and y must not
 * overlap. ReLU keeps a NaN a NaN (y < 0 is false for NaN), as torch's relu does, and -0 a -0.
 * With vectors it is applied to each block's accumulators before their one store (HC_RELU), not
 * by a pass over y afterwards (1.02x at -O2 on the bundled gate, README); max(y, 0), which gcc
 * makes of the pass under -ffinite-math-only -fno-signed-zeros, would give +0 for NaN and -0.
 */
HC_INLINE void hc_dense(size_t in_dim, size_t out_dim, const float *HC_RESTRICT wp,
                        const float *HC_RESTRICT b, const float *HC_RESTRICT x, float *HC_RESTRICT y,
                        int relu)
{
    const size_t full = out_dim - out_dim % HC_PANEL;  /* outputs in whole panels */
    const size_t group = (size_t)HC_NACC * HC_LANES;   /* outputs of a full block */
    const size_t pstride = in_dim * HC_PANEL;
    const size_t r = out_dim - full;                    /* the tail's width */
    const float *HC_RESTRICT tail = wp + full * in_dim;
    const size_t blocked = full - full % group;         /* outputs in full blocks */
    const int brelu = HC_RELU_IN_BLOCKS && relu;        /* ReLU in the blocks' stores */
    size_t o, rv, i, j;
    for (o = 0; o < blocked; o += group) {
        hc_dense_block(in_dim, HC_NACC, HC_PANEL, pstride, wp + (o / HC_PANEL) * pstride + o % HC_PANEL,
                       b + o, x, y + o, brelu);
    }
    o = blocked;
    if (o < full) {  /* fewer whole panels than a block */
        hc_dense_block(in_dim, (full - o) / HC_LANES, HC_PANEL, pstride, wp + (o / HC_PANEL) * pstride,
                       b + o, x, y + o, brelu);
    }
    rv = r - r % HC_LANES;  /* the tail's outputs that fill whole vectors */
    if (rv > 0) {
        hc_dense_block(in_dim, rv / HC_LANES, r, 0, tail, b + full, x, y + full, brelu);
    }
    if (rv < r) {  /* fewer than HC_LANES outputs left: the axpy order, in memory */
        for (j = full + rv; j < out_dim; ++j) {
            y[j] = b[j];
        }
        for (i = 0; i < in_dim; ++i) {
            const float xi = x[i];
            const float *HC_RESTRICT row = tail + i * r;
            for (j = rv; j < r; ++j) {
                y[full + j] += row[j] * xi;
            }
        }
    }
    if (relu) {  /* what the blocks did not do */
        for (j = brelu ? full + rv : 0; j < out_dim; ++j) {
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

/*
 * hc_keep(v) is v, but the compiler may assume nothing about how v was computed: an empty asm
 * statement takes v in a register and gives it back, and emits no instruction. hc_tanhf passes
 * every operation's result through it, so that no compiler can
 *   - fuse a product with the sum that uses it. ISO C allows that only inside one expression
 *     (and hc_tanhf writes each operation as its own statement), but GCC in its GNU modes
 *     (-std=gnu99, gnu11, ... and no -std: its default is -ffp-contract=fast) and any compiler
 *     given -ffp-contract=fast fuse ACROSS statements, on every core with an FMA (x86 with -mfma,
 *     Cortex-M4F/M7, AArch64). Tried, and not enough: #pragma STDC FP_CONTRACT OFF (GCC
 *     ignores it, and warns under -Wall), clang's #pragma clang fp contract(off) (ignored under
 *     -ffp-contract=fast) and GCC's optimize("fp-contract=off") attribute (lost once an
 *     always_inline function is inlined). The asm holds in all those builds;
 *   - reassociate or cancel terms under -ffast-math / -Ofast, which would turn the compensated
 *     sums below (the error term of a + b is b - ((a + b) - a)) into 0.
 * tests/test_tanh.py builds hc_tanhf with gcc, clang, g++ and clang++ at -O0 to -O3, in ISO and
 * GNU modes, with -ffp-contract=fast -mfma and with -Ofast, and for Cortex-M4F in GNU mode (VFMA)
 * and Cortex-M0, and compares the bits. A compiler without GNU inline asm gets no barrier: there
 * the bits are hc_tanhf's only if it does not contract across statements or reassociate (ISO C
 * does neither; with GCC-like options, -ffp-contract=off and no -ffast-math). The other kernels
 * in this file are not guarded: their bits need -ffp-contract=off whatever the compiler.
 */
HC_INLINE float hc_keep(float v)
{
#if defined(__GNUC__) && (defined(__SSE_MATH__) || defined(__x86_64__))
    __asm__("" : "+x"(v));
#elif defined(__GNUC__) && defined(__aarch64__)
    __asm__("" : "+w"(v));
#elif defined(__GNUC__) && defined(__arm__) && defined(__ARM_FP)
    __asm__("" : "+t"(v));  /* a VFP register */
#elif defined(__GNUC__) && defined(__arm__)
    __asm__("" : "+r"(v));  /* soft float: a core register */
#elif defined(__GNUC__)
    __asm__("" : "+m"(v));  /* other targets: through memory */
#endif
    return v;
}

/* The float whose bits are u (the inverse of hc_float_bits). */
HC_INLINE float hc_bits_float(uint32_t u)
{
    union { float f; uint32_t u; } v;
    v.u = u;
    return v.f;
}

/*
 * tanh in float32 arithmetic only: no libm, no errno, no table, no loop, and the same bits from
 * every compiler and core (see hc_keep). hc_tanhf(-x) is -hc_tanhf(x), bit for bit.
 *
 * Accuracy, over all 2^32 inputs (benchmarks/tanh_error.py, against a correctly rounded
 * reference): never more than 1 ulp from the correctly rounded float, and at most 0.615 ulp
 * from the exact tanh (at x = 0.520979941). 464,794 inputs are 1 ulp off: 0.18% of those with
 * 2^-12 <= |x| < 9.01, where the arithmetic happens, and none outside.
 *
 * With a = |x|:
 *   - a < 2^-12: tanh(a) = a - a^3/3 rounds to a (so subnormals and +-0 come back as they are).
 *   - a >= 0x1.205968p+3 (9.01091385) and +-Inf: 1. This is the first float whose tanh rounds
 *     to 1 (1 - tanh(a) <= 2^-25, half an ulp below 1).
 *   - NaN: returned quiet (bit 22 set), with its sign and payload.
 *   - a < 0.3: tanh(a) = a + a * s * Q(s), s = a^2, with Q a degree-4 fit of (tanh(a)/a - 1)/s.
 *     The tail a*s*Q is under 3% of a, so its rounding errors reach the result 30 times smaller.
 *   - otherwise tanh(a) = 1 - q, q = 2 / (e^2a + 1), with q kept to about 2^-30 relative:
 *       2a = k ln2 + rh + rl, k = round(2a / ln2): ln2 in two parts (Cody-Waite), rh exact;
 *       e^(rh + rl) - 1 = rh + tau, tau from a degree-5 fit of (e^r - 1 - r) / r^2;
 *       D = e^2a + 1 = 2^k + 1 + 2^k rh + 2^k tau, as an unevaluated sum Dh + Dl (two Fast2Sum);
 *       q0 = 2/Dh rounded to a multiple of 2^-12, so that 1 - q0 and q0 times each 12-bit half
 *       of Dh are exact, and 2 - q0 D with them; q = q0 + (2 - q0 D) / D;
 *       tanh(a) = (1 - q0) - (2 - q0 D) / D, rounded once, at the end.
 * Where floats are in hardware, both forms are evaluated for every input and one is selected, so
 * that the same instructions run whatever x is (on a Cortex-M4F, 109 a call for every
 * 2^-12 <= |x| < 9.01, 103 below, 111 above: benchmarks/tanh_cortex_m.py). Where floats are
 * emulated in software (__SOFTFP__: Cortex-M0, M3), whose routines take data-dependent time
 * anyway, both forms would cost 27% more in the exponential range and 4 times as much in the
 * polynomial one, so only the one needed is evaluated (and none for |x| < 2^-12 or >= 9.01):
 * the same operations, the same bits. Cortex-M0: 1,260 to 1,280 instructions a call for
 * 2^-12 <= |x| < 0.3, 4,330 to 4,790 up to 9.01, 24 to 34 outside; newlib's tanhf takes 3,060
 * to 4,350, and 19 for large |x|. -DHC_TANHF_BOTH_FORMS=0 or 1 chooses either way.
 */
#ifndef HC_TANHF_BOTH_FORMS
#  if defined(__SOFTFP__)
#    define HC_TANHF_BOTH_FORMS 0
#  else
#    define HC_TANHF_BOTH_FORMS 1
#  endif
#endif

HC_INLINE float hc_tanhf(float x)
{
    const uint32_t bits = hc_float_bits(x);
    const uint32_t abs_bits = bits & 0x7fffffffu;
    const int tiny = abs_bits < 0x39800000u;  /* a < 2^-12 */
    const int one = abs_bits >= 0x41102cb4u;  /* a >= 0x1.205968p+3, +-Inf and NaN */
    const int settled = tiny | one;           /* the result needs no arithmetic */
    const float a = settled ? 0.0f : hc_bits_float(abs_bits);  /* 0: a stand-in */
    const int use_small = a < 0.3f;
    float small = 0.0f, large = 0.0f;
    uint32_t out;
    if (HC_TANHF_BOTH_FORMS || (use_small && !settled)) {
        const float s = hc_keep(a * a);
        float p, tail;
        p = hc_keep(s * -0.00810066052f);
        p = hc_keep(p + 0.0218105558f);
        p = hc_keep(s * p);
        p = hc_keep(p + -0.0539663769f);
        p = hc_keep(s * p);
        p = hc_keep(p + 0.13333331f);
        p = hc_keep(s * p);
        p = hc_keep(p + -0.333333343f);  /* Q(s) */
        tail = hc_keep(s * p);
        tail = hc_keep(a * tail);
        small = hc_keep(a + tail);
    }
    if (HC_TANHF_BOTH_FORMS || (!use_small && !settled)) {
        const float y = hc_keep(a + a);
        float z, kf, rh, rl, h, p, pt, tau, scale, A, B, C, Sh, Sl, Dh, Dl, qf, q0, D12, D12l, pr,
              rho, num, corr;
        int k;
        z = hc_keep(y * 1.44269502f);         /* 1/ln2 */
        z = hc_keep(z + 0.5f);
        k = (int)z;                            /* 0 <= k <= 26 */
        kf = (float)k;
        rh = hc_keep(kf * 0.693145752f);      /* ln2's first 15 bits: exact */
        rh = hc_keep(y - rh);                  /* exact, |rh| <= ln2/2 */
        rl = hc_keep(kf * -1.42860677e-6f);   /* -k (ln2 - 0.693145752) */
        h = hc_keep(rh * rh);
        p = hc_keep(rh * 0.000198909882f);
        p = hc_keep(p + 0.00139336474f);
        p = hc_keep(rh * p);
        p = hc_keep(p + 0.00833331048f);
        p = hc_keep(rh * p);
        p = hc_keep(p + 0.0416664667f);
        p = hc_keep(rh * p);
        p = hc_keep(p + 0.166666672f);
        p = hc_keep(rh * p);
        p = hc_keep(p + 0.5f);                 /* (e^rh - 1 - rh) / rh^2 */
        pt = hc_keep(h * p);
        tau = hc_keep(rh + pt);                /* e^rh - 1 */
        tau = hc_keep(rl * tau);
        tau = hc_keep(rl + tau);               /* e^rh (e^rl - 1), to first order */
        tau = hc_keep(pt + tau);               /* e^(rh + rl) - 1 = rh + tau */
        scale = hc_bits_float((uint32_t)(k + 127) << 23);  /* 2^k */
        A = hc_keep(scale + 1.0f);             /* exact for k <= 23; beyond, 1 is below q's ulp */
        B = hc_keep(scale * rh);               /* exact */
        C = hc_keep(scale * tau);              /* exact */
        Sh = hc_keep(A + B);                   /* Fast2Sum, |A| >= |B| */
        Sl = hc_keep(Sh - A);
        Sl = hc_keep(B - Sl);
        Dh = hc_keep(Sh + C);                  /* Fast2Sum, |Sh| >= |C| */
        Dl = hc_keep(Dh - Sh);
        Dl = hc_keep(C - Dl);
        Dl = hc_keep(Sl + Dl);                 /* D = Dh + Dl */
        qf = hc_keep(2.0f / Dh);
        q0 = hc_keep(qf + 2048.0f);            /* rounds qf to a multiple of 2^-12, the ulp of 2048 */
        q0 = hc_keep(q0 - 2048.0f);
        D12 = hc_bits_float(hc_float_bits(Dh) & 0xfffff000u);  /* Dh's first 12 bits */
        D12l = hc_keep(Dh - D12);              /* and the other 12 */
        pr = hc_keep(q0 * D12);                /* exact: 12 x 12 bits */
        rho = hc_keep(2.0f - pr);              /* exact while q >= 2^-11; below, far under an ulp */
        pr = hc_keep(q0 * D12l);               /* exact */
        num = hc_keep(rho - pr);
        pr = hc_keep(q0 * Dl);
        num = hc_keep(num - pr);               /* 2 - q0 D */
        qf = hc_keep(qf * 0.5f);               /* 1/Dh */
        corr = hc_keep(num * qf);              /* q - q0 */
        large = hc_keep(1.0f - q0);            /* exact: q0 is a multiple of 2^-12 in [0, 1] */
        large = hc_keep(large - corr);
    }
    out = hc_float_bits(use_small ? small : large);
    out = tiny ? abs_bits : (one ? 0x3f800000u : out);
    out = out | (bits & 0x80000000u);
    return hc_bits_float((abs_bits > 0x7f800000u) ? (bits | 0x00400000u) : out);
}

/*
 * The action map low + (tanh(pre) + 1) / 2 * (high - low), in this order, in float32, with
 * hc_tanhf. hc_tanh_action_libm is the same with the C library's tanhf, whose bits depend on the
 * C library (and newlib's keeps errno in impure_data, 1 KiB of .data on a Cortex-M).
 */
HC_INLINE float hc_tanh_action(float pre, float low, float high)
{
    return low + (hc_tanhf(pre) + 1.0f) / 2.0f * (high - low);
}

HC_INLINE float hc_tanh_action_libm(float pre, float low, float high)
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

/*
 * How many of x[0..n) lie outside [lo[i], hi[i]]: !(lo <= x && x <= hi), so a NaN counts as
 * outside. Scans all n elements (no early exit).
 */
HC_INLINE size_t hc_count_outside(size_t n, const float *HC_RESTRICT x, const float *HC_RESTRICT lo,
                                  const float *HC_RESTRICT hi)
{
    size_t count = 0u, i;
    for (i = 0; i < n; ++i) {
        count += (size_t)!(lo[i] <= x[i] && x[i] <= hi[i]);
    }
    return count;
}

/* The first i with x[i] outside [lo[i], hi[i]] (as hc_count_outside), or -1 if none; n < INT_MAX. */
HC_INLINE int hc_first_outside(size_t n, const float *HC_RESTRICT x, const float *HC_RESTRICT lo,
                               const float *HC_RESTRICT hi)
{
    int first = -1;
    size_t i;
    for (i = n; i > 0; --i) {
        if (!(lo[i - 1] <= x[i - 1] && x[i - 1] <= hi[i - 1])) {
            first = (int)(i - 1);
        }
    }
    return first;
}

#endif /* HC_RUNTIME_H */
