/*
 * Unit tests of c_runtime/hc_runtime.h. Built and run by tests/test_c_runtime.py with gcc and
 * clang, at -O0 and -O2 with the project's warning flags, and with -ffast-math: the
 * non-finite tests must pass there too (the checks look at bits, not at isnan).
 *
 * Prints one line per failed check (file:line, what, got and expected) and exits 1 on any.
 */
#include <stdio.h>

#include "../hc_runtime.h"

static int failures = 0;
static int checks = 0;

#define CHECK(cond, ...)                                          \
    do {                                                          \
        ++checks;                                                 \
        if (!(cond)) {                                            \
            ++failures;                                           \
            printf("%s:%d: FAILED %s: ", __FILE__, __LINE__, #cond); \
            printf(__VA_ARGS__);                                  \
            printf("\n");                                         \
        }                                                         \
    } while (0)

static float from_bits(uint32_t u)
{
    union { float f; uint32_t u; } v;
    v.u = u;
    return v.f;
}

static void test_bits(void)
{
    CHECK(hc_float_bits(1.0f) == 0x3f800000u, "got 0x%08lx", (unsigned long)hc_float_bits(1.0f));
    CHECK(hc_float_bits(-0.0f) == 0x80000000u, "got 0x%08lx", (unsigned long)hc_float_bits(-0.0f));
    CHECK(hc_float_bits(from_bits(0x00000001u)) == 0x00000001u, "subnormal bits changed");
}

static void test_nonfinite(void)
{
    const uint32_t bad[] = {0x7f800000u, 0xff800000u, 0x7fc00000u, 0xffc00000u, 0x7f800001u, 0x7fffffffu};
    const uint32_t good[] = {0x00000000u, 0x80000000u, 0x00000001u, 0x007fffffu, 0x7f7fffffu,
                             0xff7fffffu, 0x3f800000u, 0x80800000u};
    size_t i, pos;
    for (i = 0; i < sizeof bad / sizeof bad[0]; ++i) {
        CHECK(hc_is_nonfinite(from_bits(bad[i])), "0x%08lx is not finite", (unsigned long)bad[i]);
    }
    for (i = 0; i < sizeof good / sizeof good[0]; ++i) {
        CHECK(!hc_is_nonfinite(from_bits(good[i])), "0x%08lx is finite", (unsigned long)good[i]);
    }
    /* one bad element anywhere in a vector is found; a clean vector passes */
    for (i = 0; i < sizeof bad / sizeof bad[0]; ++i) {
        for (pos = 0; pos < 5; ++pos) {
            float x[5] = {1.0f, -2.0f, 0.0f, 3.5f, 1e30f};
            x[pos] = from_bits(bad[i]);
            CHECK(hc_any_nonfinite(5, x), "0x%08lx at %lu missed", (unsigned long)bad[i], (unsigned long)pos);
        }
    }
    {
        const float x[5] = {1.0f, -2.0f, 0.0f, 3.5f, 3.4e38f};
        CHECK(!hc_any_nonfinite(5, x), "finite vector flagged");
    }
}

static void test_dense(void)
{
    /* W = [[1, 2, 3], [-4, 5, -6]] (out 2, in 3), stored transposed as [in][out] */
    const float wt[3 * 2] = {1.0f, -4.0f, 2.0f, 5.0f, 3.0f, -6.0f};
    const float b[2] = {0.5f, -1.0f};
    const float x[3] = {1.0f, 2.0f, 3.0f};
    float y[2];
    hc_dense(3, 2, wt, b, x, y, 0);
    CHECK(y[0] == 14.5f && y[1] == -13.0f, "got %g %g, expected 14.5 -13", (double)y[0], (double)y[1]);
    hc_dense(3, 2, wt, b, x, y, 1);
    CHECK(y[0] == 14.5f && y[1] == 0.0f, "relu: got %g %g, expected 14.5 0", (double)y[0], (double)y[1]);
#ifndef __FAST_MATH__
    {
        /* Each output accumulates from its bias in input order: 1 + 1e8 rounds to 1e8, so
         * the result is 0, where another order would give 1. */
        const float wt1[2] = {1e8f, -1e8f};
        const float b1[1] = {1.0f};
        const float x1[2] = {1.0f, 1.0f};
        float y1[1];
        hc_dense(2, 1, wt1, b1, x1, y1, 0);
        CHECK(y1[0] == 0.0f, "axpy order: got %g, expected 0", (double)y1[0]);
    }
    {
        /* ReLU keeps NaN (as torch does); it does not hide it as 0 */
        const float wt2[1] = {1.0f};
        const float b2[1] = {0.0f};
        float x2[1], y2[1];
        x2[0] = from_bits(0x7fc00000u);
        hc_dense(1, 1, wt2, b2, x2, y2, 1);
        CHECK(hc_is_nonfinite(y2[0]), "relu(NaN) gave %g", (double)y2[0]);
    }
    {
        /* ReLU in the blocks (outputs 0..15, one panel) and in the scalar tail (16..18) alike:
         * -0 stays -0 and NaN stays NaN (the scalar (y < 0) ? 0 : y), a negative becomes +0.
         * W = 0 and x = -1, so each product is -0 and y is its bias, -0 + -0 = -0 included. */
        const float wt3[19] = {0.0f};
        const float x3[1] = {-1.0f};
        float b3[19], y3[19];
        size_t j, wrong = 19;
        for (j = 0; j < 19; ++j) {
            const uint32_t pattern[4] = {0x80000000u, 0x7fc00001u, 0xbfc00000u, 0x40200000u};
            b3[j] = from_bits(pattern[j % 4]);
        }
        hc_dense(1, 19, wt3, b3, x3, y3, 1);
        for (j = 19; j > 0; --j) {
            const uint32_t got = hc_float_bits(y3[j - 1]);
            const int ok = ((j - 1) % 4 == 0) ? got == 0x80000000u : ((j - 1) % 4 == 1) ? hc_is_nonfinite(y3[j - 1])
                         : ((j - 1) % 4 == 2) ? got == 0x00000000u : got == 0x40200000u;
            wrong = ok ? wrong : j - 1;
        }
        CHECK(wrong == 19, "relu of output %lu: 0x%08lx", (unsigned long)wrong,
              (unsigned long)hc_float_bits(y3[wrong < 19 ? wrong : 0]));
    }
#endif
}

static void test_argmax(void)
{
    const float tie[4] = {1.0f, 3.0f, 3.0f, 2.0f};
    const float last[3] = {-3.0f, -2.0f, -1.0f};
    const float one[1] = {-5.0f};
    const float all_equal[5] = {7.0f, 7.0f, 7.0f, 7.0f, 7.0f};
    const float zeros[2] = {-0.0f, 0.0f};
    CHECK(hc_argmax_first(4, tie) == 1, "tie: got %lu, expected 1", (unsigned long)hc_argmax_first(4, tie));
    CHECK(hc_argmax_first(3, last) == 2, "got %lu, expected 2", (unsigned long)hc_argmax_first(3, last));
    CHECK(hc_argmax_first(1, one) == 0, "got %lu, expected 0", (unsigned long)hc_argmax_first(1, one));
    CHECK(hc_argmax_first(5, all_equal) == 0, "got %lu", (unsigned long)hc_argmax_first(5, all_equal));
    CHECK(hc_argmax_first(2, zeros) == 0, "-0 == +0 is a tie: got %lu", (unsigned long)hc_argmax_first(2, zeros));
}

static void test_dot_and_action(void)
{
    const float w[3] = {1.0f, 2.0f, -1.0f};
    const float x[3] = {3.0f, 0.5f, 4.0f};
    float out[3];
    float dst[3] = {9.0f, 9.0f, 9.0f};
    CHECK(hc_dot(3, w, x) == 0.0f, "got %g", (double)hc_dot(3, w, x));
#ifndef __FAST_MATH__
    {
        /* index order: (0 + 1) + 1e8 rounds to 1e8, minus 1e8 is 0 (pairwise would give 1) */
        const float ones[3] = {1.0f, 1.0f, 1.0f};
        const float big[3] = {1.0f, 1e8f, -1e8f};
        CHECK(hc_dot(3, ones, big) == 0.0f, "dot order: got %g, expected 0", (double)hc_dot(3, ones, big));
    }
#endif
    CHECK(hc_tanh_action(0.0f, -1.0f, 1.0f) == 0.0f, "got %g", (double)hc_tanh_action(0.0f, -1.0f, 1.0f));
    CHECK(hc_tanh_action(0.0f, -2.0f, 4.0f) == 1.0f, "got %g", (double)hc_tanh_action(0.0f, -2.0f, 4.0f));
    CHECK(hc_tanh_action(100.0f, -2.0f, 4.0f) == 4.0f, "got %g", (double)hc_tanh_action(100.0f, -2.0f, 4.0f));
    CHECK(hc_tanh_action(-100.0f, -2.0f, 4.0f) == -2.0f, "got %g", (double)hc_tanh_action(-100.0f, -2.0f, 4.0f));
    {
        const float t = hc_tanh_action(0.5f, -1.0f, 1.0f);
        CHECK(t > 0.46211f && t < 0.46212f, "tanh(0.5) gave %.9g", (double)t);
    }
    hc_mul(3, w, x, out);
    CHECK(out[0] == 3.0f && out[1] == 1.0f && out[2] == -4.0f, "mul: %g %g %g", (double)out[0], (double)out[1],
          (double)out[2]);
    hc_copy(2, x, dst);
    CHECK(dst[0] == 3.0f && dst[1] == 0.5f && dst[2] == 9.0f, "copy: %g %g %g", (double)dst[0], (double)dst[1],
          (double)dst[2]);
    hc_fill(2, -0.0f, dst);
    CHECK(hc_float_bits(dst[0]) == 0x80000000u && dst[2] == 9.0f, "fill wrote the wrong values");
    {
        /* zlib.crc32(struct.pack("<3f", 1.0, -0.0, 2.5)) == 0x3ee615cd */
        const float v[3] = {1.0f, -0.0f, 2.5f};
        const uint32_t crc = hc_crc32_floats(0xFFFFFFFFu, 3, v) ^ 0xFFFFFFFFu;
        CHECK(crc == 0x3ee615cdu, "crc32 0x%08lx", (unsigned long)crc);
    }
}

int main(void)
{
    test_bits();
    test_nonfinite();
    test_dense();
    test_argmax();
    test_dot_and_action();
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
