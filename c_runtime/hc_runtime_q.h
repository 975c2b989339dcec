/*
 * hc_runtime_q.h - the integer arithmetic of an hcexport int8 controller (hand-written).
 *
 * A generated NAME.h (templates/policy_q.h.j2) holds the integer tables and thin glue; every
 * loop is here. hcexport/quant/scheme.py is the numpy reference of each function, bit for bit,
 * and documents the scheme; tests/test_quant.py compares the two, tests/test_int8_dsp.py the
 * DSP path of a Cortex-M4/M7/M33 and the portable C on emulated boards.
 *
 * Rules:
 *   - C99, no allocation, no I/O, no global state; sizes are parameters, constants after
 *     inlining.
 *   - The kernels (everything above "The edges") use integers only: no float, no double, no
 *     call into a soft-float routine on a core without an FPU. Integer arithmetic is exact, so
 *     every compiler and flag set (-ffast-math included) gives the same bits.
 *   - No undefined behaviour: no signed overflow (the ranges in scheme.py prove it), no
 *     shift of a negative number. An arithmetic right shift of a negative x is written
 *     ~(~x >> e) (~x >= 0), which is floor(x / 2^e) for two's complement int32_t/int64_t,
 *     the only representation <stdint.h> allows for them; bit masks are taken on the
 *     unsigned conversion, which C defines modulo 2^32 (2^64). The DSP section (HC_Q_DSP: GCC
 *     or clang for a core with __ARM_FEATURE_DSP) is the exception: there a negative int is
 *     shifted right with >>, which both compilers define as arithmetic, and its loops are
 *     inline assembly that both accept.
 *   - The edges (the float <-> integer conversions of NAME_act, at the end) are the only float
 *     code. They test non-finite input on the bits and keep every product from being fused
 *     with a sum (hc_q_keep), so they give numpy's bits under -ffast-math too.
 */
#ifndef HC_RUNTIME_Q_H
#define HC_RUNTIME_Q_H

#include <stdint.h>
#include <stddef.h>

#if defined(__GNUC__)
#define HC_Q_INLINE static inline __attribute__((always_inline))
#else
#define HC_Q_INLINE static inline
#endif

#define HC_Q_ACT_MAX 32767          /* hidden activations: int16 in [0, 32767] */
#define HC_Q_TANH_IN_FRAC 20        /* tanh's argument: Q20 */
#define HC_Q_TANH_STEP_BITS 14      /* table entries 2^14 apart in Q20: 64 per unit */
#define HC_Q_TANH_LIMIT 8           /* tabulated on [0, 8] */
#define HC_Q_TANH_ENTRIES 513       /* HC_Q_TANH_LIMIT * 64 + 1 */
#define HC_Q_OBS_MAX 32767          /* the edge saturates obs_q to [-32767, 32767] */
#define HC_Q_OBS_FINE_BITS 16       /* obs32, the sub-policy stage's grid, is 2^16 times finer */
#define HC_Q_OBS32_MAX 2147418112   /* 32767 * 2^16: the edge saturates obs32 to +-this */

/* floor(x / 2^e) for 0 <= e <= 31, without shifting a negative number. */
HC_Q_INLINE int32_t hc_q_asr(int32_t x, int e)
{
    return x >= 0 ? (int32_t)(x >> e) : (int32_t)~((int32_t)~x >> e);
}

HC_Q_INLINE int64_t hc_q_asr64(int64_t x, int e)
{
    return x >= 0 ? (int64_t)(x >> e) : (int64_t)~((int64_t)~x >> e);
}

/*
 * gemmlowp's SaturatingRoundingDoublingHighMul: the high 32 bits of 2 a b, rounded to
 * nearest (ties away from zero); INT32_MAX for a = b = INT32_MIN, the one overflow.
 *     (a b + (a b >= 0 ? 2^30 : 1 - 2^30)) / 2^31, C's truncating division, in int64
 */
HC_Q_INLINE int32_t hc_q_srdhm(int32_t a, int32_t b)
{
    const int64_t ab = (int64_t)a * (int64_t)b;
    const int64_t nudge = ab >= 0 ? ((int64_t)1 << 30) : (int64_t)1 - ((int64_t)1 << 30);
    const int64_t sum = ab + nudge;  /* |ab| <= 2^62: no overflow */
    /* sum / 2^31 truncated toward zero, on the magnitude (no shift of a negative number) */
    const int64_t high = sum >= 0 ? (sum >> 31) : -((-sum) >> 31);
    if (a == b && a == INT32_MIN) {
        return INT32_MAX;
    }
    return (int32_t)high;
}

/*
 * gemmlowp's RoundingDivideByPOT: x / 2^e rounded to nearest, ties away from zero, 0 <= e <= 31.
 *     mask = 2^e - 1, remainder = x & mask, threshold = (mask >> 1) + (x < 0)
 *     result = (x >> e) + (remainder > threshold)
 */
HC_Q_INLINE int32_t hc_q_rdbp(int32_t x, int e)
{
    const uint32_t mask = e > 0 ? 0xffffffffu >> (32 - e) : 0u;
    const uint32_t remainder = (uint32_t)x & mask;
    const uint32_t threshold = (mask >> 1) + (x < 0 ? 1u : 0u);
    return hc_q_asr(x, e) + (remainder > threshold ? 1 : 0);
}

/* The same on int64, 0 <= e <= 62 (the sub-policy accumulator). */
HC_Q_INLINE int64_t hc_q_rdbp64(int64_t x, int e)
{
    const uint64_t mask = ((uint64_t)1 << e) - 1u;
    const uint64_t remainder = (uint64_t)x & mask;
    const uint64_t threshold = (mask >> 1) + (x < 0 ? 1u : 0u);
    return hc_q_asr64(x, e) + (remainder > threshold ? 1 : 0);
}

/* TFLite Micro's / CMSIS-NN's requantisation with a right shift: RDBP(SRDHM(acc, m), shift). */
HC_Q_INLINE int32_t hc_q_requantize(int32_t acc, int32_t multiplier, int shift)
{
    return hc_q_rdbp(hc_q_srdhm(acc, multiplier), shift);
}

/* sum_i w[i] * x[i] + bias: int8 weights, int16 inputs, int32 accumulator. No partial sum
 * can overflow, whatever the order: each is bounded by |bias| + n * 127 * 32768 <= 2^31 - 1
 * (scheme.bias_limit). Four products per round (fewer loop instructions on a Cortex-M0). */
HC_Q_INLINE int32_t hc_q_dot(size_t n, const int8_t *w, const int16_t *x, int32_t bias)
{
    int32_t acc = bias;
    size_t i = 0;
    for (; i + 4u <= n; i += 4u) {
        acc += (int32_t)w[i] * (int32_t)x[i] + (int32_t)w[i + 1u] * (int32_t)x[i + 1u]
             + (int32_t)w[i + 2u] * (int32_t)x[i + 2u] + (int32_t)w[i + 3u] * (int32_t)x[i + 3u];
    }
    for (; i < n; ++i) {
        acc += (int32_t)w[i] * (int32_t)x[i];
    }
    return acc;
}

/*
 * ---- The gate on a core with the DSP extension (__ARM_FEATURE_DSP: Cortex-M4, M7, M33) --------
 *
 * The same integers as hc_q_dot and hc_q_requantize, in fewer instructions (docs/int8.md):
 *   - two multiply-accumulates per SMLAD: a word of four int8 weights [w0 w1 w2 w3] gives the
 *     int16 pairs (w0, w2) (SXTB16) and (w1, w3) (SXTB16 of it rotated by 8), which meet the
 *     input pairs (x0, x2) and (x1, x3): acc += w0 x0 + w2 x2, then += w1 x1 + w3 x3. SMLAD adds
 *     modulo 2^32 and every partial sum lies inside int32 in any order (scheme.bias_limit), so
 *     the sum is hc_q_dot's, bit for bit;
 *   - a hidden layer stores its outputs pair-interleaved, each group of four as x0 x2 x1 x3 (a
 *     last n % 4 in order), so the next layer loads (x0, x2) and (x1, x3) as two words; the
 *     observation, in order, is repacked (PKHBT, PKHTB);
 *   - four rows at a time, their accumulators in registers, each input word loaded once for
 *     the four;
 *   - the requantisation in one 64-bit multiply-accumulate (hc_q_requantize_pos) and the ReLU
 *     and int16 clamp in one USAT.
 * The interleaving lives inside the gate: the logits, the only output of the gate, are in order.
 * The words are loaded at any address (a weight row of 5 bytes, an int16 buffer), so the path
 * also needs the compiler's leave to access memory unaligned (__ARM_FEATURE_UNALIGNED: GCC's
 * default for these cores; clang's for a bare-metal target only with -munaligned-access; neither
 * with -mno-unaligned-access), and a firmware that sets the core's CCR.UNALIGN_TRP must build
 * with HC_Q_PORTABLE. HC_Q_PORTABLE forces the portable C on such a core (the tests compare the
 * two on the board).
 */
#if defined(__ARM_FEATURE_DSP) && defined(__ARM_FEATURE_UNALIGNED) && defined(__GNUC__) && !defined(HC_Q_PORTABLE)
#define HC_Q_DSP 1
#else
#define HC_Q_DSP 0
#endif

#if HC_Q_DSP
/* A 32-bit word at any address (the M4, M7 and M33 load it unaligned in one LDR). */
typedef int32_t hc_q_word __attribute__((aligned(1), may_alias));

HC_Q_INLINE int32_t hc_q_load_word(const void *p)
{
    return *(const hc_q_word *)p;
}

/* (int16)(w's byte 0), (int16)(byte 2) as the low and high halfword. */
HC_Q_INLINE int32_t hc_q_sxtb16(int32_t w)
{
    int32_t r;
    __asm__("sxtb16 %0, %1" : "=r"(r) : "r"(w));
    return r;
}

/* (int16)(w's byte 1), (int16)(byte 3). */
HC_Q_INLINE int32_t hc_q_sxtb16_ror8(int32_t w)
{
    int32_t r;
    __asm__("sxtb16 %0, %1, ror #8" : "=r"(r) : "r"(w));
    return r;
}

/* acc + lo(a) lo(b) + hi(a) hi(b), halfwords signed, modulo 2^32. */
HC_Q_INLINE int32_t hc_q_smlad(int32_t a, int32_t b, int32_t acc)
{
    int32_t r;
    __asm__("smlad %0, %1, %2, %3" : "=r"(r) : "r"(a), "r"(b), "r"(acc));
    return r;
}

/* (lo(a), lo(b)): the low halfwords of two input words. */
HC_Q_INLINE int32_t hc_q_pack_lo(int32_t a, int32_t b)
{
    int32_t r;
    __asm__("pkhbt %0, %1, %2, lsl #16" : "=r"(r) : "r"(a), "r"(b));
    return r;
}

/* (hi(a), hi(b)): the high halfwords. */
HC_Q_INLINE int32_t hc_q_pack_hi(int32_t a, int32_t b)
{
    int32_t r;
    __asm__("pkhtb %0, %1, %2, asr #16" : "=r"(r) : "r"(b), "r"(a));
    return r;
}

/* clamp(v, 0, 32767): the ReLU and the int16 saturation (USAT #15). */
HC_Q_INLINE int32_t hc_q_relu16(int32_t v)
{
    int32_t r;
    __asm__("usat %0, #15, %1" : "=r"(r) : "r"(v));
    return r;
}

/* The 64-bit hi:lo + a b (SMLAL). */
HC_Q_INLINE void hc_q_smlal(int32_t a, int32_t b, uint32_t *lo, int32_t *hi)
{
    uint32_t l = *lo;
    int32_t h = *hi;
    __asm__("smlal %0, %1, %2, %3" : "+r"(l), "+r"(h) : "r"(a), "r"(b));
    *lo = l;
    *hi = h;
}

/*
 * hc_q_requantize(acc, m, e) for 0 <= m < 2^31 (every gate multiplier: QuantLayer refuses a
 * negative one, so SRDHM's one saturating case, a = b = INT32_MIN, cannot occur):
 *   SRDHM(acc, m) = floor((acc m + 2^30) / 2^31)   (gemmlowp's nudge 1 - 2^30 for a negative
 *                   product and its truncating division are this floor: both are
 *                   ceil((acc m + 1 - 2^30) / 2^31) there);
 *   RDBP(x, e)    = floor((x + 2^(e-1) - [x < 0]) / 2^e) for e >= 1, and x < 0 only where acc < 0
 *                   (where acc < 0 but x = 0 the term changes nothing: 2^(e-1) - 1 < 2^e);
 * so, the two floors folding into one (floor(floor(y) / 2^e) = floor(y / 2^e)),
 *   result = floor((acc m + 2^30 + 2^(30+e) - [acc < 0] 2^31) / 2^(31+e)),
 * |acc m| < 2^62: no overflow in int64. One SMLAL onto that constant: for e >= 2 its low word
 * is 2^30 plus acc's sign bit (-2^31 = -2^32 + 2^31: the high word takes the -1, acc >> 31),
 * and the result is the high word shifted right by e - 1; for e = 0, bits 31..62 of acc m + 2^30.
 * e = 1 takes the portable way. (GCC and clang shift a negative int arithmetically.)
 */
HC_Q_INLINE int32_t hc_q_requantize_pos(int32_t acc, int32_t m, int e)
{
    if (e >= 2) {
        uint32_t lo;
        int32_t hi;
        __asm__("and %[lo], %[acc], #0x80000000\n\t"
                "orr %[lo], %[lo], #0x40000000\n\t"
                "add %[hi], %[k], %[acc], asr #31\n\t"
                "smlal %[lo], %[hi], %[acc], %[m]"
                : [lo] "=&r"(lo), [hi] "=&r"(hi)
                : [acc] "r"(acc), [m] "r"(m), [k] "r"((int32_t)(1u << (e - 2))));
        (void)lo;
        return hi >> (e - 1);
    }
    if (e == 0) {
        uint32_t lo = 0x40000000u;
        int32_t hi = 0;
        hc_q_smlal(acc, m, &lo, &hi);
        return (int32_t)(((uint32_t)hi << 1) | (lo >> 31));
    }
    return hc_q_requantize(acc, m, e);
}

/* Four products: acc += w0 x0 + w2 x2 + w1 x1 + w3 x3, V = [w0 w1 w2 w3], X02 = (x0, x2), X13 = (x1, x3). */
#define HC_Q_MAC4(ACC, V, X02, X13) \
    (ACC) = hc_q_smlad(hc_q_sxtb16_ror8(V), (X13), hc_q_smlad(hc_q_sxtb16(V), (X02), (ACC)))

/* The pairs (x_i, x_i+2) and (x_i+1, x_i+3) of the group at x: two words of a pair-interleaved
 * input, or two words of an input in order, repacked. */
HC_Q_INLINE void hc_q_pairs(const int16_t *x, int interleaved, int32_t *x02, int32_t *x13)
{
    const int32_t a = hc_q_load_word(x), b = hc_q_load_word(x + 2);
    *x02 = interleaved ? a : hc_q_pack_lo(a, b);
    *x13 = interleaved ? b : hc_q_pack_hi(a, b);
}

/* The DSP gate's asm loop body for one group of four rows (two loads of x, then four words of
 * weights, each two SMLADs): the loop in hc_q_dot4_dsp runs it twice a round. */
#define HC_Q_SMLAD_GROUP \
    "ldr %[x13], [%[xp], #4]\n\t" \
    "ldr %[x02], [%[xp]], #8\n\t" \
    "ldr %[v], [%[w0], %[n]]\n\t" \
    "sxtb16 %[s], %[v]\n\t" \
    "sxtb16 %[v], %[v], ror #8\n\t" \
    "smlad %[a1], %[s], %[x02], %[a1]\n\t" \
    "smlad %[a1], %[v], %[x13], %[a1]\n\t" \
    "ldr %[v], [%[w0]], #4\n\t" \
    "sxtb16 %[s], %[v]\n\t" \
    "sxtb16 %[v], %[v], ror #8\n\t" \
    "smlad %[a0], %[s], %[x02], %[a0]\n\t" \
    "smlad %[a0], %[v], %[x13], %[a0]\n\t" \
    "ldr %[v], [%[w2], %[n]]\n\t" \
    "sxtb16 %[s], %[v]\n\t" \
    "sxtb16 %[v], %[v], ror #8\n\t" \
    "smlad %[a3], %[s], %[x02], %[a3]\n\t" \
    "smlad %[a3], %[v], %[x13], %[a3]\n\t" \
    "ldr %[v], [%[w2]], #4\n\t" \
    "sxtb16 %[s], %[v]\n\t" \
    "sxtb16 %[v], %[v], ror #8\n\t" \
    "smlad %[a2], %[s], %[x02], %[a2]\n\t" \
    "smlad %[a2], %[v], %[x13], %[a2]\n\t"

/* acc[r] += sum_i w[r * n + i] x[i] for the four rows r = 0..3, each input pair loaded once for
 * the four; the last n % 4 products one by one. */
HC_Q_INLINE void hc_q_dot4_dsp(size_t n, const int8_t *w, const int16_t *x, int interleaved, int32_t *acc)
{
    int32_t a0 = acc[0], a1 = acc[1], a2 = acc[2], a3 = acc[3];
    const size_t groups = n - n % 4u;
    size_t i = 0;
#if defined(__OPTIMIZE__)
    /* The pair-interleaved input's loop as the compiler would not allocate it: 46 instructions
     * for 32 products (per group of four inputs two loads of x, four of w, eight SXTB16 and eight
     * SMLAD; the loop's two), no register spilled. An odd last group, and every group at -O0 (a
     * frame pointer taken: a CMake project's empty build type), go through the C loop below. */
    if (interleaved && groups >= 8u) {
        const size_t pairs = groups - groups % 8u;  /* two groups a round */
        const int8_t *w0 = w, *w2 = w + 2u * n;
        const int16_t *xp = x;
        const int16_t *const xe = x + pairs;
        int32_t x02, x13, v, s;
        __asm__("1:\n\t"
                HC_Q_SMLAD_GROUP
                HC_Q_SMLAD_GROUP
                "cmp %[xp], %[xe]\n\t"
                "bne 1b"
                : [a0] "+r"(a0), [a1] "+r"(a1), [a2] "+r"(a2), [a3] "+r"(a3), [xp] "+r"(xp), [w0] "+r"(w0),
                  [w2] "+r"(w2), [x02] "=&r"(x02), [x13] "=&r"(x13), [v] "=&r"(v), [s] "=&r"(s)
                : [n] "r"(n), [xe] "r"(xe)
                : "cc", "memory");
        i = pairs;
    }
#endif
    for (; i < groups; i += 4u) {
        int32_t x02, x13, v;
        hc_q_pairs(x + i, interleaved, &x02, &x13);
        v = hc_q_load_word(w + i);
        HC_Q_MAC4(a0, v, x02, x13);
        v = hc_q_load_word(w + n + i);
        HC_Q_MAC4(a1, v, x02, x13);
        v = hc_q_load_word(w + 2u * n + i);
        HC_Q_MAC4(a2, v, x02, x13);
        v = hc_q_load_word(w + 3u * n + i);
        HC_Q_MAC4(a3, v, x02, x13);
    }
    for (i = groups; i < n; ++i) {
        const int32_t xi = x[i];
        a0 += (int32_t)w[i] * xi;
        a1 += (int32_t)w[n + i] * xi;
        a2 += (int32_t)w[2u * n + i] * xi;
        a3 += (int32_t)w[3u * n + i] * xi;
    }
    acc[0] = a0;
    acc[1] = a1;
    acc[2] = a2;
    acc[3] = a3;
}

/* One row: sum_i w[i] x[i] + bias, by the same pairs. */
HC_Q_INLINE int32_t hc_q_dot_dsp(size_t n, const int8_t *w, const int16_t *x, int interleaved, int32_t bias)
{
    int32_t a = bias;
    const size_t groups = n - n % 4u;
    size_t i;
    for (i = 0; i < groups; i += 4u) {
        int32_t x02, x13;
        const int32_t v = hc_q_load_word(w + i);
        hc_q_pairs(x + i, interleaved, &x02, &x13);
        HC_Q_MAC4(a, v, x02, x13);
    }
    for (i = groups; i < n; ++i) {
        a += (int32_t)w[i] * (int32_t)x[i];
    }
    return a;
}

/* Output j of a layer from its accumulator, into position p: y[p] = clamp(r, 0, 32767) (relu),
 * or z[p] = r. */
HC_Q_INLINE void hc_q_out_dsp(size_t j, size_t p, int32_t acc, const int32_t *m, const int8_t *shift,
                              size_t shift_stride, int relu, int16_t *y, int32_t *z)
{
    const int32_t r = hc_q_requantize_pos(acc, m[j], shift[j * shift_stride]);
    if (relu) {
        y[p] = (int16_t)hc_q_relu16(r);
    } else {
        z[p] = r;
    }
}

/* A gate layer on the DSP: x pair-interleaved (interleaved != 0) or in order; relu != 0: the
 * int16 y, pair-interleaved; else the int32 z in order. */
HC_Q_INLINE void hc_q_dense_dsp(size_t in_dim, size_t out_dim, const int8_t *w, const int32_t *b,
                                const int32_t *m, const int8_t *shift, size_t shift_stride,
                                const int16_t *x, int interleaved, int relu, int16_t *y, int32_t *z)
{
    const size_t blocks = out_dim - out_dim % 4u;
    const size_t mid = relu ? 2u : 1u, other = relu ? 1u : 2u;  /* where outputs 1 and 2 go */
    const int8_t *row = w;
    size_t j;
    for (j = 0; j < blocks; j += 4u) {
        int32_t acc[4];
        acc[0] = b[j];
        acc[1] = b[j + 1u];
        acc[2] = b[j + 2u];
        acc[3] = b[j + 3u];
        hc_q_dot4_dsp(in_dim, row, x, interleaved, acc);
        row += 4u * in_dim;
        hc_q_out_dsp(j, j, acc[0], m, shift, shift_stride, relu, y, z);
        hc_q_out_dsp(j + 1u, j + mid, acc[1], m, shift, shift_stride, relu, y, z);
        hc_q_out_dsp(j + 2u, j + other, acc[2], m, shift, shift_stride, relu, y, z);
        hc_q_out_dsp(j + 3u, j + 3u, acc[3], m, shift, shift_stride, relu, y, z);
    }
    for (j = blocks; j < out_dim; ++j) {
        hc_q_out_dsp(j, j, hc_q_dot_dsp(in_dim, w + j * in_dim, x, interleaved, b[j]), m, shift, shift_stride,
                     relu, y, z);
    }
}
#endif /* HC_Q_DSP */

/*
 * acc[r] = b[r] + sum_i w[r * n + i] x[i] for the four rows r = 0..3 of w: each x[i] loaded once
 * for the four (the sums are exact and overflow in no order, so they are hc_q_dot's).
 */
HC_Q_INLINE void hc_q_dot4(size_t n, const int8_t *w, const int16_t *x, const int32_t *b, int32_t *acc)
{
    const int8_t *w1 = w + n, *w2 = w1 + n, *w3 = w2 + n;
    int32_t a0 = b[0], a1 = b[1], a2 = b[2], a3 = b[3];
    size_t i;
    for (i = 0; i < n; ++i) {
        const int32_t xi = x[i];
        a0 += (int32_t)w[i] * xi;
        a1 += (int32_t)w1[i] * xi;
        a2 += (int32_t)w2[i] * xi;
        a3 += (int32_t)w3[i] * xi;
    }
    acc[0] = a0;
    acc[1] = a1;
    acc[2] = a2;
    acc[3] = a3;
}

/* Whether the portable gate sums four rows at a time (hc_q_dot4): everywhere but where one row at
 * a time measured faster when built for speed: AArch64, where the compiler vectorises one row's
 * sum with NEON (aarch64-virt -O2: 7,702 instructions a step one row at a time, 8,474 four at a
 * time; -Os 24,854 against 20,518), and the Cortex-M0, short of registers for four sums (microbit
 * -O2: 50,437 against 54,187; -Os 57,437 against 47,500). */
#if (defined(__aarch64__) || defined(__ARM_ARCH_6M__)) && !defined(__OPTIMIZE_SIZE__)
#define HC_Q_ROW_BLOCKS 0
#else
#define HC_Q_ROW_BLOCKS 1
#endif

/* clamp(r, 0, 32767): the ReLU and the int16 saturation of a hidden activation. */
HC_Q_INLINE int16_t hc_q_act(int32_t r)
{
    r = r < 0 ? 0 : r;
    r = r > HC_Q_ACT_MAX ? HC_Q_ACT_MAX : r;
    return (int16_t)r;
}

/*
 * A hidden gate layer: y[j] = clamp(requantize(b[j] + sum_i w[j * in + i] x[i], m[j],
 * shift[j * shift_stride]), 0, 32767): ReLU and int16 saturation in one clamp. w is the
 * layer's weight [out][in] row-major; shift_stride 0 means one shift for every channel. Four
 * rows at a time (hc_q_dot4, see HC_Q_ROW_BLOCKS), the last out_dim % 4 one by one.
 */
HC_Q_INLINE void hc_q_dense_relu(size_t in_dim, size_t out_dim, const int8_t *w, const int32_t *b,
                                 const int32_t *m, const int8_t *shift, size_t shift_stride,
                                 const int16_t *x, int16_t *y)
{
    const size_t blocks = HC_Q_ROW_BLOCKS ? out_dim - out_dim % 4u : 0u;
    size_t j, r;
    for (j = 0; j < blocks; j += 4u) {
        int32_t acc[4];
        hc_q_dot4(in_dim, w + j * in_dim, x, b + j, acc);
        for (r = 0; r < 4u; ++r) {
            y[j + r] = hc_q_act(hc_q_requantize(acc[r], m[j + r], shift[(j + r) * shift_stride]));
        }
    }
    for (j = blocks; j < out_dim; ++j) {
        y[j] = hc_q_act(hc_q_requantize(hc_q_dot(in_dim, w + j * in_dim, x, b[j]), m[j], shift[j * shift_stride]));
    }
}

/* The last gate layer: int32 logits on one common scale, no clamp (|result| <= |acc|). */
HC_Q_INLINE void hc_q_dense_logits(size_t in_dim, size_t out_dim, const int8_t *w, const int32_t *b,
                                   const int32_t *m, const int8_t *shift, size_t shift_stride,
                                   const int16_t *x, int32_t *logits)
{
    const size_t blocks = HC_Q_ROW_BLOCKS ? out_dim - out_dim % 4u : 0u;
    size_t j, r;
    for (j = 0; j < blocks; j += 4u) {
        int32_t acc[4];
        hc_q_dot4(in_dim, w + j * in_dim, x, b + j, acc);
        for (r = 0; r < 4u; ++r) {
            logits[j + r] = hc_q_requantize(acc[r], m[j + r], shift[(j + r) * shift_stride]);
        }
    }
    for (j = blocks; j < out_dim; ++j) {
        logits[j] = hc_q_requantize(hc_q_dot(in_dim, w + j * in_dim, x, b[j]), m[j], shift[j * shift_stride]);
    }
}

/*
 * The generated gate's layers: hc_q_dense_relu and hc_q_dense_logits, or their DSP forms. x is
 * the observation (hidden == 0) or the previous hidden layer's output (hidden != 0), which a DSP
 * core keeps pair-interleaved; the logits are in order either way.
 */
HC_Q_INLINE void hc_q_gate_relu(size_t in_dim, size_t out_dim, const int8_t *w, const int32_t *b,
                                const int32_t *m, const int8_t *shift, size_t shift_stride,
                                int hidden, const int16_t *x, int16_t *y)
{
#if HC_Q_DSP
    hc_q_dense_dsp(in_dim, out_dim, w, b, m, shift, shift_stride, x, hidden, 1, y, NULL);
#else
    (void)hidden;
    hc_q_dense_relu(in_dim, out_dim, w, b, m, shift, shift_stride, x, y);
#endif
}

HC_Q_INLINE void hc_q_gate_logits(size_t in_dim, size_t out_dim, const int8_t *w, const int32_t *b,
                                  const int32_t *m, const int8_t *shift, size_t shift_stride,
                                  int hidden, const int16_t *x, int32_t *logits)
{
#if HC_Q_DSP
    hc_q_dense_dsp(in_dim, out_dim, w, b, m, shift, shift_stride, x, hidden, 0, NULL, logits);
#else
    (void)hidden;
    hc_q_dense_logits(in_dim, out_dim, w, b, m, shift, shift_stride, x, logits);
#endif
}

/* Index of the FIRST maximal logit (strict '>': a later equal logit never wins), n >= 1. */
HC_Q_INLINE size_t hc_q_argmax_first(size_t n, const int32_t *v)
{
    size_t best = 0, i;
    for (i = 1; i < n; ++i) {
        if (v[i] > v[best]) {
            best = i;
        }
    }
    return best;
}

/*
 * tanh in Q15 of u in Q20: 513-entry table T (T[i] = tanh(i / 64) in Q15, T[512] = tanh(8)),
 * linear interpolation rounded half up, odd by construction, 32767 for |u| >= 8.
 */
HC_Q_INLINE int16_t hc_q_tanh(int32_t u, const int16_t *table)
{
    const int32_t m = u < 0 ? -u : u;  /* |u| <= 8 * 2^20: no overflow */
    int32_t t;
    if (m >= (HC_Q_TANH_LIMIT << HC_Q_TANH_IN_FRAC)) {
        t = 32767;
    } else {
        const int32_t i = m >> HC_Q_TANH_STEP_BITS;
        const int32_t f = m & ((1 << HC_Q_TANH_STEP_BITS) - 1);
        const int32_t lo = table[i];
        const int32_t d = (int32_t)table[i + 1] - lo;  /* 0 .. 512 */
        t = lo + ((d * f + (1 << (HC_Q_TANH_STEP_BITS - 1))) >> HC_Q_TANH_STEP_BITS);
    }
    return (int16_t)(u < 0 ? -t : t);
}

/*
 * One sub-policy, on the fine grid obs32: for each action a,
 *     acc = bias[a] + sum_i coef[a * n + i] * obs32[i]          (int64; no overflow, scheme.py)
 *     u   = clamp(RDBP64(acc, pre_shift), -8 * 2^20, 8 * 2^20)   (Q20)
 *     action_q[a] = hc_q_tanh(u)                                  (Q15)
 * coef is the sub-policy's [act_dim][obs_dim] block, pre_shift = P - 20.
 */
HC_Q_INLINE void hc_q_subpolicy(size_t obs_dim, size_t act_dim, const int32_t *coef, const int64_t *bias,
                                int pre_shift, const int32_t *obs32, const int16_t *table, int16_t *action_q)
{
    const int64_t limit = (int64_t)HC_Q_TANH_LIMIT << HC_Q_TANH_IN_FRAC;
    size_t a, i;
    for (a = 0; a < act_dim; ++a) {
        int64_t acc = bias[a];
        int64_t u;
        for (i = 0; i < obs_dim; ++i) {
            acc += (int64_t)coef[a * obs_dim + i] * (int64_t)obs32[i];
        }
        u = hc_q_rdbp64(acc, pre_shift);
        u = u < -limit ? -limit : u;
        u = u > limit ? limit : u;
        action_q[a] = hc_q_tanh((int32_t)u, table);
    }
}

/*
 * NAME_explain's view of one action of sub-policy k, the same integers as hc_q_subpolicy:
 * products[i] = coef[i] * obs32[i] (int64, the terms of acc), and the Q20 u that the tanh reads,
 * RDBP64(bias + sum products, pre_shift) clamped to [-8 * 2^20, 8 * 2^20].
 */
HC_Q_INLINE int32_t hc_q_pre_terms(size_t obs_dim, const int32_t *coef, int64_t bias, int pre_shift,
                                   const int32_t *obs32, int64_t *products)
{
    const int64_t limit = (int64_t)HC_Q_TANH_LIMIT << HC_Q_TANH_IN_FRAC;
    int64_t acc = bias, u;
    size_t i;
    for (i = 0; i < obs_dim; ++i) {
        products[i] = (int64_t)coef[i] * (int64_t)obs32[i];
        acc += products[i];
    }
    u = hc_q_rdbp64(acc, pre_shift);
    u = u < -limit ? -limit : u;
    u = u > limit ? limit : u;
    return (int32_t)u;
}

/* The first maximum of v[0..n) other than v[skip] (strict '>'), or -1 when n == 1. */
HC_Q_INLINE int hc_q_runner_up(size_t n, const int32_t *v, size_t skip)
{
    int best = -1;
    size_t i;
    for (i = 0; i < n; ++i) {
        if (i != skip && (best < 0 || v[i] > v[best])) {
            best = (int)i;
        }
    }
    return best;
}

/*
 * CRC-32 (zlib's: reflected 0xEDB88320, start at 0xFFFFFFFF and finish with ^ 0xFFFFFFFF) of the
 * low `bytes` bytes of v, least significant first: the little-endian bytes of a two's complement
 * integer, whatever the core's byte order. Bitwise, no table.
 */
HC_Q_INLINE uint32_t hc_q_crc32_word(uint32_t crc, uint64_t v, unsigned bytes)
{
    unsigned byte, bit;
    for (byte = 0u; byte < bytes; ++byte) {
        crc ^= (uint32_t)((v >> (8u * byte)) & 0xFFu);
        for (bit = 0u; bit < 8u; ++bit) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return crc;
}

/* hc_q_crc32_i8, _i16, _i32, _i64: hc_q_crc32_word of each element's two's complement bytes. */
#define HC_Q_CRC32_ARRAY(NAME, TYPE, UTYPE, BYTES)                               \
    HC_Q_INLINE uint32_t NAME(uint32_t crc, size_t n, const TYPE *x)             \
    {                                                                            \
        size_t i;                                                                \
        for (i = 0; i < n; ++i) {                                                \
            crc = hc_q_crc32_word(crc, (uint64_t)(UTYPE)x[i], BYTES);            \
        }                                                                        \
        return crc;                                                              \
    }
HC_Q_CRC32_ARRAY(hc_q_crc32_i8, int8_t, uint8_t, 1u)
HC_Q_CRC32_ARRAY(hc_q_crc32_i16, int16_t, uint16_t, 2u)
HC_Q_CRC32_ARRAY(hc_q_crc32_i32, int32_t, uint32_t, 4u)
HC_Q_CRC32_ARRAY(hc_q_crc32_i64, int64_t, uint64_t, 8u)
#undef HC_Q_CRC32_ARRAY

/* The gate's int16 input of an obs32 element: clamp(RDBP(x, 16), -32768, 32767). */
HC_Q_INLINE int16_t hc_q_gate_input(int32_t x)
{
    const int32_t r = hc_q_rdbp(x, HC_Q_OBS_FINE_BITS);  /* in [-32768, 32768] */
    return (int16_t)(r > 32767 ? 32767 : r);
}

/* obs32 = obs_q * 2^16 (no overflow: |obs_q| <= 2^15), what NAME_act_q gives the step. */
HC_Q_INLINE void hc_q_widen(size_t n, const int16_t *obs_q, int32_t *obs32)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        obs32[i] = (int32_t)obs_q[i] * 65536;
    }
}

HC_Q_INLINE void hc_q_copy16(size_t n, const int16_t *src, int16_t *dst)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        dst[i] = src[i];
    }
}

/* ---- The edges: the only float code, used by NAME_act alone ------------------------------- */

/* v, but the compiler may assume nothing about how it was made: an empty asm takes it in a
 * register and gives it back (no instruction), so no product is fused with the sum that
 * follows it, under -ffp-contract=fast or -ffast-math (as hc_keep in hc_runtime.h). */
HC_Q_INLINE float hc_q_keep(float v)
{
#if defined(__GNUC__) && (defined(__SSE_MATH__) || defined(__x86_64__))
    __asm__("" : "+x"(v));
#elif defined(__GNUC__) && defined(__aarch64__)
    __asm__("" : "+w"(v));
#elif defined(__GNUC__) && defined(__arm__) && defined(__ARM_FP)
    __asm__("" : "+t"(v));
#elif defined(__GNUC__) && defined(__arm__)
    __asm__("" : "+r"(v));
#elif defined(__GNUC__)
    __asm__("" : "+m"(v));
#endif
    return v;
}

/* 1 when any of x[0..n) is NaN or +-Inf, tested on the bits (works under -ffast-math). */
HC_Q_INLINE int hc_q_any_nonfinite(size_t n, const float *x)
{
    uint32_t bad = 0u;
    size_t i;
    for (i = 0; i < n; ++i) {
        union { float f; uint32_t u; } v;
        v.f = x[i];
        bad |= (uint32_t)((v.u & 0x7f800000u) == 0x7f800000u);
    }
    return bad != 0u;
}

/*
 * obs32: round(x * scale) saturated to [-HC_Q_OBS32_MAX, HC_Q_OBS32_MAX] (exact in float32),
 * half away from zero, for a finite x and a power-of-two scale (so the product is exact):
 * t = trunc(y); y - t is exact (0 for |y| >= 2^23, where every float32 is an integer).
 */
HC_Q_INLINE int32_t hc_q_from_float(float x, float scale)
{
    const float y = hc_q_keep(x * scale);
    int32_t t;
    float r;
    if (y >= 2147418112.0f) {
        return (int32_t)HC_Q_OBS32_MAX;
    }
    if (y <= -2147418112.0f) {
        return -(int32_t)HC_Q_OBS32_MAX;
    }
    t = (int32_t)y;
    r = hc_q_keep(y - (float)t);
    if (r >= 0.5f) {
        t += 1;
    } else if (r <= -0.5f) {
        t -= 1;
    }
    return t;
}

/* How many of x[0..n) lie outside [lo[i], hi[i]] (the range guard of NAME_act; x is finite
 * here, NaN and +-Inf being refused first): the float header's test, !(lo <= x && x <= hi). */
HC_Q_INLINE size_t hc_q_count_outside(size_t n, const float *x, const float *lo, const float *hi)
{
    size_t count = 0u, i;
    for (i = 0; i < n; ++i) {
        count += (size_t)!(lo[i] <= x[i] && x[i] <= hi[i]);
    }
    return count;
}

/* The first i with x[i] outside [lo[i], hi[i]] (as hc_q_count_outside), or -1 if none; n < INT_MAX. */
HC_Q_INLINE int hc_q_first_outside(size_t n, const float *x, const float *lo, const float *hi)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        if (!(lo[i] <= x[i] && x[i] <= hi[i])) {
            return (int)i;
        }
    }
    return -1;
}

/* mid + scale * q in float32: the product rounded, then the sum (never fused). */
HC_Q_INLINE float hc_q_to_float(int16_t q, float mid, float scale)
{
    return mid + hc_q_keep(scale * (float)q);
}

/* The bits of a float (for the CRC and the self-test), through a union. */
HC_Q_INLINE uint32_t hc_q_float_bits(float x)
{
    union { float f; uint32_t u; } v;
    v.f = x;
    return v.u;
}

/* hc_q_crc32_i32 of the floats' bits: zlib.crc32 of their little-endian float32 bytes. */
HC_Q_INLINE uint32_t hc_q_crc32_f32(uint32_t crc, size_t n, const float *x)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        crc = hc_q_crc32_word(crc, (uint64_t)hc_q_float_bits(x[i]), 4u);
    }
    return crc;
}

/* The real value of an integer v of unit `unit` (a power of two, or the logit scale): v
 * converted to float32 (rounded to nearest, ties to even, as every IEEE conversion), then one
 * product, rounded once. For NAME_explain and NAME_logits only. */
HC_Q_INLINE float hc_q_real(int64_t v, float unit)
{
    return hc_q_keep((float)v) * unit;
}

#endif /* HC_RUNTIME_Q_H */
