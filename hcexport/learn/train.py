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
from hcexport.formats import checkpoint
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
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.q1 = mlp([obs_dim + act_dim, *hidden, 1])
        self.q2 = mlp([obs_dim + act_dim, *hidden, 1])
        self.apply(orthogonal_init)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x), self.q2(x)


class Replay:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros((capacity, 1), np.float32)
        self.not_done = np.zeros((capacity, 1), np.float32)
        self.size = 0

    def add(self, o: np.ndarray, a: np.ndarray, r: float, o2: np.ndarray, done: bool) -> None:
        i = self.size
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i] = o, a, r, o2
        self.not_done[i] = 0.0 if done else 1.0
        self.size += 1

    def sample(self, rng: np.random.Generator, n: int) -> list[torch.Tensor]:
        idx = rng.integers(0, self.size, size=n)
        return [torch.from_numpy(x[idx]) for x in (self.obs, self.act, self.rew, self.next_obs, self.not_done)]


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
            with torch.no_grad():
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
    def __init__(self, cfg: TrainConfig, arch: Architecture) -> None:
        self.cfg = cfg
        self.actor = HCActor(arch)
        self.critic = Critic(arch.obs_dim, arch.act_dim, cfg.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -float(arch.act_dim)
        last = self.actor.gate_last_layer()
        decayed = {id(last.weight)}
        others = [p for p in self.actor.parameters() if id(p) not in decayed]
        groups: list[dict[str, Any]] = [{"params": others},
                                        {"params": [last.weight], "weight_decay": cfg.gate_weight_decay}]
        self.actor_opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def update(self, batch: list[torch.Tensor], step: int) -> dict[str, float]:
        obs, act, rew, next_obs, not_done = batch
        with torch.no_grad():
            # Target actions come from the policy as it interacts: no Gumbel noise.
            next_a, next_logp, _ = self.actor.sample(next_obs, gumbel=False)
            tq1, tq2 = self.critic_target(next_obs, next_a)
            target = rew + not_done * self.cfg.discount * (torch.min(tq1, tq2) - self.alpha * next_logp[:, None])
        q1, q2 = self.critic(obs, act)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Algorithm 2: actor and alpha, with the Gumbel straight-through assignment.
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
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(),
                "alpha": self.alpha.item(), "assignment_entropy": h_assig.item()}


def _validate(cfg: TrainConfig) -> None:
    """Every field of TrainConfig has a rule here (a new field without one fails the first
    check), so no flag reaches the trainer unchecked."""
    ints = {"subpolicies": (1, checkpoint.MAX_SUBPOLICIES), "steps": (1, None), "seed": (0, envs.MAX_SEED),
            "batch_size": (1, None), "seed_steps": (0, None), "target_update_every": (1, None),
            "eval_every": (1, None), "eval_episodes": (1, None), "final_eval_episodes": (1, None),
            "threads": (1, None)}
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
          progress: Callable[[int, dict[str, Any] | None], None] | None = None) -> dict[str, Any]:
    """Train, evaluate every ``eval_every`` steps, and write ``out`` plus its logs beside it.

    Beside ``out`` (say model.pt): model.train.jsonl (one line per evaluation, with the
    sub-policy usage histogram; appended as training goes), model.curve.png, and
    model.command.txt. ``progress(step, row)`` is called after every environment step, with
    the evaluation's log row when one was just made (else None); the UI is the caller's.
    """
    _validate(cfg)
    out = Path(out)
    if not out.parent.is_dir():
        raise BadInput(f"output folder {str(out.parent)!r} does not exist")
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
    log_path.write_text("")
    if command:
        out.with_suffix(".command.txt").write_text(command + "\n")
    history: list[dict[str, Any]] = []
    t0 = time.time()
    updates, t_updates = 0, 0.0

    def save(returns: list[float], seeds: list[int], step: int) -> None:
        training = {"config": asdict(cfg), "seed": cfg.seed, "steps": step, "command": command}
        if replay.size:  # every observation trained on: each transition's, and the one after it
            seen = np.concatenate([replay.obs[:replay.size], replay.next_obs[:replay.size]])
            training[checkpoint.RANGES_KEY] = FeatureRanges.measure(seen, "replay").to_dict()
        evaluation = {"returns": [float(r) for r in returns], "seeds": seeds}
        checkpoint.save(out, agent.actor.state_dict(), arch, task, training, evaluation)

    def run_eval(step: int, episodes: int, info: dict[str, float]) -> list[float]:
        seeds = list(range(episodes))
        agent.actor.eval()
        returns, counts = evaluate(agent.actor, cfg.env, seeds, keys)
        agent.actor.train()
        row = {"step": step, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
               "returns": returns, "seeds": seeds, "subpolicy_usage": counts.tolist(),
               "distinct_subpolicies": int((counts > 0).sum()), "elapsed_s": round(time.time() - t0, 1),
               "updates_per_s": round(updates / t_updates, 1) if t_updates else None, **info}
        history.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        save(returns, seeds, step)
        return returns

    ts = env.reset()
    obs = envs.flatten(ts.observation, keys).astype(np.float32)
    info: dict[str, float] = {}
    low, high = np.array(spec.action_low, np.float64), np.array(spec.action_high, np.float64)
    for step in range(1, cfg.steps + 1):
        if step <= cfg.seed_steps:
            action = rng.uniform(-1.0, 1.0, arch.act_dim).astype(np.float32)
        else:
            with torch.no_grad():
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
            t = time.time()
            info = agent.update(replay.sample(rng, cfg.batch_size), step)
            t_updates += time.time() - t
            updates += 1
        row = None
        if step % cfg.eval_every == 0 and step < cfg.steps:
            run_eval(step, cfg.eval_episodes, info)
            row = history[-1]
        if step == cfg.steps:
            run_eval(cfg.steps, cfg.final_eval_episodes, info)
            row = history[-1]
        if progress:
            progress(step, row)
    plot_curve(history, out.with_suffix(".curve.png"), cfg.env, cfg.subpolicies)
    return history[-1]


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
