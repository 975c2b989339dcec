"""The HyperCombinator actor (paper Sec. 3.1, App. D.1-D.2) and its piecewise-linear form.

    logits  = gate(x)                               an MLP with ReLU, d_G outputs
    onehot  = first argmax of logits                at every interaction with the environment
            | hard Gumbel-softmax(logits, tau)      during the actor update (straight-through)
    theta   = coef_map(onehot)  -> [|A|, n]         a linear map from the one-hot
    mean    = tanh(theta @ x + b)                   b: one bias shared by every sub-policy
    log_sig = t(tanh(logstd_net(x)))                eq. (2), an independent MLP

The linear map's own bias c is folded into the coefficients: coefficients[k] = W[:, k] + c.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hcexport.policy import Architecture  # noqa: F401  (the actor's shape, plain data: read without torch)


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights, zero biases (App. D.2)."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)


def gumbel_straight_through(logits: torch.Tensor, tau: float,
                            keep: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
    """F.gumbel_softmax(logits, tau, hard=True), written out op for op (the same draws, the same
    values, the same autograd graph; tests/test_model.py compares them), so that ``keep`` can
    receive the soft sample, which learn/passes' hand-written backward reads."""
    gumbels = -torch.empty_like(logits, memory_format=torch.legacy_contiguous_format).exponential_().log()
    gumbels = (logits + gumbels) / tau
    y_soft = gumbels.softmax(-1)
    index = y_soft.max(-1, keepdim=True)[1]
    y_hard = torch.zeros_like(logits, memory_format=torch.legacy_contiguous_format).scatter_(-1, index, 1.0)
    if keep is not None:
        keep["soft"] = y_soft
    return y_hard - y_soft.detach() + y_soft


def first_argmax_onehot(logits: torch.Tensor) -> torch.Tensor:
    """One-hot of the first maximal logit (torch.argmax returns the first maximum)."""
    k = torch.argmax(logits, dim=-1)
    return F.one_hot(k, logits.shape[-1]).to(logits.dtype)


class HCActor(nn.Module):
    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        self.arch = arch
        n, a, d = arch.obs_dim, arch.act_dim, arch.num_subpolicies
        self.gate = mlp([n, *arch.gate_hidden, d])
        self.coef_map = nn.Linear(d, a * n)
        self.bias = nn.Parameter(torch.zeros(a))
        self.logstd_net = mlp([n, *arch.logstd_hidden, a])
        self.apply(orthogonal_init)

    # -- the parts -----------------------------------------------------------------------
    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.gate(x)

    def gate_last_layer(self) -> nn.Linear:
        last = self.gate[-1]
        assert isinstance(last, nn.Linear)
        return last

    def pre_activation(self, x: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        """theta(onehot) @ x + b, batched: [B, |A|]."""
        theta = self.coef_map(onehot).view(-1, self.arch.act_dim, self.arch.obs_dim)
        return torch.einsum("ban,bn->ba", theta, x) + self.bias

    def log_std(self, x: torch.Tensor) -> torch.Tensor:
        """Eq. (2): t(u) = log_min + (log_max - log_min) (u + 1) / 2, with u = tanh(MLP(x))."""
        return self.log_std_of(self.logstd_net(x))

    def log_std_of(self, net_out: torch.Tensor) -> torch.Tensor:
        """log_std from the log-sigma MLP's output."""
        u = torch.tanh(net_out)
        lo, hi = self.arch.log_std_min, self.arch.log_std_max
        return lo + (hi - lo) * (u + 1.0) / 2.0

    # -- acting --------------------------------------------------------------------------
    def act_deterministic(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean action tanh(theta_k x + b) and k, with no noise: the first maximal logit."""
        logits = self.logits(x)
        onehot = first_argmax_onehot(logits)
        return torch.tanh(self.pre_activation(x, onehot)), onehot.argmax(-1)

    def sample(
        self, x: torch.Tensor, gumbel: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A squashed-normal action, its log-probability, and the assignment one-hots.

        ``gumbel=True`` is the actor update: hard straight-through Gumbel-softmax, so the
        forward pass is one-hot and the gradient is that of the soft sample. ``gumbel=False``
        is exploration in the environment: no Gumbel noise, the first maximal logit.
        """
        return self.sample_from(x, self.logits(x), self.logstd_net(x), gumbel)

    def sample_from(
        self, x: torch.Tensor, logits: torch.Tensor, logstd_out: torch.Tensor, gumbel: bool,
        keep: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``sample``, given the gate's logits and the log-sigma MLP's output at x (the trainer
        computes both networks its own way, and differentiates this by hand: learn/passes).
        ``keep``, if given, receives the intermediates that its backward reads."""
        if gumbel:
            onehot = gumbel_straight_through(logits, self.arch.temperature, keep)
        else:
            onehot = first_argmax_onehot(logits)
        mu = self.pre_activation(x, onehot)
        std = self.log_std_of(logstd_out).exp()
        noise = torch.randn_like(mu)
        u = mu + std * noise
        action = torch.tanh(u)
        # log N(u; mu, std) minus log|d tanh/du|, in the numerically stable softplus form.
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        if keep is not None:
            keep.update(onehot=onehot, mu=mu, std=std, noise=noise, u=u, action=action)
        return action, log_prob, onehot

    # -- the piecewise-linear form -------------------------------------------------------
    @torch.no_grad()
    def piecewise_linear(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Coefficients [d_G, |A|, n] (the map's bias folded in) and the shared bias [|A|]."""
        a, n = self.arch.act_dim, self.arch.obs_dim
        w = self.coef_map.weight  # [a*n, d_G]: column k is theta_k minus the map's bias
        coefficients = (w.T + self.coef_map.bias).reshape(self.arch.num_subpolicies, a, n)
        return coefficients.clone(), self.bias.detach().clone()


def deployed_action(pre: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The action every backend applies, in float32: low + (tanh(pre) + 1) / 2 * (high - low)."""
    return low + (torch.tanh(pre) + 1.0) / 2.0 * (high - low)


def assignment_entropy(onehot: torch.Tensor, keep: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
    """H(mean over the batch of the assignments), the lambda_assig bonus of App. D.1.

    The forward value is the entropy of the usage histogram; through the straight-through
    one-hots, its gradient is that of the soft Gumbel probabilities.
    """
    p = onehot.mean(0)
    clamped = p.clamp_min(1e-8)
    log_p = torch.log(clamped)
    if keep is not None:  # for learn/passes' hand-written backward
        keep.update(p=p, pc=clamped, log_p=log_p)
    return -(p * log_p).sum()

