/*
 * A generated header's gate (hc_policy.h, 3 dense layers) against the axpy kernel it replaced
 * (dense_reference.h), bit for bit, with -DHIDDEN= the width of both hidden layers. Built and
 * run by tests/test_c_runtime.py.
 *
 * argv[1] is a file of float32: for each of the 3 layers its W^T [in][out] (the reference's
 * layout, from the policy, not from the header), then observations [n][OBS_DIM] to the end.
 * For every observation, non-finite and huge ones included:
 *   - hc_dense over the header's own tables (the panel layout) equals the reference, layer by
 *     layer (two NaNs count as equal whatever their payloads; all else in all 32 bits);
 *   - where the observation is finite, hc_policy_logits (the header's compile-time sizes)
 *     returns the reference logits, and the reference's first argmax, or -2 for non-finite
 *     logits; otherwise -1.
 */
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"

#include <stdio.h>

#include "dense_reference.h"

typedef char three_layers[(HC_POLICY_GATE_LAYERS == 3) ? 1 : -1];

static int same(float a, float b)
{
    const uint32_t ua = hc_float_bits(a), ub = hc_float_bits(b);
    const int nan_a = (ua & 0x7fffffffu) > 0x7f800000u, nan_b = (ub & 0x7fffffffu) > 0x7f800000u;
    return (nan_a && nan_b) || ua == ub;
}

static int differs(const char *what, long n, size_t width, const float *ref, const float *got)
{
    size_t j;
    for (j = 0; j < width; ++j) {
        if (!same(ref[j], got[j])) {
            printf("observation %ld, %s[%lu]: reference 0x%08lx, header 0x%08lx\n", n, what, (unsigned long)j,
                   (unsigned long)hc_float_bits(ref[j]), (unsigned long)hc_float_bits(got[j]));
            return 1;
        }
    }
    return 0;
}

int main(int argc, char **argv)
{
    static float ref_w[HC_POLICY_WEIGHT_BYTES / 4];
    const float *tables[3] = {hc_policy_gate_weight_t0, hc_policy_gate_weight_t1, hc_policy_gate_weight_t2};
    const float *biases[3] = {hc_policy_gate_bias0, hc_policy_gate_bias1, hc_policy_gate_bias2};
    float obs[HC_POLICY_OBS_DIM], logits[HC_POLICY_NUM_SUBPOLICIES];
    float ref[2][HC_POLICY_MAX_WIDTH], got[2][HC_POLICY_MAX_WIDTH];
    long n = 0, bad = 0, nonfinite = 0;
    const size_t weights = (size_t)HC_POLICY_OBS_DIM * HIDDEN + (size_t)HIDDEN * HIDDEN +
                           (size_t)HIDDEN * HC_POLICY_NUM_SUBPOLICIES;
    size_t off = 0;
    FILE *f;
    if (argc != 2 || (f = fopen(argv[1], "rb")) == NULL) {
        return 2;
    }
    if (fread(ref_w, sizeof(float), weights, f) != weights) {
        return 2;
    }
    while (fread(obs, sizeof obs, 1, f) == 1) {
        int k, k_ref = -1, err = 0;
        /* Layer by layer, with compile-time sizes (HIDDEN, from the command line). */
#define LAYER(l, in, out, from_ref, from_got)                                                        \
        hc_dense_reference(in, out, ref_w + off, biases[l], from_ref, ref[(l) % 2], (l) < 2);         \
        hc_dense(in, out, tables[l], biases[l], from_got, got[(l) % 2], (l) < 2);                      \
        err = err || differs((l) == 2 ? "logits" : "hidden layer", n, out, ref[(l) % 2], got[(l) % 2]); \
        off += (size_t)(in) * (out);
        off = 0;
        LAYER(0, HC_POLICY_OBS_DIM, HIDDEN, obs, obs)
        LAYER(1, HIDDEN, HIDDEN, ref[0], got[0])
        LAYER(2, HIDDEN, HC_POLICY_NUM_SUBPOLICIES, ref[1], got[1])
#undef LAYER
        k = hc_policy_logits(obs, logits);
        if (hc_any_nonfinite(HC_POLICY_OBS_DIM, obs)) {
            ++nonfinite;
            err = err || (k != HC_POLICY_ERR_NONFINITE_INPUT);
        } else {
            k_ref = hc_any_nonfinite(HC_POLICY_NUM_SUBPOLICIES, ref[0]) ? HC_POLICY_ERR_NONFINITE_LOGITS
                                                                        : (int)hc_argmax_first(HC_POLICY_NUM_SUBPOLICIES, ref[0]);
            err = err || differs("hc_policy_logits", n, HC_POLICY_NUM_SUBPOLICIES, ref[0], logits);
            if (k != k_ref) {
                printf("observation %ld: hc_policy_logits returned %d, reference %d\n", n, k, k_ref);
                err = 1;
            }
        }
        bad += err;
        ++n;
    }
    fclose(f);
    printf("%ld observations (%ld non-finite), %ld differ\n", n, nonfinite, bad);
    return bad != 0;
}
