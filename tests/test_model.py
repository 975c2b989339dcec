"""The HC actor: piecewise-linear identity, tie rule, straight-through gradients."""

import numpy as np
import pytest
import torch

from hcexport.model import Architecture, HCActor, assignment_entropy, first_argmax_onehot


def make_actor(seed=0, n=5, a=1, d=8, hidden=(32, 16)):
    torch.manual_seed(seed)
    actor = HCActor(Architecture(obs_dim=n, act_dim=a, num_subpolicies=d, gate_hidden=hidden, logstd_hidden=(16,)))
    with torch.no_grad():
        actor.coef_map.bias.normal_()  # a non-zero map bias must be folded in
        actor.bias.normal_()
        for m in actor.gate:
            if isinstance(m, torch.nn.Linear):
                m.bias.normal_(0, 0.3)
    return actor


@pytest.mark.parametrize("n,a,d", [(5, 1, 8), (24, 6, 8), (17, 6, 1), (5, 1, 64)])
def test_deterministic_forward_is_piecewise_linear(n, a, d):
    actor = make_actor(n=n, a=a, d=d)
    x = torch.randn(2000, n) * 2
    action, k = actor.act_deterministic(x)
    coefficients, bias = actor.piecewise_linear()
    assert coefficients.shape == (d, a, n) and bias.shape == (a,)
    expected = torch.tanh(torch.einsum("ban,bn->ba", coefficients[k], x) + bias)
    torch.testing.assert_close(action, expected, rtol=0, atol=2e-6)
    # the identity must fail if the map's bias were not folded in
    unfolded = torch.tanh(torch.einsum("ban,bn->ba", coefficients[k] - actor.coef_map.bias.view(a, n), x) + bias)
    assert (unfolded - action).abs().max() > 1e-3


def test_exact_ties_pick_the_lowest_index():
    logits = torch.tensor([[0.0, 2.0, 1.0, 2.0], [3.0, 3.0, 3.0, 3.0], [-1.0, -5.0, -1.0, -2.0]])
    assert first_argmax_onehot(logits).argmax(-1).tolist() == [1, 0, 0]
    actor = make_actor(d=4)
    with torch.no_grad():  # every logit equal: sub-policy 0 must be chosen
        actor.gate_last_layer().weight.zero_()
        actor.gate_last_layer().bias.fill_(0.25)
    _, k = actor.act_deterministic(torch.randn(100, 5))
    assert (k == 0).all()


def test_gradients_reach_the_gate_through_the_straight_through_estimator():
    actor = make_actor()
    x = torch.randn(256, 5)
    action, logp, onehot = actor.sample(x, gumbel=True)
    # the forward pass is exactly one-hot
    assert torch.equal(onehot.sum(-1), torch.ones(256)) and set(onehot.unique().tolist()) <= {0.0, 1.0}
    (action.sum() + assignment_entropy(onehot)).backward()
    for p in actor.gate.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_no_noise_at_interaction_and_log_std_in_range():
    actor = make_actor()
    x = torch.randn(500, 5)
    _, _, onehot = actor.sample(x, gumbel=False)
    _, k = actor.act_deterministic(x)
    assert torch.equal(onehot.argmax(-1), k)
    ls = actor.log_std(x * 100)
    assert ls.min() >= actor.arch.log_std_min and ls.max() <= actor.arch.log_std_max


def test_log_prob_matches_a_squashed_normal():
    actor = make_actor(a=2, n=5)
    x = torch.randn(64, 5)
    torch.manual_seed(1)
    action, logp, onehot = actor.sample(x, gumbel=False)
    mu = actor.pre_activation(x, onehot)
    std = actor.log_std(x).exp()
    u = torch.atanh(action.double().clamp(-1 + 1e-12, 1 - 1e-12))
    expected = (torch.distributions.Normal(mu.double(), std.double()).log_prob(u)
                - torch.log1p(-action.double() ** 2)).sum(-1)
    keep = action.abs().max(-1).values < 0.999  # away from float32 saturation of tanh
    torch.testing.assert_close(logp.double()[keep], expected[keep], rtol=0, atol=2e-3)


def test_assignment_entropy_of_a_uniform_and_a_collapsed_batch():
    eye = torch.eye(8)
    assert np.isclose(float(assignment_entropy(eye)), np.log(8), atol=1e-6)
    assert float(assignment_entropy(eye[[3] * 8])) == pytest.approx(0.0, abs=1e-6)


def test_the_written_out_gumbel_softmax_is_torchs():
    """model.gumbel_straight_through is F.gumbel_softmax(hard=True) op for op: the same draws,
    one-hots and gradient, bit for bit (the trainer's hand-written backward reads its soft
    sample, which F.gumbel_softmax does not return)."""
    import torch.nn.functional as F

    from hcexport.model import gumbel_straight_through

    torch.manual_seed(0)
    logits = torch.randn(64, 8)
    weights = torch.randn(64, 8)
    results = []
    for fn in (lambda x: F.gumbel_softmax(x, tau=0.7, hard=True), lambda x: gumbel_straight_through(x, 0.7)):
        torch.manual_seed(1)
        x = logits.clone().requires_grad_(True)
        y = fn(x)
        (y * weights).sum().backward()
        results.append((y.detach(), x.grad, torch.get_rng_state()))
    (y1, g1, r1), (y2, g2, r2) = results
    assert torch.equal(y1, y2) and torch.equal(g1, g2) and torch.equal(r1, r2)
    keep: dict = {}
    torch.manual_seed(1)
    gumbel_straight_through(logits, 0.7, keep)
    assert torch.allclose(keep["soft"].sum(-1), torch.ones(64)) and (keep["soft"] > 0).all()
