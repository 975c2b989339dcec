/*
 * tanh_error.c - hc_tanhf (c_runtime/hc_runtime.h) against a correctly rounded float32 tanh,
 * over every float32 bit pattern. Built and run by benchmarks/tanh_error.py.
 *
 *   tanh_error scan THREADS      all 2^32 patterns: error histogram, worst input, NaN / Inf /
 *                                sign / symmetry / monotonicity failures, one "key value..."
 *                                line each
 *   tanh_error digest STRIDE THREADS
 *                                hc_tanhf of the patterns 0, STRIDE, 2 STRIDE, ... < 2^32 only,
 *                                as 64 partial digests (one per 2^26 patterns), to compare
 *                                builds bit for bit without storing their outputs
 *   tanh_error dump LO HI STRIDE  "pattern bits" of hc_tanhf for LO, LO + STRIDE, ... < HI
 *
 * The reference. (float)tanh((double)x) is the correctly rounded float unless tanh(x) lies
 * within the double's own error of a midpoint between two floats (glibc's tanh is within
 * 2 ulp of a double). Such inputs (|double - midpoint| <= 8 double ulps) are counted and
 * decided again with tanhl (x86's 80-bit long double, 11 more bits); one still within
 * 8 long-double ulps of the midpoint would be counted as unresolved. tanh is odd and
 * round-to-nearest is symmetric, so the reference for -x is minus that for x: each thread
 * walks |x| and evaluates hc_tanhf at both x and -x, 2^32 calls in all.
 */
#define _POSIX_C_SOURCE 200809L
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hc_runtime.h"

#define HIST 8           /* 0, 1, ..., HIST-2 ulps, and HIST-1 for "that many or more" */
#define BLOCK 0x10000u   /* patterns a thread takes at once, interleaved with the others */
#define CHUNKS 64u       /* digests: one per 2^26 patterns */

typedef struct {
    unsigned id, threads;
    uint64_t hist[HIST], busy[HIST];  /* all non-NaN inputs; those with 2^-12 <= |x| < 9.0109 */
    uint64_t nan_fail, inf_fail, sign_fail, symmetry_fail, monotonic_fail, near_midpoint, unresolved;
    uint32_t max_dist, max_dist_at;  /* integer ulps from the correctly rounded float */
    double max_err;                  /* |hc_tanhf(x) - tanh(x)| in ulps of the float tanh(x) */
    uint32_t max_err_at;
} scan_t;

typedef struct {
    unsigned id, threads;
    uint32_t stride;
    uint64_t chunk[CHUNKS];
} digest_t;

static float from_bits(uint32_t u)
{
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static uint32_t to_bits(float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return u;
}

/* The correctly rounded float32 tanh of a finite x >= 0, given d = tanh((double)x) (see the
 * top of the file). */
static float reference(float x, double d, scan_t *s)
{
    const float f = (float)d;
    const uint32_t fb = to_bits(f);
    const float lo = (double)f <= d ? f : from_bits(fb - 1u);
    const float hi = (double)f <= d ? from_bits(fb + 1u) : f;
    const double mid = ((double)lo + (double)hi) / 2.0;  /* exact: 25 bits */
    long double l, lmid;
    int e;
    if (d == 0.0) {
        return f;
    }
    (void)frexp(d, &e);
    if (fabs(d - mid) > ldexp(8.0, e - 53)) {
        return f;
    }
    s->near_midpoint++;
    l = tanhl((long double)x);
    lmid = (long double)mid;
    (void)frexpl(l, &e);
    if (fabsl(l - lmid) <= ldexpl(8.0L, e - 64)) {
        s->unresolved++;
    }
    return l < lmid ? lo : hi;
}

/* The size of one float ulp at t > 0 (the spacing of the floats in t's binade). */
static double float_ulp(double t)
{
    int e;
    (void)frexp(t, &e);                 /* t in [2^(e-1), 2^e) */
    return ldexp(1.0, (e - 1 < -126 ? -126 : e - 1) - 23);
}

static void count(scan_t *s, uint32_t u, uint32_t got, uint32_t want)
{
    const uint32_t dist = got > want ? got - want : want - got;
    const uint32_t mag = u & 0x7fffffffu;
    s->hist[dist < HIST - 1 ? dist : HIST - 1]++;
    if (mag >= 0x39800000u && mag < 0x41102cb4u) {
        s->busy[dist < HIST - 1 ? dist : HIST - 1]++;
    }
    if (dist > s->max_dist) {
        s->max_dist = dist;
        s->max_dist_at = u;
    }
}

/* Checks hc_tanhf at x and -x (x >= 0 with bits u); returns the bits of hc_tanhf(x). */
static uint32_t check(scan_t *s, uint32_t u)
{
    const float x = from_bits(u);
    const uint32_t y = to_bits(hc_tanhf(x));
    const uint32_t yn = to_bits(hc_tanhf(-x));
    s->symmetry_fail += yn != (y ^ 0x80000000u);
    if (u > 0x7f800000u) {  /* NaN: a quiet NaN with the same sign and payload */
        s->nan_fail += y != (u | 0x00400000u);
        s->nan_fail += yn != ((u | 0x80000000u) | 0x00400000u);
        return y;
    }
    if (u == 0x7f800000u) {  /* +-Inf: +-1 */
        s->inf_fail += y != 0x3f800000u;
        s->inf_fail += yn != 0xbf800000u;
        count(s, u, y, 0x3f800000u);
        count(s, u | 0x80000000u, yn, 0xbf800000u);
        return y;
    }
    if ((y & 0x80000000u) != 0u || (yn & 0x80000000u) == 0u) {
        s->sign_fail++;
        return y;
    }
    {
        const double t = tanh((double)x);
        const float ref = reference(x, t, s);
        count(s, u, y, to_bits(ref));
        count(s, u | 0x80000000u, yn & 0x7fffffffu, to_bits(ref));
        if (t > 0.0) {
            const double err = fabs((double)from_bits(y) - t) / float_ulp(t);
            if (err > s->max_err) {
                s->max_err = err;
                s->max_err_at = u;
            }
        }
    }
    return y;
}

static void *scan_thread(void *arg)
{
    scan_t *s = arg;
    uint32_t block;
    for (block = s->id; block < 0x80000000u / BLOCK; block += s->threads) {
        /* monotonic: for 0 <= x < x' <= Inf, consecutive patterns, hc_tanhf(x) <= hc_tanhf(x')
         * (with the symmetry check, this covers x < 0 too) */
        uint32_t u, prev = block == 0u ? 0u : to_bits(hc_tanhf(from_bits(block * BLOCK - 1u)));
        for (u = block * BLOCK; u < (block + 1u) * BLOCK; ++u) {
            const uint32_t y = check(s, u);
            if (u <= 0x7f800000u && from_bits(y) < from_bits(prev)) {
                s->monotonic_fail++;
            }
            prev = y;
        }
    }
    return NULL;
}

/* splitmix64's finaliser of (pattern, output bits): the partial digests are sums of these,
 * so the order in which threads add them does not matter. */
static uint64_t mix(uint32_t u, uint32_t bits)
{
    uint64_t z = ((uint64_t)u << 32 | bits) + 0x9e3779b97f4a7c15u;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9u;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebu;
    return z ^ (z >> 31);
}

static void *digest_thread(void *arg)
{
    digest_t *d = arg;
    uint64_t j;
    for (j = d->id; j * d->stride <= 0xffffffffu; j += d->threads) {
        const uint32_t u = (uint32_t)(j * d->stride);
        d->chunk[u >> 26] += mix(u, to_bits(hc_tanhf(from_bits(u))));
    }
    return NULL;
}

static int run_threads(unsigned n, void *(*fn)(void *), void *args, size_t size)
{
    pthread_t tid[64];
    unsigned i;
    for (i = 0; i < n; ++i) {
        if (pthread_create(&tid[i], NULL, fn, (char *)args + i * size) != 0) {
            fprintf(stderr, "tanh_error: pthread_create failed\n");
            return 1;
        }
    }
    for (i = 0; i < n; ++i) {
        pthread_join(tid[i], NULL);
    }
    return 0;
}

static unsigned threads_arg(const char *text)
{
    const unsigned long n = strtoul(text, NULL, 0);
    return n < 1u ? 1u : n > 64u ? 64u : (unsigned)n;
}

static int scan(unsigned threads)
{
    scan_t s[64], all;
    unsigned i, h;
    memset(s, 0, sizeof s);
    for (i = 0; i < threads; ++i) {
        s[i].id = i;
        s[i].threads = threads;
    }
    if (run_threads(threads, scan_thread, s, sizeof s[0]) != 0) {
        return 1;
    }
    all = s[0];
    for (i = 1; i < threads; ++i) {
        for (h = 0; h < HIST; ++h) {
            all.hist[h] += s[i].hist[h];
            all.busy[h] += s[i].busy[h];
        }
        all.nan_fail += s[i].nan_fail;
        all.inf_fail += s[i].inf_fail;
        all.sign_fail += s[i].sign_fail;
        all.symmetry_fail += s[i].symmetry_fail;
        all.monotonic_fail += s[i].monotonic_fail;
        all.near_midpoint += s[i].near_midpoint;
        all.unresolved += s[i].unresolved;
        if (s[i].max_dist > all.max_dist || (s[i].max_dist == all.max_dist && s[i].max_dist_at < all.max_dist_at)) {
            all.max_dist = s[i].max_dist;
            all.max_dist_at = s[i].max_dist_at;
        }
        if (s[i].max_err > all.max_err) {
            all.max_err = s[i].max_err;
            all.max_err_at = s[i].max_err_at;
        }
    }
    printf("hist");
    for (h = 0; h < HIST; ++h) {
        printf(" %llu", (unsigned long long)all.hist[h]);
    }
    printf("\nbusy");
    for (h = 0; h < HIST; ++h) {
        printf(" %llu", (unsigned long long)all.busy[h]);
    }
    printf("\nmax_dist %u 0x%08x %.9g\n", all.max_dist, all.max_dist_at, (double)from_bits(all.max_dist_at));
    printf("max_err %.6f 0x%08x %.9g %.9g %.17g\n", all.max_err, all.max_err_at, (double)from_bits(all.max_err_at),
           (double)hc_tanhf(from_bits(all.max_err_at)), tanh((double)from_bits(all.max_err_at)));
    printf("nan_fail %llu\ninf_fail %llu\nsign_fail %llu\nsymmetry_fail %llu\nmonotonic_fail %llu\n",
           (unsigned long long)all.nan_fail, (unsigned long long)all.inf_fail, (unsigned long long)all.sign_fail,
           (unsigned long long)all.symmetry_fail, (unsigned long long)all.monotonic_fail);
    printf("near_midpoint %llu\nunresolved %llu\n", (unsigned long long)all.near_midpoint,
           (unsigned long long)all.unresolved);
    return 0;
}

static int digest(uint32_t stride, unsigned threads)
{
    digest_t d[64];
    unsigned i, c;
    memset(d, 0, sizeof d);
    for (i = 0; i < threads; ++i) {
        d[i].id = i;
        d[i].threads = threads;
        d[i].stride = stride;
    }
    if (run_threads(threads, digest_thread, d, sizeof d[0]) != 0) {
        return 1;
    }
    printf("digest %u", stride);
    for (c = 0; c < CHUNKS; ++c) {
        uint64_t sum = 0;
        for (i = 0; i < threads; ++i) {
            sum += d[i].chunk[c];
        }
        printf(" %016llx", (unsigned long long)sum);
    }
    printf("\n");
    return 0;
}

static int dump(uint64_t lo, uint64_t hi, uint64_t stride)
{
    uint64_t u;
    for (u = lo; u < hi; u += stride) {
        printf("%08x %08x\n", (uint32_t)u, to_bits(hc_tanhf(from_bits((uint32_t)u))));
    }
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 3 && strcmp(argv[1], "scan") == 0) {
        return scan(threads_arg(argv[2]));
    }
    if (argc == 4 && strcmp(argv[1], "digest") == 0) {
        return digest((uint32_t)strtoul(argv[2], NULL, 0), threads_arg(argv[3]));
    }
    if (argc == 5 && strcmp(argv[1], "dump") == 0) {
        return dump(strtoull(argv[2], NULL, 0), strtoull(argv[3], NULL, 0), strtoull(argv[4], NULL, 0));
    }
    fprintf(stderr, "usage: tanh_error scan THREADS | digest STRIDE THREADS | dump LO HI STRIDE\n");
    return 2;
}
