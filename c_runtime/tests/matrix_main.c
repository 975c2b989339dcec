/*
 * matrix_main.c - every output of the generated controller, for tests/test_build_matrix.py, which
 * builds this file with many compilers, standards and flags and compares the bits.
 *
 * For each observation it records, as 32-bit words (floats by their bits):
 *   hc_policy_act:          k, action[A]
 *   hc_policy_logits:       k, logits[d_G]
 *   hc_policy_act_subpolicy for every k: code, action[A]
 *   hc_policy_explain:      k, runner_up, margin, pre[A], bias[A], contributions[A][n], action[A]
 * and first runs hc_policy_selftest_report().
 *
 * Hosted (the default, C or C++): observations from the file argv[1] (float32 rows), the words
 * written to the file argv[2], and on stdout one line
 *     selftest FAILED VECTOR OUTPUT ELEMENT EXPECTED GOT
 * With -DHC_MATRIX_TABLE (a target, or a freestanding build): the observations from
 * matrix_obs.h (HC_MATRIX_N rows, hc_matrix_obs[][]; act_subpolicy and explain only on every
 * HC_MATRIX_FULL_EVERY-th), the words folded into a CRC-32 (zlib's, of their little-endian
 * bytes; every NaN as 0x7fc00000) and written through hc_write(), one line each:
 *     selftest FAILED VECTOR OUTPUT ELEMENT EXPECTED GOT
 *     matrix N CRC
 * then hc_exit(failed). hc_write and hc_exit come from c_runtime/firmware/startup.c on a
 * Cortex-M; with -DHC_MATRIX_LINUX_START this file has its own _start, write and exit (x86-64
 * Linux system calls), so it links with -nostdlib -ffreestanding and nothing but libgcc.
 * Nothing here needs the C library in the table builds: no memset, memcpy or printf.
 */
#include <stdint.h>
#include <stddef.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"

#define A HC_POLICY_ACT_DIM
#define D HC_POLICY_NUM_SUBPOLICIES
#define N_OBS HC_POLICY_OBS_DIM

static uint32_t bits_of(float x)
{
    union { float f; uint32_t u; } v;
    v.f = x;
    return v.u;
}

/* Where the words go: a file (hosted) or a CRC (table builds). */
static void put_word(uint32_t w);

static void put_float(float x)
{
#if defined(HC_MATRIX_TABLE)
    /* A NaN made by the arithmetic (huge inputs: inf - inf in the logits) has the core's sign and
     * payload (x86's is 0xffc00000, Arm's 0x7fc00000): the table builds, which run on other
     * cores than the host, fold every NaN in as 0x7fc00000. */
    if ((bits_of(x) & 0x7fffffffu) > 0x7f800000u) {
        put_word(0x7fc00000u);
        return;
    }
#endif
    put_word(bits_of(x));
}

static void put_floats(size_t n, const float *x)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        put_float(x[i]);
    }
}

static void put_int(int v)
{
    put_word((uint32_t)v);
}

/* One observation's words; with full == 0, act's and logits' only. */
static void record(const float *obs, int full)
{
    float action[A], logits[D];
    hc_policy_explanation e;
    int j;
    put_int(hc_policy_act(obs, action));
    put_floats(A, action);
    put_int(hc_policy_logits(obs, logits));
    put_floats(D, logits);
    if (!full) {
        return;
    }
    for (j = 0; j < D; ++j) {
        put_int(hc_policy_act_subpolicy(j, obs, action));
        put_floats(A, action);
    }
    put_int(hc_policy_explain(obs, &e));
    put_int(e.runner_up);
    put_float(e.margin);
    put_floats(A, e.pre);
    put_floats(A, e.bias);
    put_floats((size_t)A * N_OBS, &e.contributions[0][0]);
    put_floats(A, e.action);
}

#if !defined(HC_MATRIX_TABLE)

#include <stdio.h>

static FILE *out_file;

static void put_word(uint32_t w)
{
    unsigned char b[4];
    b[0] = (unsigned char)(w & 0xFFu);
    b[1] = (unsigned char)((w >> 8) & 0xFFu);
    b[2] = (unsigned char)((w >> 16) & 0xFFu);
    b[3] = (unsigned char)(w >> 24);
    (void)fwrite(b, 1, 4, out_file);
}

int main(int argc, char **argv)
{
    float obs[N_OBS];
    hc_policy_selftest_failure f;
    int failed;
    FILE *in;
    if (argc != 3) {
        return 2;
    }
    failed = hc_policy_selftest_report(&f);
    printf("selftest %d %d %s %d %08lx %08lx\n", failed, f.vector, hc_policy_selftest_output_name(f.output),
           f.element, (unsigned long)f.expected, (unsigned long)f.got);
    in = fopen(argv[1], "rb");
    out_file = fopen(argv[2], "wb");
    if (in == NULL || out_file == NULL) {
        return 2;
    }
    while (fread(obs, sizeof obs, 1, in) == 1) {
        record(obs, 1);
    }
    fclose(in);
    return fclose(out_file) == 0 ? failed != 0 : 2;
}

#else /* HC_MATRIX_TABLE */

#include "matrix_obs.h"

#ifdef __cplusplus
extern "C" {
#endif
void hc_write(const char *text);
void hc_exit(int failed);
int main(void);
#ifdef __cplusplus
}
#endif

static uint32_t crc = 0xFFFFFFFFu;

static void put_word(uint32_t w)
{
    unsigned byte, bit;
    for (byte = 0u; byte < 4u; ++byte) {
        crc ^= (w >> (8u * byte)) & 0xFFu;
        for (bit = 0u; bit < 8u; ++bit) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
}

static char *put_str(char *p, const char *s)
{
    while (*s != '\0') {
        *p++ = *s++;
    }
    return p;
}

static char *put_hex(char *p, uint32_t v)
{
    int i;
    for (i = 7; i >= 0; --i) {
        *p++ = "0123456789abcdef"[(v >> (4 * i)) & 0xFu];
    }
    return p;
}

static char *put_dec(char *p, int v)
{
    char digits[12];
    int n = 0;
    uint32_t u = v < 0 ? 0u - (uint32_t)v : (uint32_t)v;
    if (v < 0) {
        *p++ = '-';
    }
    do {
        digits[n++] = (char)('0' + (int)(u % 10u));
        u /= 10u;
    } while (u != 0u);
    while (n > 0) {
        *p++ = digits[--n];
    }
    return p;
}

int main(void)
{
    char line[128], *p;
    hc_policy_selftest_failure f;
    const int failed = hc_policy_selftest_report(&f);
    size_t i;
    p = put_str(line, "selftest ");
    p = put_dec(p, failed);
    p = put_str(p, " ");
    p = put_dec(p, f.vector);
    p = put_str(p, " ");
    p = put_str(p, hc_policy_selftest_output_name(f.output));
    p = put_str(p, " ");
    p = put_dec(p, f.element);
    p = put_str(p, " ");
    p = put_hex(p, f.expected);
    p = put_str(p, " ");
    p = put_hex(p, f.got);
    p = put_str(p, "\n");
    *p = '\0';
    hc_write(line);
    for (i = 0; i < HC_MATRIX_N; ++i) {
        record(hc_matrix_obs[i], i % HC_MATRIX_FULL_EVERY == 0);
    }
    p = put_str(line, "matrix ");
    p = put_dec(p, (int)HC_MATRIX_N);
    p = put_str(p, " ");
    p = put_hex(p, crc ^ 0xFFFFFFFFu);
    p = put_str(p, "\n");
    *p = '\0';
    hc_write(line);
    hc_exit(failed != 0);
    return 0;
}

#if defined(HC_MATRIX_LINUX_START)
/* x86-64 Linux, no C library: write(2) and exit_group(2) as system calls, and the entry point. */
static long sys3(long n, long a, long b, long c)
{
    long r;
    __asm__ volatile("syscall" : "=a"(r) : "a"(n), "D"(a), "S"(b), "d"(c) : "rcx", "r11", "memory");
    return r;
}

void hc_write(const char *text)
{
    size_t n = 0;
    while (text[n] != '\0') {
        ++n;
    }
    (void)sys3(1, 1, (long)text, (long)n);
}

void hc_exit(int failed)
{
    for (;;) {
        (void)sys3(231, failed, 0, 0);
    }
}

void _start(void);
/* The kernel enters with the stack 16-byte aligned, not as after a call. */
__attribute__((force_align_arg_pointer)) void _start(void)
{
    (void)main();
    hc_exit(1);
}
#endif

#endif /* HC_MATRIX_TABLE */
