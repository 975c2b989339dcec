"""SAC's network passes written out by hand, on buffers reused from one update to the next.

At the default sizes (critics [256, 256], batch 256) the update's time goes to its 256 x 256
matmuls and to everything around them: autograd's graph (about 1,800 kernel calls an update),
and a fresh allocation for every intermediate, each one memory the core has not touched lately.
Here the critics' forward and backward passes, the actor's two MLPs (gate and log-sigma) and
Adam run on buffers allocated once per batch size, with ``out=`` and in-place kernels, and the
actor's loss (the Gumbel straight-through assignment, the squashed normal and its
log-probability, the assignment entropy) is differentiated by hand (ActorPass). Autograd is
left the one-number alpha loss.

Every kernel is the one autograd calls for the same step (the same matmul with the same
transposed operands, ``threshold_backward`` for ReLU, ``mse_loss_backward``, softmax's,
tanh's and softplus's backward kernels, the reductions that broadcasting's backward makes), and
a tensor with several consumers sums their gradients in the order autograd's engine does: the
results are autograd's bit for bit, which tests/test_train.py checks against the trainer
before this one. MKL's matmul can round differently for an operand at another alignment, so
every buffer and view is 64-byte aligned as torch's own allocations are (``ALIGN``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from hcexport.model import assignment_entropy

aten = torch.ops.aten


ALIGN = 64
"""Bytes: the alignment of torch's CPU allocations. MKL's matmul can round differently when its
output is not so aligned (a fresh tensor always is), so every view here starts on it."""


def flatten(tensors: Sequence[torch.Tensor], copy: bool = True) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """One contiguous buffer holding ``tensors``' values (zeros with ``copy=False``: a buffer of
    their layout), and each one's view of it, in order, each view starting ALIGN-aligned (the
    gaps are zeros)."""
    step = ALIGN // tensors[0].element_size()
    starts, at = [], 0
    for t in tensors:
        starts.append(at)
        at += -(-t.numel() // step) * step
    flat = torch.zeros(at, dtype=tensors[0].dtype)
    assert flat.data_ptr() % ALIGN == 0
    views = [flat[a:a + t.numel()].view(t.shape) for a, t in zip(starts, tensors)]
    if copy:
        with torch.no_grad():
            for t, v in zip(tensors, views):
                v.copy_(t)
    return flat, views


def _mm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    """torch.mm(a, b) into ``out``, through a fresh tensor where ``out`` is not ALIGN-aligned
    (a member's slice of a stacked tensor), so that it rounds as autograd's fresh output does."""
    if out.data_ptr() % ALIGN == 0:
        torch.mm(a, b, out=out)
    else:
        out.copy_(torch.mm(a, b))


def flatten_parameters(params: Sequence[nn.Parameter]) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``flatten``, and every parameter then lives in the buffer (its ``.data`` is its view), so the
    modules, their state dicts and load_state_dict (which copies in place) read and write it."""
    flat, views = flatten(params)
    for p, v in zip(params, views):
        p.data = v
    return flat, views


class FlatAdam:
    """torch.optim.Adam's default step (its single-tensor arithmetic, op for op: L2 weight decay
    added to the gradient, lerp of the first moment, mul and addcmul of the second, the bias
    corrections in double precision from the float32 step count, sqrt, div, add, addcdiv), on
    each parameter group as one flat buffer: a dozen kernels per group, whatever its tensors.

    ``opt`` keeps the hyperparameters, and its state dict is torch's own ("step", "exp_avg",
    "exp_avg_sq" per parameter, as views of the flat moments), so snapshots save and load it
    as before; call ``bind`` again after ``opt.load_state_dict``, which replaces the state's
    tensors. Each group's gradient is ``grads[group]``, a flat buffer whose per-parameter views
    (``grad_views``) the update writes. Every parameter takes a step at every call, as in
    torch when every parameter has a gradient, which the update gives each of them."""

    def __init__(self, opt: torch.optim.Adam) -> None:
        self.opt = opt
        self.params: list[torch.Tensor] = []
        self.grads: list[torch.Tensor] = []
        self.grad_views: dict[int, torch.Tensor] = {}
        for group in opt.param_groups:
            if any(group.get(k) for k in ("amsgrad", "maximize", "decoupled_weight_decay", "differentiable",
                                          "capturable", "fused", "foreach")):
                raise AssertionError("FlatAdam implements Adam's default step only")
            flat, _ = flatten_parameters(group["params"])
            grad, views = flatten(group["params"], copy=False)
            self.params.append(flat)
            self.grads.append(grad)
            self.grad_views.update({id(p): v for p, v in zip(group["params"], views)})
        self.bind()

    def bind(self) -> None:
        """Each group's moments and step counts as flat buffers, holding what ``opt.state``
        holds (zeros and step 0 where a parameter has no state yet, as Adam's first step
        creates), and ``opt.state`` pointed at their views."""
        self.moments: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for group, flat in zip(self.opt.param_groups, self.params):
            params = group["params"]
            state = [self.opt.state[p] for p in params]
            zero = torch.tensor(0.0, dtype=torch.float32)
            steps, step_views = flatten([st.get("step", zero).reshape(()) for st in state])
            exp_avg, avg_views = flatten([st.get("exp_avg", torch.zeros_like(p)) for st, p in zip(state, params)])
            exp_avg_sq, sq_views = flatten([st.get("exp_avg_sq", torch.zeros_like(p)) for st, p in zip(state, params)])
            if any(not torch.equal(s, step_views[0]) for s in step_views):
                raise ValueError("the optimiser's parameters of one group have taken different numbers of steps")
            for st, s, a, q in zip(state, step_views, avg_views, sq_views):
                st["step"], st["exp_avg"], st["exp_avg_sq"] = s, a, q
            self.moments.append((steps, exp_avg, exp_avg_sq, torch.empty_like(flat)))

    @torch.no_grad()
    def step(self) -> None:
        for group, flat, grad, (steps, exp_avg, exp_avg_sq, denom) in zip(
                self.opt.param_groups, self.params, self.grads, self.moments):
            beta1, beta2 = group["betas"]
            lr, eps, weight_decay = group["lr"], group["eps"], group["weight_decay"]
            steps.add_(1)
            n = steps[0].item()
            g = grad
            if weight_decay != 0:
                g = torch.add(grad, flat, alpha=weight_decay, out=denom)
            exp_avg.lerp_(g, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            step_size = -(lr / (1 - beta1 ** n))
            torch.sqrt(exp_avg_sq, out=denom)
            denom.div_((1 - beta2 ** n) ** 0.5).add_(eps)
            flat.addcdiv_(exp_avg, denom, value=step_size)


class CriticPass:
    """The twin critics (train.Critic: layer i of both one [2, in, out] weight) forward and
    backward for batches of ``batch`` rows. ``forward`` keeps each hidden layer's ReLU output
    for ``backward``; its result, Q1 and Q2, is buffers that the next pass overwrites. One
    CriticPass serves the target critics, the critics' update and the actor's Q in turn."""

    def __init__(self, critic: Any, batch: int) -> None:
        self.critic = critic
        members, inputs = critic.weight[0].shape[:2]
        self.hidden = [torch.empty(members, batch, w.shape[2]) for w in list(critic.weight)[:-1]]
        self.grad_hidden = [torch.empty_like(h) for h in self.hidden]
        self.q = [torch.empty(batch, 1) for _ in range(members)]  # each its own (aligned) allocation
        self.grad_q = torch.empty(members, batch, 1)
        self.grad_x = torch.empty(members, batch, inputs)
        self.x = torch.empty(batch, inputs)
        self.obs_dim = 0

    def forward(self, critic: Any, obs: torch.Tensor, act: torch.Tensor) -> list[torch.Tensor]:
        """Q1 and Q2 of ``critic`` (the critics or their targets) at (obs, act), each [B, 1]:
        baddbmm and ReLU per hidden layer, and the last layer one addmm per member."""
        self.critic, self.obs_dim = critic, obs.shape[1]
        x = torch.cat([obs, act], dim=-1, out=self.x)
        h = x.expand(len(self.q), -1, -1)
        for w, b, out in zip(critic.weight, critic.bias, self.hidden):
            torch.baddbmm(b, h, w, out=out)
            h = out.relu_()
        w, b = critic.weight[-1], critic.bias[-1]
        for m in range(len(self.q)):
            torch.addmm(b[m], h[m], w[m], out=self.q[m])
        return self.q

    def backward(self, grad_q: torch.Tensor, grads: Sequence[torch.Tensor] | None) -> torch.Tensor | None:
        """Back from dL/dQ ([2, B, 1]) through the last forward. With ``grads`` (the weights'
        gradient views, then the biases', in Critic.parameters() order) write the parameters'
        gradients there; without, return dL/d(obs, act) summed over the members, [B, in]."""
        weights = list(self.critic.weight)
        last = len(weights) - 1
        members = len(grad_q)
        x = self.x.expand(members, -1, -1)
        if grads is not None:
            gw, gb = grads[:last + 1], grads[last + 1:]
            top = self.hidden[-1] if self.hidden else x
            for m in range(members):  # addmm's backward: the bias summed over the batch, mat1^T grad
                torch.sum(grad_q[m], [0], keepdim=True, out=gb[last][m])
                _mm(top[m].t(), grad_q[m], gw[last][m])
        if last == 0:  # a linear critic
            if grads is not None:
                return None
            for m in range(members):
                _mm(grad_q[m], weights[0][m].t(), self.grad_x[m])
            return self.grad_x.sum(0)  # expand's backward
        g = self.grad_hidden[-1]
        for m in range(members):  # addmm's backward: grad mat2^T
            _mm(grad_q[m], weights[last][m].t(), g[m])
        for i in range(last - 1, -1, -1):
            g = self.grad_hidden[i]
            aten.threshold_backward.grad_input(g, self.hidden[i], 0, grad_input=g)
            below = self.hidden[i - 1] if i > 0 else x
            if grads is not None:  # baddbmm's backward: the bias's broadcast summed away, batch1^T grad
                torch.sum(g, [1], keepdim=True, out=gb[i])
                torch.bmm(below.transpose(1, 2), g, out=gw[i])
            if i > 0:
                torch.bmm(g, weights[i].transpose(1, 2), out=self.grad_hidden[i - 1])
            elif grads is None:
                torch.bmm(g, weights[i].transpose(1, 2), out=self.grad_x)
                return self.grad_x.sum(0)  # expand's backward
        return None

    def min_q(self, critic: Any, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """min(Q1, Q2)(obs, act)[:, 0], as the actor's loss reads it."""
        q1, q2 = self.forward(critic, obs, act)
        return torch.minimum(q1, q2)[:, 0]

    def min_q_backward(self, grad: torch.Tensor) -> torch.Tensor:
        """dL/d(act) from dL/d(min Q) of the last min_q: minimum's backward (a tie splits the
        gradient in half), then back through the critics, whose weights take no gradient."""
        q1, q2 = self.q
        g = grad[:, None]
        half = torch.where(q1 == q2, g / 2, g)
        self.grad_q[0].copy_(half.masked_fill(q1 > q2, 0))
        self.grad_q[1].copy_(half.masked_fill(q1 < q2, 0))
        grad_x = self.backward(self.grad_q, None)
        assert grad_x is not None
        return grad_x[:, self.obs_dim:]


class MLPPass:
    """An nn.Sequential of Linear layers with ReLU between them (model.mlp), forward and
    backward for batches of ``batch`` rows, as nn.Linear's addmm and autograd compute them."""

    def __init__(self, net: nn.Sequential, batch: int) -> None:
        self.layers = [m for m in net if isinstance(m, nn.Linear)]
        self.out = [torch.empty(batch, lin.out_features) for lin in self.layers]
        self.grad = [torch.empty_like(o) for o in self.out[:-1]]
        self.x: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The network at x; a view of a buffer that the next forward overwrites."""
        self.x = h = x
        last = len(self.layers) - 1
        for i, (lin, out) in enumerate(zip(self.layers, self.out)):
            torch.addmm(lin.bias, h, lin.weight.t(), out=out)
            h = out.relu_() if i < last else out
        return h

    def backward(self, grad_out: torch.Tensor, grads: dict[int, torch.Tensor], start: int = 0) -> None:
        """Each layer's weight and bias gradients, from dL/d(output) of the last forward's rows
        ``start`` to ``start + len(grad_out)``, into ``grads`` (a parameter's id: its gradient
        view). The input takes no gradient."""
        assert self.x is not None
        rows = slice(start, start + len(grad_out))
        g = grad_out
        for i in range(len(self.layers) - 1, -1, -1):
            lin = self.layers[i]
            below = self.out[i - 1][rows] if i > 0 else self.x[rows]
            torch.sum(g, [0], keepdim=True, out=grads[id(lin.bias)][None])
            torch.mm(g.t(), below, out=grads[id(lin.weight)])
            if i > 0:
                gi = self.grad[i - 1][:len(g)]
                torch.mm(g, lin.weight, out=gi)
                g = aten.threshold_backward.grad_input(gi, self.out[i - 1][rows], 0, grad_input=gi)


class ActorPass:
    """The actor's loss (SAC's Algorithm 2: alpha log pi - min Q, less lambda_assig times the
    assignment entropy) from the gate's logits and the log-sigma MLP's output, differentiated by
    hand: model.HCActor.sample_from computes the forward (gumbel=True, its intermediates kept),
    and ``backward`` is autograd's backward of it, formula for formula, with each tensor's
    gradients summed in the order autograd's engine sums them (it runs the nodes of a graph
    latest-created first)."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor
        self.keep: dict[str, torch.Tensor] = {}

    def forward(self, x: torch.Tensor, logits: torch.Tensor, logstd_out: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The action, its log-probability and the assignment one-hots, as sample_from gives them."""
        self.keep = {"x": x, "logstd_out": logstd_out}
        return self.actor.sample_from(x, logits, logstd_out, gumbel=True, keep=self.keep)

    def entropy(self, onehot: torch.Tensor) -> torch.Tensor:
        """model.assignment_entropy, its intermediates kept."""
        return assignment_entropy(onehot, keep=self.keep)

    def backward(self, alpha: torch.Tensor, lambda_assig: float, critic_pass: CriticPass,
                 grads: dict[int, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Back from the loss (mean(alpha * log_prob - min Q) - lambda_assig * entropy, min Q
        from ``critic_pass``'s last min_q): the gradients of the coefficient map and of the
        shared bias into ``grads``; returns those of the logits and of the log-sigma output."""
        k, actor = self.keep, self.actor
        arch = actor.arch
        onehot, std, noise, u, mu, action = k["onehot"], k["std"], k["noise"], k["u"], k["mu"], k["action"]
        batch = len(onehot)
        one = torch.ones(())
        # loss = mn - lh, lh = lambda * h, h = -sum(p * log p), mn = mean(alpha * log_prob - q)
        g_h = -one * lambda_assig
        g_pp = (-g_h).expand(k["p"].shape)
        g_p = g_pp * k["log_p"]
        g_p = g_p + torch.where(k["p"] >= 1e-8, (g_pp * k["p"]) / k["pc"], torch.scalar_tensor(0.0))
        g_onehot_h = g_p.unsqueeze(0).expand(onehot.shape) / batch
        g_diff = one.expand(batch) / batch
        g_action = critic_pass.min_q_backward(-g_diff)
        g_log_prob = g_diff * alpha
        # log_prob = s1 - s2: s2 = sum(2 (log 2 - u - softplus(-2u))), s1 = sum(-r^2/2 - log std - c)
        g_v2 = (-g_log_prob).unsqueeze(-1).expand(action.shape) * 2.0
        g_u = -g_v2 * 1  # rsub's backward
        g_u = g_u + aten.softplus_backward(-g_v2, -2.0 * u, 1, 20) * -2.0
        g_m2 = g_log_prob.unsqueeze(-1).expand(action.shape)
        g_std = -g_m2 / std  # log's
        d = u - mu
        r = d / std
        g_r = (g_m2 * -0.5) * (2.0 * r.pow(1.0))  # pow's
        g_d = g_r / std
        g_std = g_std + -g_r * ((d / std) / std)  # div's, in its other operand
        g_u = g_u + g_d
        g_mu = -g_d
        g_u = g_u + aten.tanh_backward(g_action, action)
        g_mu = g_mu + g_u  # u = mu + std * noise
        g_std = g_std + g_u * noise
        g_logstd_tanh = ((g_std * std) / 2.0) * (arch.log_std_max - arch.log_std_min)
        g_logstd_out = aten.tanh_backward(g_logstd_tanh, torch.tanh(k["logstd_out"]))
        # mu = einsum(theta, x) + bias, theta = coef_map(onehot)
        torch.sum(g_mu, [0], keepdim=True, out=grads[id(actor.bias)][None])
        g_theta = torch.einsum("ba,bn->ban", g_mu, k["x"]).reshape(batch, -1)
        weight, bias = actor.coef_map.weight, actor.coef_map.bias
        torch.sum(g_theta, [0], keepdim=True, out=grads[id(bias)][None])
        torch.mm(g_theta.t(), onehot, out=grads[id(weight)])
        g_onehot = g_onehot_h + g_theta.mm(weight)
        g_logits = aten._softmax_backward_data(g_onehot, k["soft"], -1, torch.float32) / arch.temperature
        return g_logits, g_logstd_out
