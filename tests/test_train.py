"""A short real training run writes a checkpoint that loads, with its logs beside it."""

import json

from hcexport.cli import main
from hcexport.formats import checkpoint


def test_short_training_run_writes_a_loadable_checkpoint(tmp_path):
    out = tmp_path / "m.pt"
    rc = main(["train", "--env", "cartpole_swingup", "--subpolicies", "4", "--steps", "400", "--seed", "1",
               "--seed-steps", "200", "--eval-every", "200", "--eval-episodes", "1", "--batch-size", "32",
               "--gate-hidden", "16,16", "--critic-hidden", "32,32", "--logstd-hidden", "32", "--quiet",
               "-o", str(out)])
    assert rc == 0
    ckpt = checkpoint.load(out)
    assert ckpt.arch.num_subpolicies == 4 and ckpt.arch.gate_hidden == (16, 16)
    assert ckpt.training["seed"] == 1 and ckpt.training["steps"] == 400
    assert len(ckpt.evaluation["returns"]) == 10  # the final evaluation: task seeds 0-9
    assert ckpt.task.feature_names[0] == "cart_position"
    # the ranges of the 400 transitions' observations (each one and the one after it)
    r = ckpt.ranges
    assert r is not None and r.source == "replay" and r.count == 800 and r.size == 5
    assert (r.min <= r.p0_1).all() and (r.p0_1 <= r.p99_9).all() and (r.p99_9 <= r.max).all()
    assert -1.0 <= r.min[1] < r.max[1] <= 1.0 and r.min[3] < 0.0 < r.max[3]  # pole cos; cart velocity
    assert checkpoint.RANGES_KEY not in checkpoint.to_policy(ckpt).provenance["training"]
    rows = [json.loads(line) for line in (tmp_path / "m.train.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [200, 400]
    assert all(sum(r["subpolicy_usage"]) == 1000 * len(r["returns"]) for r in rows)
    assert (tmp_path / "m.curve.png").stat().st_size > 1000
    assert "hcexport train" in (tmp_path / "m.command.txt").read_text()


def test_bad_training_arguments_exit_2(tmp_path, capsys):
    assert main(["train", "--env", "cartpole_swingupp", "-o", str(tmp_path / "m.pt")]) == 2
    assert "did you mean cartpole_swingup" in capsys.readouterr().err
    assert main(["train", "--subpolicies", "0", "-o", str(tmp_path / "m.pt")]) == 2
    assert main(["train", "-o", str(tmp_path / "nowhere" / "m.pt")]) == 2
    assert not list(tmp_path.iterdir())


def test_training_without_a_working_c_compiler_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    """--kernels c (the default) builds its kernels on first use: a compiler that fails is exit 1
    (the C compiler failed), one line naming the way out, before any file is written."""
    from hcexport.learn import kernels

    text = kernels.source_text() + "\n/* a source no cache holds */\n"
    monkeypatch.setattr(kernels, "library", lambda: kernels.load(text))
    monkeypatch.setenv("HCEXPORT_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "false")
    out = tmp_path / "run"
    out.mkdir()
    assert main(["train", "--steps", "10", "--quiet", "-o", str(out / "m.pt")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "C kernels did not build" in err and "--kernels torch" in err
    assert list(out.iterdir()) == []


def test_every_config_field_has_a_validation_rule(monkeypatch):
    """A field added to TrainConfig without a rule in train.validate fails loudly (planted here)."""
    import dataclasses

    import pytest

    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig

    train_module.validate(TrainConfig())  # the defaults pass
    Planted = dataclasses.make_dataclass("Planted", [("new_knob", float, 1.0)], bases=(TrainConfig,))
    monkeypatch.setattr(train_module, "TrainConfig", Planted)
    with pytest.raises(AssertionError, match="new_knob"):
        train_module.validate(Planted())


# -- the optimised update against the trainers before it ------------------------------------
# Two references, kept verbatim:
# - EnsembleSAC, the trainer of d72bca2 (hcexport/learn/train.py there): the same ensemble
#   critics, differentiated by autograd, and Adam's default step over per-tensor lists. With
#   --kernels torch the trainer runs the same kernels by hand on reused buffers (learn/passes),
#   so it must compute what EnsembleSAC computes bit for bit, on any machine: then a same-seed
#   run learns the same run, which no comparison of returns over a few seeds could show as
#   surely. With --kernels c (the default) the work between the matmuls is learn/kernels' C,
#   whose libm rounds otherwise than torch: it must match EnsembleSAC to float32 rounding, with
#   the same draws from torch's generator.
# - RefSAC, the unbatched SAC of ca3764c^: two nn.Sequential critics, torch.optim.Adam. The
#   ensemble's batched matmuls (bmm, where RefSAC calls mm) sum in an order that MKL chooses per
#   processor: on some the two agree bit for bit, on others (this AMD EPYC, say) in the last
#   bits of float32 only. The trainer must match it to float32 rounding.

import copy  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from hcexport.learn import passes  # noqa: E402
from hcexport.learn import train as train_module  # noqa: E402
from hcexport.learn.config import TrainConfig  # noqa: E402
from hcexport.model import Architecture, HCActor, assignment_entropy, mlp, orthogonal_init  # noqa: E402

from faults import c_kernels_with  # noqa: E402


class RefCritic(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.q1 = mlp([obs_dim + act_dim, *hidden, 1])
        self.q2 = mlp([obs_dim + act_dim, *hidden, 1])
        self.apply(orthogonal_init)

    def forward(self, obs, act):
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x), self.q2(x)


class RefSAC:
    def __init__(self, cfg, arch):
        self.cfg = cfg
        self.actor = HCActor(arch)
        self.critic = RefCritic(arch.obs_dim, arch.act_dim, cfg.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -float(arch.act_dim)
        last = self.actor.gate_last_layer()
        others = [p for p in self.actor.parameters() if p is not last.weight]
        groups = [{"params": others}, {"params": [last.weight], "weight_decay": cfg.gate_weight_decay}]
        self.actor_opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    @property
    def alpha(self):
        return self.log_alpha.exp()

    def update(self, batch, step):
        obs, act, rew, next_obs, not_done = batch
        with torch.no_grad():
            next_a, next_logp, _ = self.actor.sample(next_obs, gumbel=False)
            tq1, tq2 = self.critic_target(next_obs, next_a)
            target = rew + not_done * self.cfg.discount * (torch.min(tq1, tq2) - self.alpha * next_logp[:, None])
        q1, q2 = self.critic(obs, act)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        a, logp, onehot = self.actor.sample(obs, gumbel=True)
        q1_pi, q2_pi = self.critic(obs, a)
        h_assig = assignment_entropy(onehot)
        actor_loss = (self.alpha.detach() * logp - torch.min(q1_pi, q2_pi)[:, 0]).mean() - self.cfg.lambda_assig * h_assig
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = (self.alpha * (-logp.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        if step % self.cfg.target_update_every == 0:
            with torch.no_grad():
                for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                    tp.mul_(1 - self.cfg.critic_tau).add_(self.cfg.critic_tau * p)
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "alpha": self.alpha.item(),
                "assignment_entropy": h_assig.item()}


class EnsembleCritic(train_module.Critic):
    def forward(self, obs, act):
        x = torch.cat([obs, act], dim=-1).expand(self.members, -1, -1)
        last = len(self.weight) - 1
        for i, (w, b) in enumerate(zip(self.weight, self.bias)):
            if i < last:
                x = torch.relu(torch.baddbmm(b, x, w))
        parts = zip(x.unbind(0), self.weight[last].unbind(0), self.bias[last].unbind(0))
        return torch.stack([torch.addmm(bm, xm, wm) for xm, wm, bm in parts])


@torch.no_grad()
def ensemble_adam_step(opt):
    for group in opt.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        grads = [p.grad for p in params if p.grad is not None]
        if not params:
            continue
        states = [opt.state[p] for p in params]
        for p, st in zip(params, states):
            if not st:
                st["step"] = torch.tensor(0.0, dtype=torch.float32)
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        beta1, beta2 = group["betas"]
        lr, eps, weight_decay = group["lr"], group["eps"], group["weight_decay"]
        steps = [st["step"] for st in states]
        exp_avgs = [st["exp_avg"] for st in states]
        exp_avg_sqs = [st["exp_avg_sq"] for st in states]
        torch._foreach_add_(steps, 1)
        if weight_decay != 0:
            grads = list(torch._foreach_add(grads, params, alpha=weight_decay))
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)
        counts = [t.item() for t in steps]
        step_sizes = [-(lr / (1 - beta1 ** n)) for n in counts]
        denoms = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denoms, [(1 - beta2 ** n) ** 0.5 for n in counts])
        torch._foreach_add_(denoms, eps)
        torch._foreach_addcdiv_(params, exp_avgs, denoms, step_sizes)


class EnsembleSAC:
    def __init__(self, cfg, arch):
        self.cfg = cfg
        self.actor = HCActor(arch)
        self.critic = EnsembleCritic(arch.obs_dim, arch.act_dim, cfg.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -float(arch.act_dim)
        last = self.actor.gate_last_layer()
        decayed = {id(last.weight)}
        others = [p for p in self.actor.parameters() if id(p) not in decayed]
        groups = [{"params": others}, {"params": [last.weight], "weight_decay": cfg.gate_weight_decay}]
        self.actor_opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    def update(self, batch, step):
        obs, act, rew, next_obs, not_done = batch
        alpha = self.log_alpha.exp()
        alpha_now = alpha.detach()
        with torch.no_grad():
            next_a, next_logp, _ = self.actor.sample(next_obs, gumbel=False)
            tq = self.critic_target(next_obs, next_a)
            target = rew + not_done * self.cfg.discount * (torch.minimum(tq[0], tq[1]) - alpha_now * next_logp[:, None])
        q = self.critic(obs, act)
        critic_loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        ensemble_adam_step(self.critic_opt)
        a, logp, onehot = self.actor.sample(obs, gumbel=True)
        for p in self._critic_params:
            p.requires_grad_(False)
        q_pi = self.critic(obs, a)
        for p in self._critic_params:
            p.requires_grad_(True)
        h_assig = assignment_entropy(onehot)
        actor_loss = (alpha_now * logp - torch.minimum(q_pi[0], q_pi[1])[:, 0]).mean() - self.cfg.lambda_assig * h_assig
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        ensemble_adam_step(self.actor_opt)
        alpha_loss = (alpha * (-logp.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        ensemble_adam_step(self.alpha_opt)
        if step % self.cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_mul_(self._target_params, 1 - self.cfg.critic_tau)
                torch._foreach_add_(self._target_params, torch._foreach_mul(self._critic_params, self.cfg.critic_tau))
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha": self.log_alpha.detach().exp(), "assignment_entropy": h_assig.detach()}


def _stacked(critic) -> list[torch.Tensor]:
    """A reference's critic tensors in the ensemble's order and layout ([2, in, out], [2, 1, out])."""
    if isinstance(critic, train_module.Critic):
        return [*critic.weight, *critic.bias]
    layers = [[m for m in net if isinstance(m, nn.Linear)] for net in (critic.q1, critic.q2)]
    n = len(layers[0])
    return ([torch.stack([layers[k][i].weight.T for k in range(2)]) for i in range(n)]
            + [torch.stack([layers[k][i].bias[None] for k in range(2)]) for i in range(n)])


def _moments(opt: torch.optim.Adam) -> list[torch.Tensor]:
    """Each parameter's step count and moments (none for a parameter never stepped)."""
    return [opt.state[p][k] for g in opt.param_groups for p in g["params"] if opt.state[p]
            for k in ("step", "exp_avg", "exp_avg_sq")]


def _critic_moments(ref) -> list[torch.Tensor]:
    """A reference's critic Adam moments, in the ensemble's layout and order."""
    opt = ref.critic_opt
    params = list(opt.param_groups[0]["params"])
    if isinstance(ref.critic, train_module.Critic):
        return [opt.state[p][k] for k in ("exp_avg", "exp_avg_sq") for p in params]
    half = len(params) // 2  # q1: w0 b0 w1 b1 ...; then q2
    out = []
    for key in ("exp_avg", "exp_avg_sq"):
        per = [[opt.state[p][key] for p in params[:half]], [opt.state[p][key] for p in params[half:]]]
        ws = [torch.stack([per[k][i].T for k in range(2)]) for i in range(0, half, 2)]
        bs = [torch.stack([per[k][i][None] for k in range(2)]) for i in range(1, half, 2)]
        out += ws + bs
    return out


def _mismatches(cfg: TrainConfig, updates: int, reference=EnsembleSAC, seed: int = 7, rtol: float = 0.0) -> list[str]:
    """Build the trainer and a reference from one seed, give both the same batches from one
    real replay buffer (the reference its own copies), and name every tensor or generator state
    that differs: in any bit (rtol 0), or by more than rtol relative to the tensor's largest
    value (its float32 rounding, compounded over the updates)."""
    spec = train_module.envs.spec(cfg.env)
    arch = Architecture(obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=cfg.subpolicies,
                        gate_hidden=tuple(cfg.gate_hidden), logstd_hidden=tuple(cfg.logstd_hidden),
                        temperature=cfg.temperature)
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    ref = reference(cfg, arch)
    ref_rng = torch.get_rng_state()
    torch.manual_seed(seed)
    new = train_module.SAC(cfg, arch)
    bad = [] if torch.equal(ref_rng, torch.get_rng_state()) else ["torch generator after initialisation"]
    replay = train_module.Replay(4 * cfg.batch_size, arch.obs_dim, arch.act_dim)
    data = np.random.default_rng(seed)
    for _ in range(4 * cfg.batch_size):
        replay.add(data.standard_normal(arch.obs_dim).astype(np.float32), data.uniform(-1, 1, arch.act_dim).astype(np.float32),
                   float(data.uniform(0, 1)), data.standard_normal(arch.obs_dim).astype(np.float32), done=False)
    ref_info: dict = {}
    new_info: dict = {}
    for step in range(1, updates + 1):
        batch = replay.sample(data, cfg.batch_size)
        state = torch.get_rng_state()
        ref_info = ref.update([t.clone() for t in batch], step)
        after = torch.get_rng_state()
        torch.set_rng_state(state)
        new_info = new.update(batch, step)
        if not torch.equal(after, torch.get_rng_state()):
            bad.append(f"torch generator after update {step}")
    pairs = {
        "actor": (list(ref.actor.parameters()), list(new.actor.parameters())),
        "critic": (_stacked(ref.critic), _stacked(new.critic)),
        "critic target": (_stacked(ref.critic_target), _stacked(new.critic_target)),
        "log_alpha": ([ref.log_alpha], [new.log_alpha]),
        "actor Adam": (_moments(ref.actor_opt), _moments(new.actor_opt)),
        "critic Adam": (_critic_moments(ref), _critic_moments(new)),
        "alpha Adam": (_moments(ref.alpha_opt), _moments(new.alpha_opt)),
    }

    def same(x: torch.Tensor, y: torch.Tensor) -> bool:
        x, y = x.detach(), y.detach()
        if x.shape != y.shape:
            return False
        if rtol == 0.0:
            return torch.equal(x, y)
        return bool((x - y).abs().max() <= rtol * max(float(x.abs().max()), 1e-30))

    for name, (xs, ys) in pairs.items():
        if len(xs) != len(ys) or not all(same(x, y) for x, y in zip(xs, ys)):
            bad.append(name)
    if any(not same(torch.tensor(float(new_info[k])), torch.tensor(float(ref_info[k]))) for k in ref_info):
        bad.append("logged losses")
    return bad


DEFAULT = TrainConfig()  # the sizes every run trains with unless told otherwise: critics [256, 256], batch 256
SMALL = TrainConfig(subpolicies=3, batch_size=24, gate_hidden=[8], critic_hidden=[16, 16], logstd_hidden=[8])
# sizes whose members' slices (a [2, 13, 7] hidden layer's second member, say) are not 64-byte aligned
ODD = TrainConfig(subpolicies=2, batch_size=13, gate_hidden=[3], critic_hidden=[7, 9], logstd_hidden=[5, 6])
LINEAR = TrainConfig(subpolicies=2, batch_size=20, gate_hidden=[], critic_hidden=[], logstd_hidden=[])
SIX_ACTIONS = TrainConfig(env="walker_walk", subpolicies=4, batch_size=24, gate_hidden=[8], critic_hidden=[16, 16],
                          logstd_hidden=[8])  # 24 features, 6 actions: the action sums of the log-probability


SIZES = [DEFAULT, SMALL, ODD, LINEAR, SIX_ACTIONS]
SIZE_IDS = ["default sizes", "small", "odd sizes", "linear", "six actions"]


def torch_kernels(cfg: TrainConfig) -> TrainConfig:
    return dataclasses.replace(cfg, kernels="torch")


@pytest.mark.parametrize("cfg", SIZES, ids=SIZE_IDS)
def test_the_torch_kernels_update_is_the_autograd_ensemble_one_bit_for_bit(cfg):
    assert _mismatches(torch_kernels(cfg), updates=12) == []


@pytest.mark.parametrize("cfg", SIZES, ids=SIZE_IDS)
def test_the_c_kernels_update_is_the_autograd_ensemble_one_to_float32_rounding(cfg):
    assert cfg.kernels == "c"
    assert _mismatches(cfg, updates=12, rtol=1e-5) == []


@pytest.mark.parametrize("kernels", ["torch", "c"])
@pytest.mark.parametrize("cfg", [DEFAULT, SMALL], ids=["default sizes", "small"])
def test_the_update_is_the_unbatched_one_to_float32_rounding(cfg, kernels):
    assert _mismatches(dataclasses.replace(cfg, kernels=kernels), updates=12, reference=RefSAC, rtol=1e-5) == []


@pytest.mark.parametrize("kernels", ["torch", "c"])
def test_the_rounding_tolerance_still_sees_a_changed_update(monkeypatch, kernels):
    """The float32 comparisons' tolerance is no blindfold: target critics moved at every step
    instead of every second one (a change of the algorithm) fail it."""
    _target_update_every_step(monkeypatch)
    assert _mismatches(dataclasses.replace(SMALL, kernels=kernels), updates=12, reference=RefSAC, rtol=1e-5) != []
    assert _mismatches(dataclasses.replace(SMALL, kernels=kernels), updates=12, rtol=1e-5) != []


def _fused_adam(monkeypatch):
    def step(self):  # torch's fused Adam over the same state: it rounds differently
        for g in self.opt.param_groups:
            g["fused"] = True
            for p in g["params"]:
                p.grad = self.grad_views[id(p)].clone()
        self.opt.step()
    monkeypatch.setattr(passes.FlatAdam, "step", step)


def _polyak_fused_multiply_add(monkeypatch):
    """ca3764c's Polyak step: target + tau * critic in one add (alpha=tau), which rounds once
    where the reference rounds tau * critic first."""
    original = train_module.SAC.update

    def update(self, batch, step):
        target_every = self.cfg.target_update_every
        self.cfg.target_update_every = 10 ** 9  # the trainer's own Polyak step off; this one instead
        try:
            info = original(self, batch, step)
        finally:
            self.cfg.target_update_every = target_every
        if step % target_every == 0:
            with torch.no_grad():
                self._target_flat.mul_(1 - self.cfg.critic_tau)
                self._target_flat.add_(self._critic_flat, alpha=self.cfg.critic_tau)
        return info
    monkeypatch.setattr(train_module.SAC, "update", update)


def _critic_init_without_linear_draws(monkeypatch):
    def init(self, obs_dim, act_dim, hidden):  # ca3764c's: orthogonal straight into the ensemble
        nn.Module.__init__(self)
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weight, self.bias = nn.ParameterList(), nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(2, b, a)
            for m in range(2):
                nn.init.orthogonal_(w[m])
            self.weight.append(nn.Parameter(w.transpose(1, 2).contiguous()))
            self.bias.append(nn.Parameter(torch.zeros(2, 1, b)))
    monkeypatch.setattr(train_module.Critic, "__init__", init)


def _critic_loss_summed_over_the_batch(monkeypatch):
    monkeypatch.setattr(train_module, "F", SimpleNamespace(mse_loss=lambda a, b: F.mse_loss(a, b, reduction="sum")))
    monkeypatch.setattr(train_module, "MSE_REDUCTION", 2)  # at::Reduction::Sum


def _alpha_loss_detached(monkeypatch):
    real = passes.FlatAdam.step

    def step(self):
        if self.params[0].numel() <= passes.ALIGN // 4 and len(self.params) == 1:
            return  # alpha never moves: as if its loss had been written with the detached alpha
        real(self)
    monkeypatch.setattr(passes.FlatAdam, "step", step)


def _target_update_every_step(monkeypatch):
    original = train_module.SAC.update

    def update(self, batch, step):
        return original(self, batch, step * self.cfg.target_update_every)
    monkeypatch.setattr(train_module.SAC, "update", update)


def _entropy_bonus_left_out_of_the_gradient(monkeypatch):
    """The actor's backward without the assignment-entropy bonus (its forward value unchanged)."""
    real = passes.ActorPass.backward
    monkeypatch.setattr(passes.ActorPass, "backward", lambda self, alpha, lam, cp, grads: real(self, alpha, 0.0, cp, grads))


def _one_logit_gradient_one_ulp_off(monkeypatch):
    """One element of the gate's gradient moved to the next float32: the comparison is bit for bit."""
    real = passes.ActorPass.backward

    def backward(self, alpha, lam, cp, grads):
        g_logits, g_logstd = real(self, alpha, lam, cp, grads)
        g_logits[0, 0] = torch.nextafter(g_logits[0, 0], torch.tensor(float("inf")))
        return g_logits, g_logstd
    monkeypatch.setattr(passes.ActorPass, "backward", backward)


def _views_not_aligned(monkeypatch):
    """Flat buffers packed tight (4-byte alignment): MKL writes a gradient into a misaligned
    view, and rounds otherwise than into autograd's fresh (64-byte aligned) tensor."""
    monkeypatch.setattr(passes, "ALIGN", 4)


def _member_slices_written_in_place(monkeypatch):
    """The second member's [13, 7] slice written by MKL directly, not through a fresh tensor."""
    monkeypatch.setattr(passes, "_mm", lambda a, b, out: torch.mm(a, b, out=out))


@pytest.mark.parametrize("plant, cfg", [
    (_fused_adam, SMALL), (_polyak_fused_multiply_add, SMALL), (_critic_loss_summed_over_the_batch, SMALL),
    (_alpha_loss_detached, SMALL), (_target_update_every_step, SMALL), (_entropy_bonus_left_out_of_the_gradient, SMALL),
    (_one_logit_gradient_one_ulp_off, SMALL), (_views_not_aligned, SMALL),
    (_member_slices_written_in_place, ODD)], ids=lambda v: getattr(v, "__name__", ""))
def test_a_planted_change_of_the_update_is_caught(plant, cfg, monkeypatch):
    plant(monkeypatch)
    assert _mismatches(torch_kernels(cfg), updates=12) != [], plant.__name__


# Faults planted in the C kernels' source (faults.C_KERNEL_FAULTS; tests build the mutant), each of
# which the float32 comparison with the autograd ensemble must catch.
C_PLANTS = ["entropy bonus left out of the gradient", "tanh correction's gradient of the wrong sign",
            "mu's own gradient through r left out", "softmax's backward left out (the hard one-hot's gradient)",
            "TD target without the entropy term", "Adam's second bias correction left out",
            "Polyak step that keeps all of the target"]


@pytest.mark.parametrize("plant", C_PLANTS)
def test_a_fault_planted_in_the_c_kernels_is_caught(plant, monkeypatch):
    c_kernels_with(monkeypatch, plant)
    assert _mismatches(SMALL, updates=12, rtol=1e-5) != [], plant


def test_critics_initialised_without_the_linear_draws_are_caught(monkeypatch):
    """The ensemble reference shares the trainer's Critic, so the unbatched one checks its
    initialisation: ca3764c's, orthogonal straight into the ensemble, draws other weights."""
    _critic_init_without_linear_draws(monkeypatch)
    assert _mismatches(SMALL, updates=12, reference=RefSAC, rtol=1e-5) != []
    assert _mismatches(torch_kernels(SMALL), updates=12, reference=RefSAC, rtol=1e-5) != []


def test_min_q_splits_a_tie_as_autograd_does():
    """Critics that differ only in the action's first-layer weights tie exactly where the action
    is 0, with different gradients there: min_q_backward's gradient in the action must be
    autograd's of torch.minimum (half to each member), and a planted tie rule that gives it all
    to Q2 must differ from it."""
    torch.manual_seed(0)
    critic = EnsembleCritic(5, 1, [16, 16])
    with torch.no_grad():
        for w in (*critic.weight, *critic.bias):
            w[1].copy_(w[0])
        critic.weight[0][1, 5].mul_(-2.0)  # member 2's action row
    obs = torch.randn(24, 5)
    act = torch.randn(24, 1)
    act[::2] = 0.0  # every other row: an exact tie
    a1 = act.clone().requires_grad_(True)
    q = critic(obs, a1)
    assert torch.equal(q[0][::2], q[1][::2]) and not torch.equal(q[0][1::2], q[1][1::2])
    torch.minimum(q[0], q[1])[:, 0].sum().backward()

    class AllToQ2(passes.CriticPass):
        def min_q_backward(self, grad):
            q1, q2 = self.q
            self.grad_q[0].copy_(grad[:, None].masked_fill(q1 >= q2, 0))
            self.grad_q[1].copy_(grad[:, None].masked_fill(q1 < q2, 0))
            return self.backward(self.grad_q, None)[:, self.obs_dim:]

    def grad_of(kind) -> torch.Tensor:
        work = kind(critic, 24)
        with torch.no_grad():
            work.min_q(critic, obs, act)
            return work.min_q_backward(torch.ones(24))

    assert torch.equal(a1.grad, grad_of(passes.CriticPass))
    assert not torch.equal(a1.grad, grad_of(AllToQ2))


def test_acting_under_inference_mode_draws_what_no_grad_draws():
    """The exploration action: the old loop sampled under no_grad, this one under inference_mode."""
    torch.manual_seed(3)
    actor = HCActor(Architecture(obs_dim=5, act_dim=1, num_subpolicies=8))
    x = torch.randn(1, 5)
    state = torch.get_rng_state()
    with torch.no_grad():
        a, logp, onehot = actor.sample(x, gumbel=False)
    after = torch.get_rng_state()
    torch.set_rng_state(state)
    with torch.inference_mode():
        b, logq, onehot2 = actor.sample(x, gumbel=False)
    assert torch.equal(a, b) and torch.equal(logp, logq) and torch.equal(onehot, onehot2)
    assert torch.equal(after, torch.get_rng_state())


def test_exploring_with_the_c_kernels_is_sampling_with_torch():
    """SAC.explore with --kernels c (MLPPass and hcx_actor_forward, batch 1) against the torch
    path's actor.sample under inference_mode: the same draw, the same action to float32 rounding."""
    arch = Architecture(obs_dim=24, act_dim=6, num_subpolicies=4, gate_hidden=(8,), logstd_hidden=(8,))
    agents = []
    for k in ("torch", "c"):
        torch.manual_seed(5)
        agents.append(train_module.SAC(dataclasses.replace(SMALL, kernels=k), arch))
    with torch.no_grad():
        for p in agents[0].actor.parameters():  # away from the zero initial biases
            p.add_(0.3 * torch.randn_like(p))
        for p, q in zip(agents[0].actor.parameters(), agents[1].actor.parameters()):
            q.copy_(p)
    for _ in range(3):
        obs = np.random.default_rng(0).standard_normal(24).astype(np.float32)
        state = torch.get_rng_state()
        a = agents[0].explore(obs)
        after = torch.get_rng_state()
        torch.set_rng_state(state)
        b = agents[1].explore(obs)
        assert torch.equal(after, torch.get_rng_state())
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape == (6,)
        assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_a_snapshot_from_before_kernels_resumes_with_the_torch_kernels(tmp_path):
    """A snapshot's config without "kernels" was trained by torch's kernels (all there was):
    resume takes it as --kernels torch, and refuses the default c in one line."""
    from hcexport.errors import BadInput

    saved = dataclasses.asdict(TrainConfig())
    del saved["kernels"]
    train_module._check_same_run(tmp_path / "m.snapshot.pt", saved, TrainConfig(kernels="torch"))
    with pytest.raises(BadInput, match=r"--kernels 'torch'; this command has 'c'"):
        train_module._check_same_run(tmp_path / "m.snapshot.pt", saved, TrainConfig())
