/*
 * prims_host.c - hc_runtime_q.h's primitives on the host, for tests/test_quant.py: inputs on
 * stdin, results on stdout, raw little-endian.
 *
 *   prims_host r   stdin: int32 N, then N x (int32 a, int32 b, int32 e, int64 x, int32 e64)
 *                  stdout per row: int32 srdhm(a, b), int32 rdbp(a, e), int32 requantize(a, b, e),
 *                  int64 rdbp64(x, e64)   (0 <= e <= 31, 0 <= e64 <= 62)
 *   prims_host t   stdin: 513 int16 (the tanh table), int32 N, then N int32 u (|u| <= 8 * 2^20)
 *                  stdout: N int16 hc_q_tanh(u)
 */
#include <stdint.h>
#include <stdio.h>

#include "hc_runtime_q.h"

static int read_all(void *p, size_t size)
{
    return fread(p, 1, size, stdin) == size;
}

int main(int argc, char **argv)
{
    int32_t n, r;
    const char mode = argc > 1 ? argv[1][0] : 'r';
    int16_t table[HC_Q_TANH_ENTRIES];
    if (mode == 't' && !read_all(table, sizeof table)) {
        return 2;
    }
    if (!read_all(&n, sizeof n) || n < 0) {
        return 2;
    }
    for (r = 0; r < n; ++r) {
        if (mode == 't') {
            int32_t u;
            int16_t t;
            if (!read_all(&u, sizeof u)) {
                return 2;
            }
            t = hc_q_tanh(u, table);
            fwrite(&t, sizeof t, 1, stdout);
        } else {
            int32_t a, b, e, e64, out[3];
            int64_t x, y;
            if (!read_all(&a, 4) || !read_all(&b, 4) || !read_all(&e, 4) || !read_all(&x, 8) || !read_all(&e64, 4)) {
                return 2;
            }
            out[0] = hc_q_srdhm(a, b);
            out[1] = hc_q_rdbp(a, (int)e);
            out[2] = hc_q_requantize(a, b, (int)e);
            y = hc_q_rdbp64(x, (int)e64);
            fwrite(out, sizeof out, 1, stdout);
            fwrite(&y, sizeof y, 1, stdout);
        }
    }
    return fflush(stdout) != 0;
}
