/*
 * quant_host.c - a host driver for a generated integer controller hc_policy.h, for
 * tests/test_quant.py: observations on stdin, results on stdout, both raw little-endian.
 *
 *   quant_host q   stdin: int32 N, then N x HC_POLICY_OBS_DIM int16 obs_q
 *                  stdout per row: int32 k, ACT_DIM int16 action_q, NUM_SUBPOLICIES int32 logits
 *   quant_host f   stdin: int32 N, then N x HC_POLICY_OBS_DIM float32 obs
 *                  stdout per row: int32 k, ACT_DIM float32 action, OBS_DIM int16 obs_q
 *   quant_host s   stdin: int32 N, then N x (int32 k, OBS_DIM int16 obs_q)
 *                  stdout per row: int32 return, ACT_DIM int16 action_q (hc_policy_act_subpolicy_q)
 *   quant_host w   stdin: int32 N, then N x (int32 k, OBS_DIM int32 obs32)
 *                  stdout per row: int32 k, ACT_DIM int16 action_q (hc_policy_act_q32), then
 *                  int32 return, ACT_DIM int16 action_q (hc_policy_act_subpolicy_q32 with that k)
 *   quant_host n   no input: the NULL and bad-argument conventions; prints "null: N failed"
 *                  (one line per failed check before it) and exits 1 if N > 0
 */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"

static int read_all(void *p, size_t size)
{
    return fread(p, 1, size, stdin) == size;
}

static int failed = 0;

static void check(int ok, const char *what)
{
    if (!ok) {
        printf("failed: %s\n", what);
        ++failed;
    }
}

static int same_action_q(const int16_t *a)
{
    int i;
    for (i = 0; i < HC_POLICY_ACT_DIM; ++i) {
        if (a[i] != hc_policy_safe_action_q[i]) {
            return 0;
        }
    }
    return 1;
}

static int same_action(const float *a)
{
    int i;
    for (i = 0; i < HC_POLICY_ACT_DIM; ++i) {
        if (memcmp(&a[i], &hc_policy_safe_action[i], sizeof a[i]) != 0) {
            return 0;
        }
    }
    return 1;
}

static int null_conventions(void)
{
    int16_t obs_q[HC_POLICY_OBS_DIM] = {0}, action_q[HC_POLICY_ACT_DIM];
    float obs[HC_POLICY_OBS_DIM] = {0.0f}, action[HC_POLICY_ACT_DIM];
    int32_t logits[HC_POLICY_NUM_SUBPOLICIES];
    int i;
    memset(action_q, 0x55, sizeof action_q);
    check(hc_policy_act_q(NULL, action_q) == HC_POLICY_ERR_NULL && same_action_q(action_q), "act_q(NULL obs_q)");
    check(hc_policy_act_q(obs_q, NULL) == HC_POLICY_ERR_NULL, "act_q(NULL action_q)");
    memset(action, 0x55, sizeof action);
    check(hc_policy_act(NULL, action) == HC_POLICY_ERR_NULL && same_action(action), "act(NULL obs)");
    check(hc_policy_act(obs, NULL) == HC_POLICY_ERR_NULL, "act(NULL action)");
    memset(action_q, 0x55, sizeof action_q);
    check(hc_policy_act_subpolicy_q(HC_POLICY_NUM_SUBPOLICIES, obs_q, action_q) == HC_POLICY_ERR_BAD_SUBPOLICY
          && same_action_q(action_q), "act_subpolicy_q(k = d_G)");
    check(hc_policy_act_subpolicy_q(-1, obs_q, action_q) == HC_POLICY_ERR_BAD_SUBPOLICY, "act_subpolicy_q(-1)");
    check(hc_policy_act_subpolicy_q(0, NULL, action_q) == HC_POLICY_ERR_NULL && same_action_q(action_q),
          "act_subpolicy_q(NULL obs_q)");
    memset(logits, 0x55, sizeof logits);
    check(hc_policy_logits_q(NULL, logits) == HC_POLICY_ERR_NULL, "logits_q(NULL obs_q)");
    for (i = 0; i < HC_POLICY_NUM_SUBPOLICIES; ++i) {
        check(logits[i] == 0, "logits_q(NULL obs_q) writes zeros");
    }
    check(hc_policy_logits_q(obs_q, NULL) == HC_POLICY_ERR_NULL, "logits_q(NULL logits)");
    check(hc_policy_quantize_obs(NULL, obs_q) == HC_POLICY_ERR_NULL, "quantize_obs(NULL obs)");
    check(hc_policy_quantize_obs(obs, NULL) == HC_POLICY_ERR_NULL, "quantize_obs(NULL obs_q)");
    check(hc_policy_dequantize_action(NULL, action) == HC_POLICY_ERR_NULL, "dequantize_action(NULL)");
    printf("null: %d failed\n", failed);
    return failed != 0;
}

int main(int argc, char **argv)
{
    int32_t n, r;
    const char mode = argc > 1 ? argv[1][0] : 'q';
    if (mode == 'n') {
        return null_conventions();
    }
    if (!read_all(&n, sizeof n) || n < 0) {
        return 2;
    }
    for (r = 0; r < n; ++r) {
        int32_t k;
        if (mode == 'q') {
            int16_t obs_q[HC_POLICY_OBS_DIM], action_q[HC_POLICY_ACT_DIM];
            int32_t logits[HC_POLICY_NUM_SUBPOLICIES];
            if (!read_all(obs_q, sizeof obs_q)) {
                return 2;
            }
            k = hc_policy_act_q(obs_q, action_q);
            if (hc_policy_logits_q(obs_q, logits) != k) {
                return 3;
            }
            fwrite(&k, sizeof k, 1, stdout);
            fwrite(action_q, sizeof action_q, 1, stdout);
            fwrite(logits, sizeof logits, 1, stdout);
        } else if (mode == 'f') {
            float obs[HC_POLICY_OBS_DIM], action[HC_POLICY_ACT_DIM];
            int16_t obs_q[HC_POLICY_OBS_DIM];
            if (!read_all(obs, sizeof obs)) {
                return 2;
            }
            k = hc_policy_act(obs, action);
            (void)hc_policy_quantize_obs(obs, obs_q);
            fwrite(&k, sizeof k, 1, stdout);
            fwrite(action, sizeof action, 1, stdout);
            fwrite(obs_q, sizeof obs_q, 1, stdout);
        } else if (mode == 'w') {
            int32_t obs32[HC_POLICY_OBS_DIM];
            int16_t action_q[HC_POLICY_ACT_DIM], forced_q[HC_POLICY_ACT_DIM];
            int32_t want;
            if (!read_all(&want, sizeof want) || !read_all(obs32, sizeof obs32)) {
                return 2;
            }
            k = hc_policy_act_q32(obs32, action_q);
            fwrite(&k, sizeof k, 1, stdout);
            fwrite(action_q, sizeof action_q, 1, stdout);
            k = hc_policy_act_subpolicy_q32((int)want, obs32, forced_q);
            fwrite(&k, sizeof k, 1, stdout);
            fwrite(forced_q, sizeof forced_q, 1, stdout);
        } else {
            int16_t obs_q[HC_POLICY_OBS_DIM], action_q[HC_POLICY_ACT_DIM];
            int32_t want;
            if (!read_all(&want, sizeof want) || !read_all(obs_q, sizeof obs_q)) {
                return 2;
            }
            k = hc_policy_act_subpolicy_q((int)want, obs_q, action_q);
            fwrite(&k, sizeof k, 1, stdout);
            fwrite(action_q, sizeof action_q, 1, stdout);
        }
    }
    return fflush(stdout) != 0;
}
