"""SAC with a HyperCombinator actor (paper Algorithms 1 and 2), sized for 2 CPU cores.

Double Q with target networks and a learned alpha, as in SAC. The HC-specific parts:
  - the actor update draws a hard straight-through Gumbel-softmax assignment (temperature tau);
  - interaction with the environment never adds Gumbel noise: the first maximal logit is used,
    and the action is sampled from the squashed normal around tanh(theta_k x + b);
  - three guards against collapse onto one sub-policy (App. D.1): the temperature, a bonus
    lambda_assig * H(batch-mean assignment), and weight decay on the gate's last layer.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hcexport.errors import BadInput
from hcexport.formats import checkpoint, snapshot
from hcexport.learn import state as learn_state
from hcexport.learn.config import TrainConfig
from hcexport.model import (
    Architecture,
    HCActor,
    assignment_entropy,
    deployed_action,
    first_argmax_onehot,
    mlp,
    orthogonal_init,
)
from hcexport.policy import scale_action
from hcexport.sensors import FeatureRanges
from hcexport.sim import envs


class Critic(nn.Module):
    """The two Q networks of SAC as one ensemble: layer i of both is one [2, in, out] weight,
    and each hidden layer of both one baddbmm, instead of two Linear calls (and twice the
    kernel launches). The last layer (one output each) is one addmm per member: there baddbmm
    sums the products in another order than nn.Linear does, and rounds differently. Each network
    is [obs + act, *hidden, 1] with ReLU between layers, its weights initialised orthogonally
    and its biases at zero. forward returns [2, B, 1]: Q1 and Q2.

    The initial weights are those of two separate mlp()s with orthogonal_init, built here and
    copied in: the same values from the same seed, and the same draws taken from torch's
    generator (nn.Linear's own kaiming-uniform initialisation, then the orthogonal one, Q1's
    layers before Q2's), so every later draw of the run (exploration noise, Gumbel noise) is
    the one the unbatched critics would have seen too."""

    members = 2

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        nets = [mlp(sizes) for _ in range(self.members)]
        for net in nets:
            net.apply(orthogonal_init)
        layers = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        self.weight = nn.ParameterList()
        self.bias = nn.ParameterList()
        for i in range(len(sizes) - 1):  # a Linear's weight is [out, in]: stored transposed, [2, in, out]
            w = torch.stack([layers[m][i].weight.detach().T for m in range(self.members)])
            b = torch.stack([layers[m][i].bias.detach()[None] for m in range(self.members)])
            self.weight.append(nn.Parameter(w.contiguous()))
            self.bias.append(nn.Parameter(b.contiguous()))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1).expand(self.members, -1, -1)
        last = len(self.weight) - 1
        for i, (w, b) in enumerate(zip(self.weight, self.bias)):
            if i < last:
                x = torch.relu(torch.baddbmm(b, x, w))
        # The last layer member by member; unbind rather than x[m], so that the backward pass
        # stacks the members' gradients instead of filling a zero tensor for each.
        parts = zip(x.unbind(0), self.weight[last].unbind(0), self.bias[last].unbind(0))
        return torch.stack([torch.addmm(bm, xm, wm) for xm, wm, bm in parts])


class Replay:
    """The transitions in one float32 array, one row each: obs, action, reward, next obs,
    not-done. A batch is one fancy index of rows (one copy), split into views."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.widths = [obs_dim, act_dim, 1, obs_dim, 1]
        self.data = np.zeros((capacity, sum(self.widths)), np.float32)
        self.size = 0

    @property
    def obs(self) -> np.ndarray:
        return self.data[:, :self.obs_dim]

    @property
    def next_obs(self) -> np.ndarray:
        start = self.obs_dim + self.act_dim + 1
        return self.data[:, start:start + self.obs_dim]

    def add(self, o: np.ndarray, a: np.ndarray, r: float, o2: np.ndarray, done: bool) -> None:
        self.data[self.size] = np.concatenate([o, a, [r], o2, [0.0 if done else 1.0]])
        self.size += 1

    def sample(self, rng: np.random.Generator, n: int) -> list[torch.Tensor]:
        idx = rng.integers(0, self.size, size=n)
        return list(torch.from_numpy(self.data[idx]).split(self.widths, dim=1))


def evaluate(actor: HCActor, task: str, seeds: list[int], keys: tuple[str, ...]) -> tuple[list[float], np.ndarray]:
    """Deterministic returns on the given task seeds, and the sub-policy usage counts.

    The action is the deployed one (model.deployed_action, as every backend computes it), so
    these returns are those hcexport verify's torch reference gets.
    """
    counts = np.zeros(actor.arch.num_subpolicies, np.int64)
    returns = []
    spec = envs.spec(task)
    low = torch.tensor(spec.action_low, dtype=torch.float32)
    high = torch.tensor(spec.action_high, dtype=torch.float32)
    for s in seeds:
        env = envs.load(task, seed=s)
        ts = env.reset()
        total = 0.0
        while not ts.last():
            x = torch.as_tensor(envs.flatten(ts.observation, keys), dtype=torch.float32)[None]
            with torch.inference_mode():
                logits = actor.logits(x)
                onehot = first_argmax_onehot(logits)
                a = deployed_action(actor.pre_activation(x, onehot), low, high)
                k = onehot.argmax(-1)
            counts[int(k)] += 1
            ts = env.step(a[0].numpy().astype(np.float64))
            total += float(ts.reward or 0.0)
        returns.append(total)
    return returns, counts


class SAC:
    """SAC's update, written for a CPU core: the twin critics as one batched ensemble, one
    Adam step per optimiser over all its tensors at once (adam_step), no critic weight
    gradients in the actor's backward pass (they were discarded anyway), one exp of log-alpha
    per update, and losses returned as tensors, read only when an evaluation logs them.

    It computes what the unbatched trainer before it (two nn.Sequential critics and
    torch.optim.Adam's default step, ca3764c^) computes, bit for bit: the same initial weights
    and generator draws, the same losses and their reductions (mse of each critic, summed; the
    elementwise minimum of the two Qs, whose gradient a tie splits in half), the same Adam
    arithmetic, the same Polyak update. tests/test_train.py holds that trainer as the reference
    and compares every parameter after a run of updates."""

    def __init__(self, cfg: TrainConfig, arch: Architecture) -> None:
        self.cfg = cfg
        self.actor = HCActor(arch)
        self.critic = Critic(arch.obs_dim, arch.act_dim, cfg.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._critic_params: list[torch.Tensor] = list(self.critic.parameters())
        self._target_params: list[torch.Tensor] = list(self.critic_target.parameters())
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -float(arch.act_dim)
        last = self.actor.gate_last_layer()
        decayed = {id(last.weight)}
        others = [p for p in self.actor.parameters() if id(p) not in decayed]
        groups: list[dict[str, Any]] = [{"params": others},
                                        {"params": [last.weight], "weight_decay": cfg.gate_weight_decay}]
        # torch's Adam holds the hyperparameters and the moments (snapshots save its
        # state_dict); adam_step applies its default step to them.
        self.actor_opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def update(self, batch: list[torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        obs, act, rew, next_obs, not_done = batch
        alpha = self.log_alpha.exp()
        alpha_now = alpha.detach()
        with torch.no_grad():
            # Target actions come from the policy as it interacts: no Gumbel noise.
            next_a, next_logp, _ = self.actor.sample(next_obs, gumbel=False)
            tq = self.critic_target(next_obs, next_a)
            target = rew + not_done * self.cfg.discount * (torch.minimum(tq[0], tq[1]) - alpha_now * next_logp[:, None])
        q = self.critic(obs, act)
        critic_loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        adam_step(self.critic_opt)

        # Algorithm 2: actor and alpha, with the Gumbel straight-through assignment. The
        # critics' weights take no gradient here: only the action's path through them.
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
        adam_step(self.actor_opt)
        alpha_loss = (alpha * (-logp.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        adam_step(self.alpha_opt)

        if step % self.cfg.target_update_every == 0:
            with torch.no_grad():  # target <- (1 - tau) target + tau critic, all tensors at once
                torch._foreach_mul_(self._target_params, 1 - self.cfg.critic_tau)
                torch._foreach_add_(self._target_params, torch._foreach_mul(self._critic_params, self.cfg.critic_tau))
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha": self.log_alpha.detach().exp(), "assignment_entropy": h_assig.detach()}


@torch.no_grad()
def adam_step(opt: torch.optim.Adam) -> None:
    """torch.optim.Adam's default step (its single-tensor arithmetic, op for op: L2 weight decay
    added to the gradient, lerp of the first moment, mul and addcmul of the second, the bias
    corrections in double precision, addcdiv) on each parameter group at once, without
    Optimizer.step's per-call bookkeeping. Its state is the optimiser's own ("step",
    "exp_avg", "exp_avg_sq"), so state_dict and load_state_dict are unchanged. Fused Adam is
    faster still, but rounds differently, and a trainer that rounds differently learns a
    different run from the same seed."""
    for group in opt.param_groups:
        if any(group.get(k) for k in ("amsgrad", "maximize", "decoupled_weight_decay", "differentiable", "capturable")):
            raise AssertionError("adam_step implements Adam's default step only")
        params = [p for p in group["params"] if p.grad is not None]  # as Adam: a parameter without a gradient waits
        grads = [p.grad for p in params if p.grad is not None]
        if not params:
            continue
        states = [opt.state[p] for p in params]
        for p, st in zip(params, states):
            if not st:  # as Adam's _init_group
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


def _validate(cfg: TrainConfig) -> None:
    """Every field of TrainConfig has a rule here (a new field without one fails the first
    check), so no flag reaches the trainer unchecked."""
    ints = {"subpolicies": (1, checkpoint.MAX_SUBPOLICIES), "steps": (1, None), "seed": (0, envs.MAX_SEED),
            "batch_size": (1, None), "seed_steps": (0, None), "target_update_every": (1, None),
            "eval_every": (1, None), "eval_episodes": (1, None), "final_eval_episodes": (1, None),
            "threads": (1, None), "snapshot_every": (1, None)}
    positive = ("lr", "alpha_lr", "init_alpha", "temperature")  # finite, > 0
    non_negative = ("lambda_assig", "gate_weight_decay")        # finite, >= 0
    fractions = ("discount", "critic_tau")                      # in (0, 1]
    widths = ("gate_hidden", "logstd_hidden", "critic_hidden")
    ruled = {"env", *ints, *positive, *non_negative, *fractions, *widths}
    unruled = sorted({f.name for f in fields(TrainConfig)} - ruled)
    assert not unruled, f"TrainConfig fields without a validation rule: {unruled}"
    envs.resolve(cfg.env)

    def flag(name: str) -> str:
        return "--" + name.replace("_", "-")

    for name, (low, high) in ints.items():
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < low or (high is not None and v > high):
            span = f"{low} .. {high}" if high is not None else f">= {low}"
            raise BadInput(f"{flag(name)} is {v!r}, expected an integer {span}")
    for name in (*positive, *non_negative, *fractions):
        v = getattr(cfg, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (
            v > 0 if name in positive else v >= 0 if name in non_negative else 0 < v <= 1)
        if not ok:
            want = "> 0" if name in positive else ">= 0" if name in non_negative else "in (0, 1]"
            raise BadInput(f"{flag(name)} is {v!r}, expected a finite number {want}")
    for name in widths:
        if any(isinstance(w, bool) or w < 1 for w in getattr(cfg, name)):  # empty: a linear network
            raise BadInput(f"{flag(name)} is {getattr(cfg, name)!r}: every hidden width must be >= 1")


def train(cfg: TrainConfig, out: Path, command: str = "",
          progress: Callable[[int, dict[str, Any] | None], None] | None = None,
          resume: bool = False, announce: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train, evaluate every ``eval_every`` steps, and write ``out`` plus its logs beside it.

    Beside ``out`` (say model.pt): model.train.jsonl (one line per evaluation, with the
    sub-policy usage histogram; appended as training goes), model.curve.png,
    model.command.txt, and model.snapshot.pt, the run's whole state, rewritten atomically every
    ``snapshot_every`` steps (formats/snapshot). ``resume`` continues from that snapshot, with
    the result an uninterrupted run would have had, byte for byte; it refuses (exit 2) when
    there is none, when it is corrupt, or when this command's flags differ from the run's.
    ``progress(step, row)`` is called after every environment step, with the evaluation's log
    row when one was just made (else None); ``announce(line)`` gets one line per snapshot
    written or resumed from. The UI is the caller's.
    """
    _validate(cfg)
    out = Path(out)
    if not out.parent.is_dir():
        raise BadInput(f"output folder {str(out.parent)!r} does not exist")
    snap_path = snapshot.path_for(out)
    resumed = snapshot.read(snap_path) if resume else None
    if resumed is not None:
        _check_same_run(snap_path, resumed["config"], cfg)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    spec = envs.spec(cfg.env)
    arch = Architecture(
        obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=cfg.subpolicies,
        gate_hidden=tuple(cfg.gate_hidden), logstd_hidden=tuple(cfg.logstd_hidden),
        temperature=cfg.temperature,
    )
    task = spec
    agent = SAC(cfg, arch)
    replay = Replay(cfg.steps, arch.obs_dim, arch.act_dim)
    env = envs.load(cfg.env, seed=cfg.seed)
    keys = spec.observation_keys
    log_path = out.with_suffix(".train.jsonl")
    history: list[dict[str, Any]] = []
    updates, t_updates, t_learning = 0, 0.0, 0.0
    info: dict[str, Any] = {}
    first = 1
    if resumed is not None:
        obs = learn_state.restore(snap_path, resumed, agent=agent, replay=replay, rng=rng, env=env)
        first = resumed["step"] + 1
        command = resumed["command"]  # the run's command: the checkpoints record how the run began
        history = list(resumed["history"])
        updates = int(resumed["trainer"]["updates"])
        info = dict(resumed["trainer"]["info"])
        log_path.write_text("".join(json.dumps(row) + "\n" for row in history))  # drop rows after the snapshot
        if announce:
            announce(f"resumed {snap_path} at step {resumed['step']} ({replay.size} transitions in the replay buffer)")
    else:
        snap_path.unlink(missing_ok=True)  # a stale snapshot of an earlier run is never resumed into this one
        log_path.write_text("")
        if command:
            out.with_suffix(".command.txt").write_text(command + "\n")
        ts = env.reset()
        obs = envs.flatten(ts.observation, keys).astype(np.float32)
    t0 = time.perf_counter()

    def save(returns: list[float], seeds: list[int], step: int) -> None:
        training = {"config": asdict(cfg), "seed": cfg.seed, "steps": step, "command": command}
        if replay.size:  # every observation trained on: each transition's, and the one after it
            seen = np.concatenate([replay.obs[:replay.size], replay.next_obs[:replay.size]])
            training[checkpoint.RANGES_KEY] = FeatureRanges.measure(seen, "replay").to_dict()
        evaluation = {"returns": [float(r) for r in returns], "seeds": seeds}
        checkpoint.save(out, agent.actor.state_dict(), arch, task, training, evaluation)

    def run_eval(step: int, episodes: int) -> None:
        seeds = list(range(episodes))
        agent.actor.eval()
        returns, counts = evaluate(agent.actor, cfg.env, seeds, keys)
        agent.actor.train()
        learned = step - cfg.seed_steps if step > cfg.seed_steps else 0
        row = {"step": step, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
               "returns": returns, "seeds": seeds, "subpolicy_usage": counts.tolist(),
               "distinct_subpolicies": int((counts > 0).sum()), "elapsed_s": round(time.perf_counter() - t0, 1),
               "updates_per_s": round(updates_here / t_updates, 1) if t_updates else None,
               "steps_per_s": round(learned_here / t_learning, 1) if t_learning and learned else None,
               **{k: float(v) for k, v in info.items()}}
        history.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        save(returns, seeds, step)

    low, high = np.array(spec.action_low, np.float64), np.array(spec.action_high, np.float64)
    updates_here = learned_here = 0  # in this process: the rates are of this process's work
    for step in range(first, cfg.steps + 1):
        t_step = time.perf_counter()
        if step <= cfg.seed_steps:
            action = rng.uniform(-1.0, 1.0, arch.act_dim).astype(np.float32)
        else:
            with torch.inference_mode():
                a, _, _ = agent.actor.sample(torch.from_numpy(obs)[None], gumbel=False)
            action = a[0].numpy()
        ts = env.step(scale_action(action.astype(np.float64), low, high))
        next_obs = envs.flatten(ts.observation, keys).astype(np.float32)
        # dm_control episodes end by a time limit only: bootstrap through it (not done).
        replay.add(obs, action, float(ts.reward or 0.0), next_obs, done=False)
        obs = next_obs
        if ts.last():
            ts = env.reset()
            obs = envs.flatten(ts.observation, keys).astype(np.float32)
        if step > cfg.seed_steps:
            t = time.perf_counter()
            info = agent.update(replay.sample(rng, cfg.batch_size), step)
            t_updates += time.perf_counter() - t
            t_learning += time.perf_counter() - t_step  # acting, the task's step and the update
            updates += 1
            updates_here += 1
            learned_here += 1
        row = None
        if step % cfg.eval_every == 0 and step < cfg.steps:
            run_eval(step, cfg.eval_episodes)
            row = history[-1]
        if step == cfg.steps:
            run_eval(cfg.steps, cfg.final_eval_episodes)
            row = history[-1]
        if step % cfg.snapshot_every == 0 and step < cfg.steps:
            data = learn_state.payload(config=asdict(cfg), command=command, step=step, agent=agent, replay=replay,
                                       rng=rng, env=env, obs=obs, updates=updates,
                                       info={k: float(v) for k, v in info.items()}, history=history)
            snapshot.write(snap_path, data)
            if announce:
                announce(f"step {step}: snapshot {snap_path.name}, {len(data) / 2**20:.1f} MiB "
                         f"({replay.size} transitions in the replay buffer)")
        if progress:
            progress(step, row)
    plot_curve(history, out.with_suffix(".curve.png"), cfg.env, cfg.subpolicies)
    return history[-1]


def _check_same_run(path: Path, saved: Any, cfg: TrainConfig) -> None:
    """--resume continues the run the snapshot is of: every flag must be the one it began with."""
    now = asdict(cfg)
    if not isinstance(saved, dict) or set(saved) != set(now):
        raise snapshot.fail(path, "was written by a trainer with other settings; start the run again without --resume")
    for name, value in now.items():
        if saved[name] != value:
            raise snapshot.fail(path, f"is of a run with --{name.replace('_', '-')} {saved[name]!r}; this command "
                                      f"has {value!r} (resume with the run's own flags)")


def plot_curve(history: list[dict[str, Any]], path: Path, env: str, d_g: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    mean = np.array([h["mean_return"] for h in history])
    std = np.array([h["std_return"] for h in history])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax.plot(steps, mean, marker="o")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic return")
    ax.set_title(f"{env}, HC{d_g}: evaluation return")
    ax.grid(alpha=0.3)
    usage = np.array([h["subpolicy_usage"] for h in history], dtype=float)
    share = usage / usage.sum(1, keepdims=True)
    ax2.stackplot(steps, share.T, labels=[f"B{k}" for k in range(share.shape[1])])
    ax2.set_xlabel("environment steps")
    ax2.set_ylabel("share of evaluation steps")
    ax2.set_title("sub-policy usage")
    ax2.set_ylim(0, 1)
    if share.shape[1] <= 16:
        ax2.legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
