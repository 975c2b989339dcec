/*
 * cmsis_nn_chain.c - CMSIS-NN's arm_fully_connected_s8 chain for the gate's layer shapes, timed on
 * an emulated board as hcexport's firmware times a step (c_runtime/firmware/hc_measure.c), for
 * benchmarks/bench_int8_cmsis.py. CMSIS-NN itself is not part of hcexport: the benchmark builds
 * this file with a checkout given by --cmsis-nn DIR.
 *
 * cmsis_chain_data.h (written by the benchmark) holds the shapes, int8 weights, int32 biases, one
 * multiplier and shift per layer and HC_CN_N int8 inputs. One step: every layer by
 * arm_fully_connected_s8 (int8 activations; the hidden layers clamp to [zero point, 127], the
 * quantised ReLU), then the first maximal logit: the gate alone, no float edge, no sub-policy.
 * It prints "steps cmsis_nn: n N, min A, median B, max C" (hc_print_summary).
 */
#include <stdint.h>
#include <stddef.h>

#include "arm_nnfunctions.h"
#include "hc_measure.h"
#include "cmsis_chain_data.h"

int main(void);
int hc_cn_step(const float *obs, float *action);

static int8_t hc_cn_buf[2][HC_CN_MAX];
static uint32_t hc_cn_insns[HC_CN_N];
static float hc_cn_action[1];

int hc_cn_step(const float *obs, float *action)
{
    const int8_t *x = (const int8_t *)obs;  /* each row: HC_CN_IN int8 inputs (see hc_cn_inputs) */
    cmsis_nn_context ctx = {NULL, 0};
    cmsis_nn_dims in_dims = {1, 1, 1, 0}, filter_dims = {0, 1, 1, 0}, bias_dims = {1, 1, 1, 0}, out_dims = {1, 1, 1, 0};
    int l, j, best = 0;
    int8_t *out = hc_cn_buf[0];
    (void)action;
    for (l = 0; l < HC_CN_LAYERS; ++l) {
        cmsis_nn_fc_params fc;
        cmsis_nn_per_tensor_quant_params q;
        fc.input_offset = l == 0 ? 0 : 128;  /* the hidden layers' zero point is -128 */
        fc.filter_offset = 0;
        fc.output_offset = l + 1 < HC_CN_LAYERS ? -128 : 0;
        fc.activation.min = -128;  /* for a hidden layer, its zero point: the ReLU */
        fc.activation.max = 127;
        q.multiplier = hc_cn_multiplier[l];
        q.shift = hc_cn_shift[l];
        in_dims.c = hc_cn_in[l];
        filter_dims.n = hc_cn_in[l];
        filter_dims.c = hc_cn_out[l];
        bias_dims.c = hc_cn_out[l];
        out_dims.c = hc_cn_out[l];
        out = hc_cn_buf[l % 2];
        (void)arm_fully_connected_s8(&ctx, &fc, &q, &in_dims, x, &filter_dims, hc_cn_weights[l], &bias_dims,
                                     hc_cn_biases[l], &out_dims, out);
        x = out;
    }
    for (j = 1; j < hc_cn_out[HC_CN_LAYERS - 1]; ++j) {
        if (out[j] > out[best]) {
            best = j;
        }
    }
    return best;
}

int main(void)
{
    (void)hc_timer_start();
    hc_time_steps(hc_cn_step, &hc_cn_inputs[0].f[0], HC_CN_N, sizeof hc_cn_inputs[0] / sizeof(float), hc_cn_action,
                  hc_cn_insns);
    hc_print_summary("cmsis_nn", hc_cn_insns, HC_CN_N);
    return 0;
}
