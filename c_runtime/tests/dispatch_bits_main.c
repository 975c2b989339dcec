/*
 * The bits of a generated hc_policy.h on many observations, for tests/test_x86_dispatch.py:
 * built once as the default header and once per clone of HC_POLICY_X86_DISPATCH (each forced
 * with -DHC_X86_FORCE_LEVEL, or chosen at run time), and the outputs compared byte for byte.
 *
 * argv[1]: float32 observations [n][OBS_DIM]; argv[2]: where to write, for each observation,
 * hc_policy_act's return code (int32) and action, then hc_policy_logits' code and logits, as
 * raw little-endian bytes. Prints "N observations, level L" (L = hc_x86_level(), or -1 for a
 * build without the dispatch).
 */
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"

#include <stdio.h>

int main(int argc, char **argv)
{
    float obs[HC_POLICY_OBS_DIM], action[HC_POLICY_ACT_DIM], logits[HC_POLICY_NUM_SUBPOLICIES];
    long n = 0;
    int level = -1;
    FILE *in, *out;
    if (argc != 3 || (in = fopen(argv[1], "rb")) == NULL || (out = fopen(argv[2], "wb")) == NULL) {
        return 2;
    }
    while (fread(obs, sizeof obs, 1, in) == 1) {
        const int32_t k_act = (int32_t)hc_policy_act(obs, action);
        const int32_t k_logits = (int32_t)hc_policy_logits(obs, logits);
        if (fwrite(&k_act, sizeof k_act, 1, out) != 1 || fwrite(action, sizeof action, 1, out) != 1 ||
            fwrite(&k_logits, sizeof k_logits, 1, out) != 1 || fwrite(logits, sizeof logits, 1, out) != 1) {
            return 2;
        }
        ++n;
    }
#ifdef HC_POLICY_X86_DISPATCH_ON
    level = hc_x86_level();
#endif
    fclose(in);
    if (fclose(out) != 0) {
        return 2;
    }
    printf("%ld observations, level %d\n", n, level);
    return 0;
}
