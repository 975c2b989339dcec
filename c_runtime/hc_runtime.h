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
 *     promoted to double. tanh is this file's own hc_tanhf (no libm, no errno). This file
 *     includes only <stdint.h> and <stddef.h>: it needs no C library at all (freestanding; on a
 *     core without an FPU, libgcc's soft-float routines). A header built with --tanh libm
 *     includes <math.h> itself and passes tanhf(pre) to hc_action_map.
 *   - The same bits whatever the build's flags: every product, and every sum it goes into,
 *     passes through an empty asm barrier (hc_keep, HC_MAC_*) before it is used, so
 *     no compiler can fuse a multiply and an add into an FMA (GCC's GNU modes, -std=gnu99,
 *     gnu11 and no -std, contract ACROSS statements by default, and clang contracts inside one
 *     expression by default, on every core with an FMA: x86 with -mfma or -march=native,
 *     Cortex-M4F/M7, AArch64, RISC-V F), nor reassociate a sum under -ffast-math. No
 *     -ffp-contract flag is needed (tests/test_build_matrix.py builds the header 48 ways).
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
 * hc_keep(v) is v, but the compiler may assume nothing about how v was computed: an empty asm
 * statement takes v in a register and gives it back, and emits no instruction. Every kernel
 * here passes each product, and each sum it goes into, through it (or through HC_MAC_*, the
 * same for the dense kernels' accumulators), so that no compiler can
 *   - fuse a product with the sum that uses it. ISO C allows that only inside one expression
 *     (clang does it there by default, -ffp-contract=on), but GCC in its GNU modes
 *     (-std=gnu99, gnu11, ... and no -std: its default is -ffp-contract=fast) and any compiler
 *     given -ffp-contract=fast fuse ACROSS statements, on every core with an FMA (x86 with -mfma,
 *     Cortex-M4F/M7, AArch64, RISC-V F). Tried, and not enough: #pragma STDC FP_CONTRACT OFF (GCC
 *     ignores it, and warns under -Wall), clang's #pragma clang fp contract(off) (ignored under
 *     -ffp-contract=fast) and GCC's optimize("fp-contract=off") attribute (lost once an
 *     always_inline function is inlined). The asm holds in all those builds;
 *   - reassociate or cancel terms under -ffast-math / -Ofast, which would regroup a dot product
 *     (a tree of partial sums, another rounding) and turn hc_tanhf's compensated sums (the error
 *     term of a + b is b - ((a + b) - a)) into 0.
 * tests/test_build_matrix.py builds the whole header with gcc and clang in ISO and GNU modes,
 * -O0 to -O3 -march=native, -ffp-contract=off and fast, and for Cortex-M4F with CMake's default
 * flags, and compares every output's bits with hcexport's own build; tests/test_tanh.py does
 * the same for hc_tanhf alone, with -Ofast too. A compiler without GNU inline asm gets no
 * barrier: there the bits are hcexport's only if it does not contract across statements or
 * reassociate (ISO C does neither; with GCC-like options, -ffp-contract=off and no -ffast-math).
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
#elif defined(__GNUC__) && defined(__riscv) && defined(__riscv_flen)
    __asm__("" : "+f"(v));  /* RISC-V F: a floating-point register */
#elif defined(__GNUC__) && defined(__riscv)
    __asm__("" : "+r"(v));  /* RISC-V soft float: an integer register */
#elif defined(__GNUC__)
    __asm__("" : "+m"(v));  /* other targets: through memory */
#endif
    return v;
}

/*
 * The gate's dense layers, register-blocked.
 *
 * y[j] = b[j] + sum_i W[j][i] * x[i], optionally followed by ReLU, with each output summed in
 * exactly one order: from its bias, then inputs in ascending order i = 0, 1, ..., one multiply
 * and one add each (the same rounding as y = b; for i: y += W^T[i] * x[i], the "axpy" order of
 * earlier versions, bit for bit; the barrier on each product and each sum keeps the multiply and
 * the add apart and in that order, whatever -ffp-contract or -ffast-math say).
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
 * A block is up to 16 accumulators of L floats. With GCC or clang and SIMD in the target an
 * accumulator is a GNU vector of HC_VECTOR_BYTES bytes (SSE2 and NEON: 16; AVX: 32; AVX-512:
 * 64, a whole panel), L = HC_VECTOR_BYTES / 4 lanes. The tail's accumulators are at most 32
 * bytes wide, and so are those of a layer of at most 64 outputs in an AVX-512 build: 8 sums of
 * 8 outputs measured faster there than 4 of 16, which wait on each other's adds. The
 * lanes are independent outputs: the same IEEE operations in the same order as scalar code, so
 * the same bits from every width and every compiler (tests/test_c_runtime.py compares the
 * blocked kernel with the axpy one, c_runtime/tests/dense_reference.h, bit for bit). Elsewhere
 * (Cortex-M, MSVC) an accumulator is one float. -DHC_VECTOR_BYTES=0, 16, 32 or 64 and
 * -DHC_NACC=N (1, 2, 4, 8 or 16) override the choice.
 *
 * Each block and each dense kernel is written once, as a macro, and made into functions for
 * each accumulator type below: hc_dense, the build's own, and (x86-64, GCC or clang) the three
 * kernels of the opt-in run-time dispatch, hc_dense_x86_avx512, _avx2 and _sse2 (see there).
 */
#define HC_PANEL 16

#ifndef HC_VECTOR_BYTES
#  if defined(__GNUC__) && defined(__AVX512F__)
#    define HC_VECTOR_BYTES 64
#  elif defined(__GNUC__) && defined(__AVX__)
#    define HC_VECTOR_BYTES 32
#  elif defined(__GNUC__) && (defined(__SSE2__) || defined(__ARM_NEON) || defined(__ARM_NEON__))
#    define HC_VECTOR_BYTES 16
#  else
#    define HC_VECTOR_BYTES 0
#  endif
#endif

/* The run-time dispatch needs GNU C's target attribute and __builtin_cpu_supports on x86-64. */
#if defined(__x86_64__) && ((defined(__clang__) && __clang_major__ >= 6) || \
                            (!defined(__clang__) && defined(__GNUC__) && __GNUC__ >= 6))
#  define HC_X86_DISPATCH_AVAILABLE 1
#else
#  define HC_X86_DISPATCH_AVAILABLE 0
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

#define HC_LANES (HC_VECTOR_BYTES > 0 ? HC_VECTOR_BYTES / 4 : 1)
#define HC_TAIL_LANES (HC_LANES > 8 ? 8 : HC_LANES)  /* a tail is under 16 wide */

/* A block spans whole panels or lies inside one (so a power of two, at most 16 x 16 lanes). */
typedef char hc_block_shape_check[(HC_NACC >= 1 && HC_NACC <= 16 && HC_PANEL % HC_LANES == 0 &&
                                   ((HC_NACC * HC_LANES) % HC_PANEL == 0 ||
                                    HC_PANEL % (HC_NACC * HC_LANES) == 0)) ? 1 : -1];

/* Loads and stores of an accumulator type T through TU, the same type at float alignment (the
 * tables and buffers are only float-aligned), which may alias float. */
#define HC_LOADT(TU, p) (*(const TU *)(const void *)(p))
#define HC_STORET(TU, p, v) (*(TU *)(void *)(p) = (v))
/* ReLU as (v < 0) ? 0 : v: v < 0 is false for NaN and -0, which keep their bits. */
#define HC_RELU_SCALAR(v) (((v) < 0.0f) ? 0.0f : (v))
/* The barriers of the kernels, one statement each: an empty asm that holds v (a product or a
 * partial sum) in a register and gives it back, emitting no instruction, so that the compiler
 * can neither fuse the product into the add that uses it nor regroup the sums (see hc_keep
 * above). HC_KEEP_F for one float (hc_keep); HC_KEEP_XMM for a vector in an SSE/AVX register,
 * HC_KEEP_ZMM for any of AVX-512's 32, HC_KEEP_NEON for a NEON register. */
#define HC_KEEP_F(v) (v) = hc_keep(v);
#define HC_KEEP_XMM(v) __asm__("" : "+x"(v));
#define HC_KEEP_ZMM(v) __asm__("" : "+v"(v));
#define HC_KEEP_NEON(v) __asm__("" : "+w"(v));

/*
 * HC_MAC_*(T, acc, w, x): acc = acc + w * x for values of type T, the product rounded, then the
 * sum rounded: never an FMA, never regrouped. HC_MAC_KEPT passes the product through a barrier
 * KEEP, and the sum too where the build lets the compiler reassociate (HC_REASSOCIATES: GCC's
 * -fassociative-math, part of -ffast-math, or clang's -ffast-math; clang 14 says nothing of a
 * lone -fassociative-math): elsewhere no compiler may regroup a sum, and the sum's barrier cost
 * clang -O2 1.2x on the bundled cartpole. HC_MAC_F is the one for floats: on an Arm core with a single-precision FPU
 * (Cortex-M4F, M7, ...) it is the instructions themselves, in an asm statement, VMUL then VADD,
 * or at -Os VMLA, the FPU's multiply-accumulate that rounds the product and then the sum (not
 * VFMA, the fused one): what GCC itself emits there with -ffp-contract=off, the same operations
 * bit for bit, so the Cortex-M code costs what it did (a barrier between the two would keep GCC
 * from forming VMLA, and the barrier on the sum costs register moves). HC_MAC_V is the build's
 * own vector kernels' (HC_VECTOR_BYTES), HC_MAC_NONE the plain statements for a compiler without
 * GNU inline asm (whose bits then need -ffp-contract=off and no -ffast-math).
 */
#if defined(__ASSOCIATIVE_MATH__) || defined(__FAST_MATH__)
#  define HC_REASSOCIATES 1
#  define HC_KEEP_SUM(KEEP, v) KEEP(v)
#else
#  define HC_REASSOCIATES 0
#  define HC_KEEP_SUM(KEEP, v)
#endif
#define HC_MAC_KEPT(KEEP, T, acc, w, x) { T p_ = (w) * (x); KEEP(p_) (acc) = (acc) + p_; HC_KEEP_SUM(KEEP, acc) }
#define HC_MAC_NONE(T, acc, w, x) { T p_ = (w) * (x); (acc) = (acc) + p_; }
#define HC_MAC_XMM(T, acc, w, x) HC_MAC_KEPT(HC_KEEP_XMM, T, acc, w, x)
#define HC_MAC_ZMM(T, acc, w, x) HC_MAC_KEPT(HC_KEEP_ZMM, T, acc, w, x)
#define HC_MAC_NEON(T, acc, w, x) HC_MAC_KEPT(HC_KEEP_NEON, T, acc, w, x)
#if defined(__GNUC__) && defined(__arm__) && defined(__ARM_FP) && (__ARM_FP & 4) && defined(__OPTIMIZE_SIZE__)
#  define HC_MAC_F(T, acc, w, x) { T w_ = (w); __asm__("vmla.f32 %0, %1, %2" : "+t"(acc) : "t"(w_), "t"(x)); }
#elif defined(__GNUC__) && defined(__arm__) && defined(__ARM_FP) && (__ARM_FP & 4)
#  define HC_MAC_F(T, acc, w, x) { T w_ = (w), p_;                                              \
        __asm__("vmul.f32 %1, %2, %3\n\tvadd.f32 %0, %0, %1" : "+t"(acc), "=&t"(p_) : "t"(w_), "t"(x)); }
#elif defined(__GNUC__)
#  define HC_MAC_F(T, acc, w, x) HC_MAC_KEPT(HC_KEEP_F, T, acc, w, x)
#else
#  define HC_MAC_F HC_MAC_NONE
#endif
#if !defined(__GNUC__)
#  define HC_MAC_V HC_MAC_NONE
#elif HC_VECTOR_BYTES == 64
#  define HC_MAC_V HC_MAC_ZMM
#elif HC_VECTOR_BYTES > 0 && (defined(__x86_64__) || defined(__i386__))
#  define HC_MAC_V HC_MAC_XMM
#elif HC_VECTOR_BYTES > 0
#  define HC_MAC_V HC_MAC_NEON
#else
#  define HC_MAC_V HC_MAC_F  /* no vectors: the kernels are scalar */
#endif

#if HC_VECTOR_BYTES > 0 || HC_X86_DISPATCH_AVAILABLE
/* GNU vectors of 4, 8 and 16 floats (16, 32 and 64 bytes), and the integers ReLU masks with. */
#  define HC_VECTOR_TYPES(L)                                                                   \
    typedef float hc_v##L##f __attribute__((vector_size(4 * (L))));                            \
    typedef float hc_v##L##fu __attribute__((vector_size(4 * (L)), aligned(4), may_alias));    \
    typedef int32_t hc_v##L##i __attribute__((vector_size(4 * (L))));
HC_VECTOR_TYPES(4)
HC_VECTOR_TYPES(8)
HC_VECTOR_TYPES(16)
/* ReLU of every lane, as HC_RELU_SCALAR: the lanes where v < 0 are cleared to +0. */
#  define HC_RELU_V4(v) ((hc_v4f)((hc_v4i)(v) & ~((v) < 0.0f)))
#  define HC_RELU_V8(v) ((hc_v8f)((hc_v8i)(v) & ~((v) < 0.0f)))
#  define HC_RELU_V16(v) ((hc_v16f)((hc_v16i)(v) & ~((v) < 0.0f)))
#endif

/* Accumulator k's weight at input 0, from the block's first weight: accumulator k holds outputs
 * k*L .. k*L+L-1 of the block, in panel (k*L) / HC_PANEL at offset (k*L) % HC_PANEL. */
#define HC_ACC_OFFSET(k, pstride, L) ((((size_t)(k) * (L)) / HC_PANEL) * (pstride) + \
                                      ((size_t)(k) * (L)) % HC_PANEL)

/* Calls M(k, ...) for k = 0..15; M tests k < nv itself, a constant once inlined. */
#define HC_EACH_ACC(M, ...) M(0, __VA_ARGS__) M(1, __VA_ARGS__) M(2, __VA_ARGS__) M(3, __VA_ARGS__) \
    M(4, __VA_ARGS__) M(5, __VA_ARGS__) M(6, __VA_ARGS__) M(7, __VA_ARGS__) M(8, __VA_ARGS__)        \
    M(9, __VA_ARGS__) M(10, __VA_ARGS__) M(11, __VA_ARGS__) M(12, __VA_ARGS__) M(13, __VA_ARGS__)    \
    M(14, __VA_ARGS__) M(15, __VA_ARGS__)
#define HC_BLOCK_INIT(k, TU, L) a##k = a0; if ((k) < nv) { a##k = HC_LOADT(TU, b + (k) * (L)); }
#define HC_BLOCK_STEP(k, T, TU, L, MAC)                                   \
    if ((k) < nv) {                                                      \
        MAC(T, a##k, HC_LOADT(TU, row + HC_ACC_OFFSET(k, pstride, L)), xi) \
    }
#define HC_BLOCK_STORE(k, TU, L, RELU) if ((k) < nv) { HC_STORET(TU, y + (k) * (L), relu ? RELU(a##k) : a##k); }

/*
 * HC_DEFINE_DENSE_BLOCK(NAME, ATTR, T, TU, L, RELU, MAC) defines NAME, one block: nv <= 16
 * accumulators of type T (L lanes), outputs y[0 .. nv*L), from b[0 .. nv*L), then RELU(a) if
 * relu. w is the block's first weight; input i of accumulator k is at
 * w[i * stride + HC_ACC_OFFSET(k, pstride, L)] (stride HC_PANEL in whole panels, pstride =
 * in_dim * HC_PANEL from one panel to the next; in the tail, stride is the tail's width and
 * every accumulator is in panel 0). Each input's product is added by MAC (HC_MAC_*).
 */
#define HC_DEFINE_DENSE_BLOCK(NAME, ATTR, T, TU, L, RELU, MAC)                                     \
    ATTR HC_INLINE void NAME(size_t in_dim, size_t nv, size_t stride, size_t pstride,                   \
                        const float *HC_RESTRICT w, const float *HC_RESTRICT b,                    \
                        const float *HC_RESTRICT x, float *HC_RESTRICT y, int relu)                \
    {                                                                                              \
        size_t i;                                                                                  \
        /* Every accumulator starts from its bias (those past nv, never used, from a0's). */      \
        T a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15;                    \
        a0 = HC_LOADT(TU, b);                                                                      \
        HC_BLOCK_INIT(1, TU, L) HC_BLOCK_INIT(2, TU, L) HC_BLOCK_INIT(3, TU, L)                    \
        HC_BLOCK_INIT(4, TU, L) HC_BLOCK_INIT(5, TU, L) HC_BLOCK_INIT(6, TU, L)                    \
        HC_BLOCK_INIT(7, TU, L) HC_BLOCK_INIT(8, TU, L) HC_BLOCK_INIT(9, TU, L)                    \
        HC_BLOCK_INIT(10, TU, L) HC_BLOCK_INIT(11, TU, L) HC_BLOCK_INIT(12, TU, L)                 \
        HC_BLOCK_INIT(13, TU, L) HC_BLOCK_INIT(14, TU, L) HC_BLOCK_INIT(15, TU, L)                 \
        for (i = 0; i < in_dim; ++i) {                                                             \
            const float xi = x[i];                                                                 \
            const float *HC_RESTRICT row = w + i * stride;                                         \
            HC_EACH_ACC(HC_BLOCK_STEP, T, TU, L, MAC)                                              \
        }                                                                                          \
        HC_EACH_ACC(HC_BLOCK_STORE, TU, L, RELU)                                                   \
    }

/*
 * HC_DEFINE_DENSE(NAME, ATTR, BLOCK, L, NACC, TAIL, TL, RELU_IN_BLOCKS) defines NAME(in_dim, out_dim,
 * wp, b, x, y, relu): y = W x + b (then ReLU if relu), W given as wp in the panel layout above,
 * in blocks of NACC accumulators of L lanes (BLOCK; PART, with PL lanes, where fewer panels
 * than a block need no more than PMAX of its accumulators), the tail's whole vectors by TAIL (TL
 * lanes), its last out % 16 % TL outputs in the axpy order in memory, each multiply-add by MAC,
 * one for floats (as the blocks'). x and y must not overlap.
 * ReLU keeps a NaN a NaN (y < 0 is false for NaN), as torch's relu does, and -0 a -0. Where
 * RELU_IN_BLOCKS, it is applied to each block's accumulators before their one store, not by a
 * pass over y afterwards (1.02x at -O2 on the bundled gate, README); max(y, 0), which gcc makes
 * of the pass under -ffinite-math-only -fno-signed-zeros, would give +0 for NaN and -0.
 */
#define HC_DEFINE_DENSE(NAME, ATTR, BLOCK, L, NACC, PART, PL, PMAX, TAIL, TL, MAC, RELU_IN_BLOCKS)     \
    ATTR HC_INLINE void NAME(size_t in_dim, size_t out_dim, const float *HC_RESTRICT wp,                     \
                        const float *HC_RESTRICT b, const float *HC_RESTRICT x, float *HC_RESTRICT y,   \
                        int relu)                                                                       \
    {                                                                                                   \
        const size_t full = out_dim - out_dim % HC_PANEL;  /* outputs in whole panels */                \
        const size_t group = (size_t)(NACC) * (L);         /* outputs of a full block */                \
        const size_t pstride = in_dim * HC_PANEL;                                                       \
        const size_t r = out_dim - full;                   /* the tail's width */                       \
        const float *HC_RESTRICT tail = wp + full * in_dim;                                             \
        const size_t blocked = full - full % group;        /* outputs in full blocks */                 \
        const size_t rv = r - r % (TL);                    /* the tail's outputs in whole vectors */    \
        const int brelu = (RELU_IN_BLOCKS) && relu;        /* ReLU in the blocks' stores */             \
        size_t o, i, j;                                                                                 \
        for (o = 0; o < blocked; o += group) {                                                          \
            BLOCK(in_dim, NACC, HC_PANEL, pstride, wp + (o / HC_PANEL) * pstride + o % HC_PANEL,        \
                  b + o, x, y + o, brelu);                                                              \
        }                                                                                               \
        if (blocked < full && (full - blocked) / (PL) <= (PMAX)) { /* fewer panels than a block */       \
            PART(in_dim, (full - blocked) / (PL), HC_PANEL, pstride, wp + (blocked / HC_PANEL) * pstride,  \
                 b + blocked, x, y + blocked, brelu);                                                   \
        } else if (blocked < full) {                                                                    \
            BLOCK(in_dim, (full - blocked) / (L), HC_PANEL, pstride, wp + (blocked / HC_PANEL) * pstride, \
                  b + blocked, x, y + blocked, brelu);                                                  \
        }                                                                                               \
        if (rv > 0) {                                                                                   \
            TAIL(in_dim, rv / (TL), r, 0, tail, b + full, x, y + full, brelu);                          \
        }                                                                                               \
        if (rv < r) { /* fewer than TL outputs left: the axpy order, in memory */                       \
            for (j = full + rv; j < out_dim; ++j) {                                                     \
                y[j] = b[j];                                                                            \
            }                                                                                           \
            for (i = 0; i < in_dim; ++i) {                                                              \
                const float xi = x[i];                                                                  \
                const float *HC_RESTRICT row = tail + i * r;                                            \
                for (j = rv; j < r; ++j) {                                                              \
                    MAC(float, y[full + j], row[j], xi)                                                 \
                }                                                                                       \
            }                                                                                           \
        }                                                                                               \
        if (relu) { /* what the blocks did not do */                                                    \
            for (j = brelu ? full + rv : 0; j < out_dim; ++j) {                                         \
                y[j] = HC_RELU_SCALAR(y[j]);                                                            \
            }                                                                                           \
        }                                                                                               \
    }

/* hc_dense: the build's own kernel, every multiply-add by HC_MAC_V (vectors) or HC_MAC_F. The
 * scalar build (Cortex-M) keeps its ReLU pass after the blocks, so its code is the one whose
 * emulated instruction counts the README quotes. */
#if HC_VECTOR_BYTES == 0
HC_DEFINE_DENSE_BLOCK(hc_dense_block_s, , float, float, 1, HC_RELU_SCALAR, HC_MAC_F)
HC_DEFINE_DENSE(hc_dense, , hc_dense_block_s, 1, HC_NACC, hc_dense_block_s, 1, 16, hc_dense_block_s, 1, HC_MAC_F, 0)
#elif HC_VECTOR_BYTES == 16
HC_DEFINE_DENSE_BLOCK(hc_dense_block_v4, , hc_v4f, hc_v4fu, 4, HC_RELU_V4, HC_MAC_V)
HC_DEFINE_DENSE(hc_dense, , hc_dense_block_v4, 4, HC_NACC, hc_dense_block_v4, 4, 16, hc_dense_block_v4, 4, HC_MAC_F, 1)
#elif HC_VECTOR_BYTES == 32
HC_DEFINE_DENSE_BLOCK(hc_dense_block_v8, , hc_v8f, hc_v8fu, 8, HC_RELU_V8, HC_MAC_V)
HC_DEFINE_DENSE(hc_dense, , hc_dense_block_v8, 8, HC_NACC, hc_dense_block_v8, 8, 16, hc_dense_block_v8, 8, HC_MAC_F, 1)
#elif HC_VECTOR_BYTES == 64
HC_DEFINE_DENSE_BLOCK(hc_dense_block_v16, , hc_v16f, hc_v16fu, 16, HC_RELU_V16, HC_MAC_V)
HC_DEFINE_DENSE_BLOCK(hc_dense_block_v8, , hc_v8f, hc_v8fu, 8, HC_RELU_V8, HC_MAC_V)
HC_DEFINE_DENSE(hc_dense, , hc_dense_block_v16, 16, HC_NACC, hc_dense_block_v8, 8, 8, hc_dense_block_v8, 8, HC_MAC_F, 1)
#else
#  error "HC_VECTOR_BYTES must be 0, 16, 32 or 64"
#endif

#if HC_X86_DISPATCH_AVAILABLE
/*
 * The opt-in x86-64 run-time dispatch (a generated NAME.h uses it when NAME_X86_DISPATCH is
 * defined): the same kernel for AVX-512 (accumulators of 16 floats, 16 a block; tails of 8),
 * AVX2 (8 floats, 8 a block) and SSE2 (4 floats, 8 a block), each inlined into a function that
 * carries HC_X86_AVX512, HC_X86_AVX2 or HC_X86_SSE2, and hc_x86_level() to choose one at run time.
 * The lanes are independent outputs, so all three give the same bits; and every product passes
 * through an empty asm (HC_KEEP_ZMM, HC_KEEP_XMM) before it is added, so no clone can fuse a
 * multiply-add whatever -ffp-contract says (AVX-512F has FMA instructions of its own, and GNU
 * modes contract by default): tests/test_x86_dispatch.py checks the bits of each clone and the
 * absence of vfmadd in the assembly.
 */
#  define HC_X86_TARGET_AVX512 __attribute__((target("avx512f")))
#  define HC_X86_TARGET_AVX2 __attribute__((target("avx2")))
/* What each clone of a generated gate carries (noinline: each is its own function, called once
 * a step, whose assembly can be found by its name). */
#  define HC_X86_AVX512 __attribute__((target("avx512f"), noinline))
#  define HC_X86_AVX2 __attribute__((target("avx2"), noinline))
#  define HC_X86_SSE2 __attribute__((noinline))
HC_DEFINE_DENSE_BLOCK(hc_dense_block_x86_v16, HC_X86_TARGET_AVX512, hc_v16f, hc_v16fu, 16, HC_RELU_V16, HC_MAC_ZMM)
HC_DEFINE_DENSE_BLOCK(hc_dense_block_x86_v8, HC_X86_TARGET_AVX2, hc_v8f, hc_v8fu, 8, HC_RELU_V8, HC_MAC_XMM)
HC_DEFINE_DENSE_BLOCK(hc_dense_block_x86_v4, , hc_v4f, hc_v4fu, 4, HC_RELU_V4, HC_MAC_XMM)
HC_DEFINE_DENSE(hc_dense_x86_avx512, HC_X86_TARGET_AVX512, hc_dense_block_x86_v16, 16, 16, hc_dense_block_x86_v8, 8, 8,
                hc_dense_block_x86_v8, 8, HC_MAC_XMM, 1)
HC_DEFINE_DENSE(hc_dense_x86_avx2, HC_X86_TARGET_AVX2, hc_dense_block_x86_v8, 8, 8, hc_dense_block_x86_v8, 8, 8,
                hc_dense_block_x86_v8, 8, HC_MAC_XMM, 1)
HC_DEFINE_DENSE(hc_dense_x86_sse2, , hc_dense_block_x86_v4, 4, 8, hc_dense_block_x86_v4, 4, 8,
                hc_dense_block_x86_v4, 4, HC_MAC_XMM, 1)

/*
 * 2 where the CPU and the OS support AVX-512F, 1 for AVX2, 0 otherwise, as libgcc (or
 * compiler-rt) found them at start-up; a call before its constructor has run reads 0, the SSE2
 * kernel, whose bits are the same. -DHC_X86_FORCE_LEVEL=0, 1 or 2 fixes the answer (for tests;
 * 1 or 2 on a CPU without them would fault).
 */
HC_INLINE int hc_x86_level(void)
{
#  if defined(HC_X86_FORCE_LEVEL)
    return HC_X86_FORCE_LEVEL;
#  else
    return __builtin_cpu_supports("avx512f") ? 2 : (__builtin_cpu_supports("avx2") ? 1 : 0);
#  endif
}
#endif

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

/* sum_i w[i] * x[i], accumulated in index order from 0.0f, one rounded multiply and one
 * rounded add each (HC_MAC_F: never an FMA, never a tree). */
HC_INLINE float hc_dot(size_t n, const float *HC_RESTRICT w, const float *HC_RESTRICT x)
{
    float s = 0.0f;
    size_t i;
    for (i = 0; i < n; ++i) {
        HC_MAC_F(float, s, w[i], x[i])
    }
    return s;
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
 * The action map low + (t + 1) / 2 * (high - low) of t = tanh(pre), in this order, in float32,
 * each step through the barrier (so the product is never fused with the add, nor / 2 regrouped
 * with the product). hc_tanh_action is it with hc_tanhf. A header built with --tanh libm
 * passes the C library's tanhf(pre) instead, whose bits depend on the C library (and newlib's
 * keeps errno in impure_data, 1 KiB of .data on a Cortex-M).
 */
HC_INLINE float hc_action_map(float t, float low, float high)
{
    float u = t + 1.0f, d = high - low, m;
    HC_KEEP_F(u)
    u = u / 2.0f;
    HC_KEEP_F(u)
    HC_KEEP_F(d)
    m = u * d;
    HC_KEEP_F(m)
    return low + m;
}

HC_INLINE float hc_tanh_action(float pre, float low, float high)
{
    return hc_action_map(hc_tanhf(pre), low, high);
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
