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


def test_every_config_field_has_a_validation_rule(monkeypatch):
    """A field added to TrainConfig without a rule in train._validate fails loudly (planted here)."""
    import dataclasses

    import pytest

    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig

    train_module._validate(TrainConfig())  # the defaults pass
    Planted = dataclasses.make_dataclass("Planted", [("new_knob", float, 1.0)], bases=(TrainConfig,))
    monkeypatch.setattr(train_module, "TrainConfig", Planted)
    with pytest.raises(AssertionError, match="new_knob"):
        train_module._validate(Planted())


# -- the optimised update against the trainer before it ------------------------------------
# The unbatched SAC of ca3764c^ (hcexport/learn/train.py there), kept verbatim as the reference:
# two nn.Sequential critics, torch.optim.Adam's default step, a Polyak loop over tensors. The
# optimised trainer must compute what it computes, bit for bit: then a same-seed run learns the
# same run, which no comparison of returns over a few seeds could show as surely.

import copy  # noqa: E402
import math  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from hcexport.learn import train as train_module  # noqa: E402
from hcexport.learn.config import TrainConfig  # noqa: E402
from hcexport.model import Architecture, HCActor, assignment_entropy, mlp, orthogonal_init  # noqa: E402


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


def _stacked(critic: RefCritic) -> list[torch.Tensor]:
    """The reference critics' tensors in the ensemble's order and layout ([2, in, out], [2, 1, out])."""
    layers = [[m for m in net if isinstance(m, nn.Linear)] for net in (critic.q1, critic.q2)]
    n = len(layers[0])
    return ([torch.stack([layers[k][i].weight.T for k in range(2)]) for i in range(n)]
            + [torch.stack([layers[k][i].bias[None] for k in range(2)]) for i in range(n)])


def _ensemble(critic) -> list[torch.Tensor]:
    return [*critic.weight, *critic.bias]


def _moments(opt: torch.optim.Adam) -> list[torch.Tensor]:
    """Each parameter's step count and moments (none for a parameter never stepped)."""
    return [opt.state[p][k] for g in opt.param_groups for p in g["params"] if opt.state[p]
            for k in ("step", "exp_avg", "exp_avg_sq")]


def _ref_critic_moments(opt: torch.optim.Adam) -> list[torch.Tensor]:
    """The reference critics' Adam moments, stacked into the ensemble's layout and order."""
    params = list(opt.param_groups[0]["params"])  # q1: w0 b0 w1 b1 ...; then q2
    half = len(params) // 2
    out = []
    for key in ("exp_avg", "exp_avg_sq"):
        per = [[opt.state[p][key] for p in params[:half]], [opt.state[p][key] for p in params[half:]]]
        ws = [torch.stack([per[k][i].T for k in range(2)]) for i in range(0, half, 2)]
        bs = [torch.stack([per[k][i][None] for k in range(2)]) for i in range(1, half, 2)]
        out += ws + bs
    return out


def _mismatches(cfg: TrainConfig, updates: int, seed: int = 7) -> list[str]:
    """Build both trainers from one seed, give both the same batches from one real replay
    buffer (the optimised one's strided views, the reference contiguous copies, as its five
    arrays gave), and name every tensor or generator state that differs in any bit."""
    spec = train_module.envs.spec(cfg.env)
    arch = Architecture(obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=cfg.subpolicies,
                        gate_hidden=tuple(cfg.gate_hidden), logstd_hidden=tuple(cfg.logstd_hidden),
                        temperature=cfg.temperature)
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    ref = RefSAC(cfg, arch)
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
        ref_info = ref.update([t.contiguous().clone() for t in batch], step)
        after = torch.get_rng_state()
        torch.set_rng_state(state)
        new_info = new.update(batch, step)
        if not torch.equal(after, torch.get_rng_state()):
            bad.append(f"torch generator after update {step}")
    pairs = {
        "actor": (list(ref.actor.parameters()), list(new.actor.parameters())),
        "critic": (_stacked(ref.critic), _ensemble(new.critic)),
        "critic target": (_stacked(ref.critic_target), _ensemble(new.critic_target)),
        "log_alpha": ([ref.log_alpha], [new.log_alpha]),
        "actor Adam": (_moments(ref.actor_opt), _moments(new.actor_opt)),
        "critic Adam": (_ref_critic_moments(ref.critic_opt),
                        [new.critic_opt.state[p][k] for k in ("exp_avg", "exp_avg_sq") for p in new._critic_params]),
        "alpha Adam": (_moments(ref.alpha_opt), _moments(new.alpha_opt)),
    }
    for name, (xs, ys) in pairs.items():
        if len(xs) != len(ys) or not all(x.shape == y.shape and torch.equal(x.detach(), y.detach()) for x, y in zip(xs, ys)):
            bad.append(name)
    if any(float(new_info[k]) != ref_info[k] for k in ref_info):
        bad.append("logged losses")
    return bad


DEFAULT = TrainConfig()  # the sizes every run trains with unless told otherwise: critics [256, 256], batch 256
SMALL = TrainConfig(subpolicies=3, batch_size=24, gate_hidden=[8], critic_hidden=[16, 16], logstd_hidden=[8])


@pytest.mark.parametrize("cfg", [DEFAULT, SMALL], ids=["default sizes", "small, batch 24"])
def test_the_optimised_update_is_the_unbatched_one_bit_for_bit(cfg):
    assert _mismatches(cfg, updates=12) == []


def _fused_adam(monkeypatch):
    def step(opt):
        for g in opt.param_groups:
            g["fused"] = True
        opt.step()
    monkeypatch.setattr(train_module, "adam_step", step)


def _polyak_fused_multiply_add(monkeypatch):
    """ca3764c's Polyak step: target + tau * critic in one foreach add (alpha=tau), which
    rounds once where the reference rounds tau * critic first."""
    real = torch._foreach_add_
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
                torch._foreach_mul_(self._target_params, 1 - self.cfg.critic_tau)
                real(self._target_params, self._critic_params, alpha=self.cfg.critic_tau)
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


def _alpha_loss_detached(monkeypatch):
    real = train_module.adam_step

    def step(opt):
        if any(p.dim() == 0 for g in opt.param_groups for p in g["params"]):
            return  # alpha never moves: as if its loss had been written with the detached alpha
        real(opt)
    monkeypatch.setattr(train_module, "adam_step", step)


def _target_update_every_step(monkeypatch):
    original = train_module.SAC.update

    def update(self, batch, step):
        return original(self, batch, step * self.cfg.target_update_every)
    monkeypatch.setattr(train_module.SAC, "update", update)


@pytest.mark.parametrize("plant", [_fused_adam, _polyak_fused_multiply_add, _critic_init_without_linear_draws,
                                   _critic_loss_summed_over_the_batch, _alpha_loss_detached, _target_update_every_step])
def test_a_planted_change_of_the_update_is_caught(plant, monkeypatch):
    plant(monkeypatch)
    assert _mismatches(SMALL, updates=12) != [], plant.__name__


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
