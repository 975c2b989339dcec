/* The SAC update's elementwise and small-tensor work, fused: hcexport/learn/kernels.py builds
 * this file into a shared library and calls it through ctypes. torch keeps the matmuls (the
 * critics, the actor's two MLPs) and draws every random number; everything between them,
 * which in torch is some 200 kernel calls an update on tensors of a few hundred floats, is a
 * handful of loops here.
 *
 *   hcx_actor_forward    the HC actor's squashed-normal sample and its log-probability, from
 *                        the gate's logits and the log-sigma MLP's output (model.HCActor.
 *                        sample_from): first maximal logit, or the hard straight-through
 *                        Gumbel-softmax of the actor update
 *   hcx_actor_backward   the actor loss's gradient (SAC's Algorithm 2 with the assignment
 *                        entropy bonus) in the logits, the log-sigma output, the coefficient
 *                        map and the shared bias
 *   hcx_td_target        the TD target
 *   hcx_critic_loss      the twin critics' mse loss and its gradient
 *   hcx_min_q            min(Q1, Q2) for the actor: the actor's and alpha's losses, and the
 *                        gradient in Q1 and Q2 (a tie splits it in half, as autograd does)
 *   hcx_adam             torch.optim.Adam's default step on one flat buffer
 *   hcx_polyak           target <- (1 - tau) target + tau critic
 *
 * Float32 throughout, in a fixed order, with -ffp-contract=off: the same inputs give the same
 * bits on every run. They are not torch's bits: libm's tanhf/expf/logf round otherwise than
 * torch's vectorised ones, and sums run in another order (tests/test_kernels.py holds each
 * function to autograd at float32 rounding). Every array is C-contiguous unless a stride (in
 * floats) comes with it. */

#include <math.h>
#include <stdint.h>

#define EXPORT __attribute__((visibility("default")))

/* The long elementwise loops (Adam, Polyak) are built twice where the toolchain can pick one at
 * load time (GNU ifunc): for AVX2 and for the baseline. Both round alike: every operation is
 * an IEEE one on one element, in the same order, and nothing is fused (-ffp-contract=off). */
#if defined(__x86_64__) && defined(__linux__) && defined(__GNUC__) && !defined(HCX_NO_CLONES)
#define VECTOR_LOOP __attribute__((target_clones("avx2", "default")))
#else
#define VECTOR_LOOP
#endif

EXPORT long hcx_kernels_version(void) { return 1; }

static float softplus(float z) { /* torch's softplus, beta 1, threshold 20 */
    return z > 20.0f ? z : log1pf(expf(z));
}

static float sigmoid(float z) {
    return 1.0f / (1.0f + expf(-z));
}

/* The action, its log-probability and the chosen sub-policy for each of B rows.
 *   x [B, n] (row stride xs), logits [B, d], lso [B, a]: the log-sigma MLP's output
 *   W [a*n, d], c [a*n]: the coefficient map (theta_k = W[:, k] h + c, viewed [a, n]); bias [a]
 *   expo [B, d]: Exp(1) draws for the Gumbel noise (-log expo), or NULL: the first maximal logit
 *   noise [B, a]: standard normal draws
 * Out: action [B, a] (row stride as_), logp [B], k [B], h [B] (the one-hot's value at k:
 * (1 - soft_k) + soft_k with Gumbel, as the straight-through sum rounds it, else 1), soft [B, d]
 * (Gumbel only), mu, std, u [B, a]: what hcx_actor_backward reads. */
EXPORT void hcx_actor_forward(long B, long n, long a, long d, const float *x, long xs, const float *logits,
                              const float *lso, const float *W, const float *c, const float *bias,
                              const float *expo, const float *noise, float tau, float lo, float hi,
                              float *action, long as_, float *logp, int32_t *k, float *h, float *soft,
                              float *mu, float *std, float *u) {
    const float half_log_2pi = 0.9189385332046727f, log2 = 0.6931471805599453f;
    for (long b = 0; b < B; b++) {
        const float *lg = logits + b * d, *xb = x + b * xs;
        long kb = 0;
        float hb = 1.0f;
        if (expo) {
            float *s = soft + b * d, top = -INFINITY, sum = 0.0f;
            for (long m = 0; m < d; m++) {
                s[m] = (lg[m] - logf(expo[b * d + m])) / tau;
                if (s[m] > top) top = s[m];
            }
            for (long m = 0; m < d; m++) {
                s[m] = expf(s[m] - top);
                sum += s[m];
            }
            for (long m = 0; m < d; m++) {
                s[m] /= sum;
                if (s[m] > s[kb]) kb = m;
            }
            hb = (1.0f - s[kb]) + s[kb];
        } else {
            for (long m = 1; m < d; m++)
                if (lg[m] > lg[kb]) kb = m;
        }
        k[b] = (int32_t)kb;
        h[b] = hb;
        float s1 = 0.0f, s2 = 0.0f;
        for (long i = 0; i < a; i++) {
            float pre = 0.0f;
            for (long j = 0; j < n; j++) {
                long row = i * n + j;
                pre += (c[row] + W[row * d + kb] * hb) * xb[j];
            }
            long o = b * a + i;
            float m_ = pre + bias[i];
            float t = tanhf(lso[o]);
            float sd = expf(lo + (hi - lo) * (t + 1.0f) / 2.0f);
            float uu = m_ + sd * noise[o];
            float r = (uu - m_) / sd;
            mu[o] = m_;
            std[o] = sd;
            u[o] = uu;
            action[b * as_ + i] = tanhf(uu);
            s1 += -0.5f * r * r - logf(sd) - half_log_2pi;
            s2 += 2.0f * (log2 - uu - softplus(-2.0f * uu));
        }
        logp[b] = s1 - s2;
    }
}

/* The gradient of the actor's loss
 *     L = mean_b(alpha logp_b - minQ_b) - lambda H(p),  p = mean_b onehot_b,
 * H(p) = -sum_m p_m log max(p_m, 1e-8), through the straight-through one-hots (the gradient
 * of the soft sample) and the squashed normal, u = mu + std noise, r = (u - mu) / std as the
 * forward computes it (autograd differentiates r in u, mu and std, not as noise).
 *   ga [B, a] (row stride gas): dL/d action, from the critics
 * Out: g_logits [B, d], g_lso [B, a]; g_W [a*n, d], g_c [a*n], g_bias [a] (overwritten);
 * H into scalars[2], and scalars[1] (hcx_min_q's loss) less lambda H: the actor's loss. */
EXPORT void hcx_actor_backward(long B, long n, long a, long d, const float *x, long xs, const float *lso,
                               const float *W, const int32_t *k, const float *h, const float *soft,
                               const float *mu, const float *std, const float *u, const float *noise,
                               const float *action, long as_, const float *ga, long gas, float alpha,
                               float lambda_assig, float tau, float lo, float hi, float *g_logits,
                               float *g_lso, float *g_W, float *g_c, float *g_bias, float *scalars) {
    const float inv_b = 1.0f / (float)B, g_logp = alpha / (float)B;
    for (long j = 0; j < a * n * d; j++) g_W[j] = 0.0f;
    for (long j = 0; j < a * n; j++) g_c[j] = 0.0f;
    for (long i = 0; i < a; i++) g_bias[i] = 0.0f;
    /* dL/dp_m of the entropy bonus, into g_logits' rows first (as the soft sample's gradient) */
    float g_p[d > 0 ? d : 1], p[d > 0 ? d : 1];
    for (long m = 0; m < d; m++) p[m] = 0.0f;
    for (long b = 0; b < B; b++) p[k[b]] += h[b];
    float H = 0.0f;
    for (long m = 0; m < d; m++) {
        p[m] *= inv_b;
        float pc = p[m] < 1e-8f ? 1e-8f : p[m];
        H -= p[m] * logf(pc);
        g_p[m] = lambda_assig * (logf(pc) + (p[m] >= 1e-8f ? p[m] / pc : 0.0f)) * inv_b;
    }
    scalars[2] = H;
    scalars[1] -= lambda_assig * H;
    for (long b = 0; b < B; b++) {
        const float *xb = x + b * xs;
        int32_t kb = k[b];
        float g_onehot[d > 0 ? d : 1];
        for (long m = 0; m < d; m++) g_onehot[m] = g_p[m];
        for (long i = 0; i < a; i++) {
            long o = b * a + i;
            float sd = std[o], uu = u[o], r = (uu - mu[o]) / sd, act = action[b * as_ + i];
            float g_u = g_logp * (-r / sd + 2.0f - 4.0f * sigmoid(-2.0f * uu))
                        + ga[b * gas + i] * (1.0f - act * act);
            float g_mu = g_logp * (r / sd) + g_u;
            float g_std = g_logp * (r * r / sd - 1.0f / sd) + g_u * noise[o];
            float t = tanhf(lso[o]);
            g_lso[o] = g_std * sd * ((hi - lo) / 2.0f) * (1.0f - t * t);
            g_bias[i] += g_mu;
            for (long j = 0; j < n; j++) { /* theta[i, j] = W[i n + j, k] h + c[i n + j] */
                long row = i * n + j;
                float g_theta = g_mu * xb[j];
                g_c[row] += g_theta;
                g_W[row * d + kb] += g_theta * h[b];
                for (long m = 0; m < d; m++) g_onehot[m] += g_theta * W[row * d + m];
            }
        }
        float *gl = g_logits + b * d;
        if (soft) { /* softmax's backward, then the 1/tau of (logits + gumbel) / tau */
            const float *s = soft + b * d;
            float dot = 0.0f;
            for (long m = 0; m < d; m++) dot += g_onehot[m] * s[m];
            for (long m = 0; m < d; m++) gl[m] = s[m] * (g_onehot[m] - dot) / tau;
        } else {
            for (long m = 0; m < d; m++) gl[m] = 0.0f; /* the first argmax has no gradient */
        }
    }
}

/* The TD target t = rew + nd gamma (min(tq1, tq2) - alpha next_logp), each array [B] (a [B, 1]
 * column), into target. */
EXPORT void hcx_td_target(long B, const float *rew, const float *nd, const float *tq1, const float *tq2,
                          const float *next_logp, float alpha, float gamma, float *target) {
    for (long b = 0; b < B; b++) {
        float tq = isnan(tq1[b]) || isnan(tq2[b]) ? NAN : tq1[b] < tq2[b] ? tq1[b] : tq2[b];
        target[b] = rew[b] + nd[b] * gamma * (tq - alpha * next_logp[b]);
    }
}

/* The critics' loss mean((q1 - t)^2) + mean((q2 - t)^2) into scalars[0], and its gradient in
 * q1 and q2 into grad_q [2, B]. */
EXPORT void hcx_critic_loss(long B, const float *q1, const float *q2, const float *target, float *grad_q,
                            float *scalars) {
    double l1 = 0.0, l2 = 0.0;
    for (long b = 0; b < B; b++) {
        float d1 = q1[b] - target[b], d2 = q2[b] - target[b];
        l1 += (double)d1 * d1;
        l2 += (double)d2 * d2;
        grad_q[b] = 2.0f * d1 / (float)B;
        grad_q[B + b] = 2.0f * d2 / (float)B;
    }
    scalars[0] = (float)(l1 / (double)B + l2 / (double)B);
}

/* For the actor, q = min(q1, q2): scalars[1] = mean(alpha logp - q) (the actor's loss less the
 * entropy bonus, which hcx_actor_backward subtracts), grad_q [2, B] its gradient in q1 and q2
 * (half each at a tie, as torch.minimum's backward), and *g_log_alpha the gradient of alpha's
 * loss mean(alpha (-logp - target_entropy)) in log alpha: alpha mean(-logp - target_entropy). */
EXPORT void hcx_min_q(long B, const float *q1, const float *q2, const float *logp, float alpha,
                      float target_entropy, float *grad_q, float *scalars, float *g_log_alpha) {
    double loss = 0.0, alpha_part = 0.0;
    const float g = -1.0f / (float)B;
    for (long b = 0; b < B; b++) {
        float q = isnan(q1[b]) || isnan(q2[b]) ? NAN : q1[b] < q2[b] ? q1[b] : q2[b];
        loss += (double)(alpha * logp[b] - q);
        alpha_part += (double)(-logp[b] - target_entropy);
        grad_q[b] = q1[b] < q2[b] ? g : q1[b] == q2[b] ? g / 2.0f : 0.0f;
        grad_q[B + b] = q2[b] < q1[b] ? g : q1[b] == q2[b] ? g / 2.0f : 0.0f;
    }
    scalars[1] = (float)(loss / (double)B);
    *g_log_alpha = alpha * (float)(alpha_part / (double)B);
}

/* torch.optim.Adam's default step on the N parameters of one group, p, with gradient g and
 * moments m, v; steps: the S floats that hold the group's per-parameter step counts (float32,
 * as torch keeps them; the gaps between them too), each incremented; steps[0] is the count.
 * The bias corrections in double from the count, as torch computes them: step_size =
 * -lr / (1 - beta1^t), bc2_sqrt = sqrt(1 - beta2^t); then, with L2 weight decay added to the
 * gradient, m <- lerp(m, g, 1 - beta1), v <- beta2 v + (1 - beta2) g^2,
 * p <- p + step_size (m / (sqrt(v) / bc2_sqrt + eps)). */
EXPORT VECTOR_LOOP void hcx_adam(long N, float *p, const float *g, float *m, float *v, float *steps, long S, double lr,
                     double beta1, double beta2, double eps, double weight_decay) {
    for (long s = 0; s < S; s++) steps[s] += 1.0f;
    double t = steps[0];
    const float step_size = (float)(-(lr / (1.0 - pow(beta1, t)))), bc2_sqrt = (float)sqrt(1.0 - pow(beta2, t));
    const float w1 = (float)(1.0 - beta1), w2 = (float)(1.0 - beta2), b2 = (float)beta2, e = (float)eps,
                wd = (float)weight_decay;
    for (long i = 0; i < N; i++) {
        float gi = wd != 0.0f ? g[i] + wd * p[i] : g[i];
        float mi = m[i] + w1 * (gi - m[i]);
        float vi = v[i] * b2 + w2 * gi * gi;
        m[i] = mi;
        v[i] = vi;
        p[i] += step_size * (mi / (sqrtf(vi) / bc2_sqrt + e));
    }
}

/* target <- (1 - tau) target + tau src, over N floats. */
EXPORT VECTOR_LOOP void hcx_polyak(long N, float *target, const float *src, float tau) {
    const float keep = 1.0f - tau;
    for (long i = 0; i < N; i++) target[i] = target[i] * keep + src[i] * tau;
}
