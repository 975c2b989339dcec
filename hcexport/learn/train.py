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
import io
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
from hcexport.formats import checkpoint, lock, snapshot
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.learn import kernels, passes
from hcexport.learn import state as learn_state
from hcexport.learn.config import TrainConfig
from hcexport.model import (
    Architecture,
    HCActor,
    deployed_action,
    first_argmax_onehot,
    mlp,
    orthogonal_init,
)
from hcexport.policy import scale_action
from hcexport.provenance import shareable_command
from hcexport.sensors import FeatureRanges
from hcexport.sim import envs

aten = torch.ops.aten
MSE_REDUCTION = 1
"""at::Reduction::Mean, for aten.mse_loss_backward: the critics' loss is F.mse_loss's default mean."""
KERNELS = ("c", "torch")
"""TrainConfig.kernels: learn/kernels' fused C, or learn/passes' torch kernels alone."""
SIDE_SUFFIXES = (".train.jsonl", ".command.txt", ".curve.png", ".snapshot.pt", ".lock")
"""What train writes beside its checkpoint model.pt: model.train.jsonl, ..., model.lock."""


class Critic(nn.Module):
    """The two Q networks of SAC as one ensemble's parameters: layer i of both is one [2, in,
    out] weight and one [2, 1, out] bias, so that each hidden layer of both is one baddbmm
    (learn/passes.CriticPass computes them; the last layer, one output each, is one addmm per
    member: there baddbmm sums the products in another order than nn.Linear does, and rounds
    differently). Each network is [obs + act, *hidden, 1] with ReLU between layers, its weights
    initialised orthogonally and its biases at zero.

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


class Replay:
    """The transitions in one float32 array, one row each: obs, action, reward, next obs,
    not-done. A batch is one fancy index of rows, split into five contiguous tensors of torch's
    own (64-byte aligned) allocation: MKL's matmul can round differently with an input at
    another alignment, and a strided view of numpy's copy sits wherever numpy's allocator put
    it, so the same run could differ from one process (or machine) to another."""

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
        rows = torch.from_numpy(self.data[idx]).split(self.widths, dim=1)
        return [part.clone(memory_format=torch.contiguous_format) for part in rows]


def evaluate(actor: HCActor, task: str, seeds: list[int], keys: tuple[str, ...]) -> tuple[list[float], np.ndarray]:
    """Deterministic returns on the given task seeds, and the sub-policy usage counts (an episode
    ends at the time limit, or where a Gymnasium task terminates).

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
    """SAC's update, written for a CPU core: the twin critics as one batched ensemble; their
    passes, the actor's two MLPs and the actor's loss written out by hand on reused buffers
    (learn/passes); Adam on each parameter group as one flat buffer (passes.FlatAdam); no
    critic weight gradients in the actor's backward pass (they were discarded anyway); one exp
    of log-alpha per update; losses returned as tensors, read only when an evaluation logs them.

    With cfg.kernels "torch" it computes what the autograd trainer before it (d72bca2: the same
    ensemble through autograd, Adam's default step over per-tensor lists) computes, bit for bit:
    the same initial weights and generator draws, the same losses and their reductions (mse of
    each critic, summed; the elementwise minimum of the two Qs, whose gradient a tie splits in
    half), the same kernels in the backward passes, the same Adam arithmetic, the same Polyak
    update. With "c" (the default) the work between the matmuls is learn/kernels' fused C
    (``_update_fused``, ``explore``): the same steps and draws, to float32 rounding. Both are the
    unbatched SAC of ca3764c^ (two nn.Sequential critics, torch.optim.Adam) to float32 rounding.
    tests/test_train.py holds both trainers as references."""

    def __init__(self, cfg: TrainConfig, arch: Architecture,
                 init_actor: dict[str, torch.Tensor] | None = None) -> None:
        self.cfg = cfg
        self.actor = HCActor(arch)
        if init_actor is not None:  # fine-tuning (learn/imitate): SAC from a given actor, before the
            self.actor.load_state_dict(init_actor)  # optimisers flatten its parameters
        self.critic = Critic(arch.obs_dim, arch.act_dim, cfg.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = -float(arch.act_dim)
        last = self.actor.gate_last_layer()
        decayed = {id(last.weight)}
        others = [p for p in self.actor.parameters() if id(p) not in decayed]
        groups: list[dict[str, Any]] = [{"params": others},
                                        {"params": [last.weight], "weight_decay": cfg.gate_weight_decay}]
        # torch's Adam holds the hyperparameters and the moments (snapshots save its
        # state_dict); FlatAdam applies its default step to them, and owns the gradients.
        self.actor_opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(list(self.critic.parameters()), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.adams = {"actor": passes.FlatAdam(self.actor_opt), "critic": passes.FlatAdam(self.critic_opt),
                      "alpha": passes.FlatAdam(self.alpha_opt)}
        self._target_flat, _ = passes.flatten_parameters(list(self.critic_target.parameters()))
        self._critic_flat = self.adams["critic"].params[0]
        self._polyak = torch.empty_like(self._critic_flat)  # tau * critic, before it is added
        critic_grads = self.adams["critic"].grad_views
        self._critic_grads = [critic_grads[id(p)] for p in self.critic.parameters()]
        self._work: tuple[int, passes.CriticPass, passes.MLPPass, passes.MLPPass, passes.ActorPass] | None = None
        self.kernels = kernels.Kernels(self.actor) if cfg.kernels == "c" else None
        self._fused: tuple[int, FusedBuffers] | None = None
        self._acting: tuple[torch.Tensor, passes.MLPPass, passes.MLPPass, kernels.ActorSample] | None = None

    def restored(self) -> None:
        """After the optimisers' load_state_dict (a snapshot): their moments back in the flat buffers."""
        for adam in self.adams.values():
            adam.bind()

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def _buffers(self, batch: int) -> tuple[passes.CriticPass, passes.MLPPass, passes.MLPPass, passes.ActorPass]:
        if self._work is None or self._work[0] != batch:
            self._work = (batch, passes.CriticPass(self.critic, batch), passes.MLPPass(self.actor.gate, batch),
                          passes.MLPPass(self.actor.logstd_net, batch), passes.ActorPass(self.actor))
        return self._work[1:]

    def update(self, batch: list[torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """One gradient step of the critics, the actor and alpha on ``batch`` (obs, act, rew,
        next_obs, not_done; each [B, width]), and the targets' Polyak step every
        target_update_every steps; the losses as tensors."""
        if self.kernels is not None:
            return self._update_fused(batch, step)
        obs, act, rew, next_obs, not_done = batch
        critic_pass, gate, logstd, actor_pass = self._buffers(len(obs))
        actor_grads = self.adams["actor"].grad_views
        alpha = self.log_alpha.exp()
        alpha_now = alpha.detach()
        with torch.no_grad():
            # Target actions come from the policy as it interacts: no Gumbel noise.
            next_a, next_logp, _ = self.actor.sample_from(next_obs, gate.forward(next_obs), logstd.forward(next_obs),
                                                          gumbel=False)
            tq = critic_pass.forward(self.critic_target, next_obs, next_a)
            target = rew + not_done * self.cfg.discount * (torch.minimum(tq[0], tq[1]) - alpha_now * next_logp[:, None])
            q = critic_pass.forward(self.critic, obs, act)
            critic_loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
            one = torch.ones(())  # d critic_loss / d each mse
            for m in range(len(q)):
                aten.mse_loss_backward.grad_input(one, q[m], target, MSE_REDUCTION, grad_input=critic_pass.grad_q[m])
            critic_pass.backward(critic_pass.grad_q, self._critic_grads)
        self.adams["critic"].step()

        # Algorithm 2: actor and alpha, with the Gumbel straight-through assignment. The
        # critics' weights take no gradient here: only the action's path through them.
        with torch.no_grad():
            a, logp, onehot = actor_pass.forward(obs, gate.forward(obs), logstd.forward(obs))
            q_pi = critic_pass.min_q(self.critic, obs, a)
            h_assig = actor_pass.entropy(onehot)
            actor_loss = (alpha_now * logp - q_pi).mean() - self.cfg.lambda_assig * h_assig
            grad_logits, grad_logstd = actor_pass.backward(alpha_now, self.cfg.lambda_assig, critic_pass, actor_grads)
            gate.backward(grad_logits, actor_grads)
            logstd.backward(grad_logstd, actor_grads)
        self.adams["actor"].step()
        alpha_loss = (alpha * (-logp.detach() - self.target_entropy)).mean()
        self.log_alpha.grad = None
        alpha_loss.backward()
        assert self.log_alpha.grad is not None
        with torch.no_grad():
            self.adams["alpha"].grads[0][:1].copy_(self.log_alpha.grad.reshape(1))
        self.adams["alpha"].step()

        if step % self.cfg.target_update_every == 0:
            with torch.no_grad():  # target <- (1 - tau) target + tau critic
                self._target_flat.mul_(1 - self.cfg.critic_tau)
                self._target_flat.add_(torch.mul(self._critic_flat, self.cfg.critic_tau, out=self._polyak))
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha": self.log_alpha.detach().exp(), "assignment_entropy": h_assig.detach()}

    def explore(self, obs: np.ndarray) -> np.ndarray:
        """The action to take at ``obs`` (float32 [obs_dim]) while training: sampled from the
        squashed normal around the first maximal logit's sub-policy (no Gumbel noise), one draw
        from torch's generator; float32 [act_dim]."""
        if self.kernels is None:
            with torch.inference_mode():
                a, _, _ = self.actor.sample(torch.from_numpy(obs)[None], gumbel=False)
            return a[0].numpy()
        if self._acting is None:
            arch = self.actor.arch
            self._acting = (torch.empty(1, arch.obs_dim), passes.MLPPass(self.actor.gate, 1),
                            passes.MLPPass(self.actor.logstd_net, 1),
                            kernels.ActorSample(1, arch.act_dim, arch.num_subpolicies, gumbel=False))
        x, gate, logstd, sample = self._acting
        with torch.no_grad():
            x[0] = torch.from_numpy(obs)
            self.kernels.actor_forward(sample, x, gate.forward(x), logstd.forward(x))
        return sample.action[0].numpy().copy()

    def _update_fused(self, batch: list[torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """``update`` with learn/kernels' C between the matmuls: the same steps, the same draws from
        torch's generator, in the same order."""
        obs, act, rew, next_obs, not_done = batch  # each kernel checks the layout of what it reads
        batch_size = len(obs)
        if self._fused is None or self._fused[0] != batch_size:
            self._fused = (batch_size, FusedBuffers(batch_size, self.actor, self.critic))
        f = self._fused[1]
        critic_pass, gate, logstd = f.critic, f.gate, f.logstd
        k = self.kernels
        assert k is not None
        adams = self.adams
        alpha = float(self.log_alpha.detach().exp())
        with torch.no_grad():
            # The actor's two networks at next_obs and obs in one pass (rows [next_obs; obs]): the
            # actor does not change before its own step.
            both = torch.cat([next_obs, obs], out=f.both_obs)
            logits, lso = gate.forward(both), logstd.forward(both)
            # Target actions come from the policy as it interacts: no Gumbel noise.
            k.actor_forward(f.next, next_obs, logits[:batch_size], lso[:batch_size])
            tq = critic_pass.forward(self.critic_target, next_obs, f.next.action)
            k.td_target(rew, not_done, tq, f.next.logp, alpha, self.cfg.discount, f.target)
            q = critic_pass.forward(self.critic, obs, act)
            k.critic_loss(q, f.target, critic_pass.grad_q, f.scalars)
            critic_pass.backward(critic_pass.grad_q, self._critic_grads)
            k.adam(adams["critic"])

            # Algorithm 2: actor and alpha, with the Gumbel straight-through assignment. The
            # critics' weights take no gradient here: only the action's path through them.
            lso = lso[batch_size:]
            k.actor_forward(f.now, obs, logits[batch_size:], lso)
            q_pi = critic_pass.forward(self.critic, obs, f.now.action)
            k.min_q(q_pi, f.now.logp, alpha, self.target_entropy, critic_pass.grad_q, adams["alpha"].grads[0],
                    f.scalars)
            grad_x = critic_pass.backward(critic_pass.grad_q, None)
            assert grad_x is not None
            k.actor_backward(f.now, obs, lso, grad_x[:, self.actor.arch.obs_dim:], alpha, self.cfg.lambda_assig,
                             adams["actor"].grad_views, f.g_logits, f.g_lso, f.scalars)
            gate.backward(f.g_logits, adams["actor"].grad_views, start=batch_size)
            logstd.backward(f.g_lso, adams["actor"].grad_views, start=batch_size)
            k.adam(adams["actor"])
            k.adam(adams["alpha"])
            if step % self.cfg.target_update_every == 0:
                k.polyak(self._target_flat, self._critic_flat, self.cfg.critic_tau)
            losses = f.scalars.clone()
        return {"critic_loss": losses[0], "actor_loss": losses[1], "alpha": self.log_alpha.detach().exp(),
                "assignment_entropy": losses[2]}


class FusedBuffers:
    """What SAC._update_fused keeps from one update to the next for batches of ``batch`` rows:
    the critics' passes, the actor's two networks' passes over 2 x batch rows (next_obs, then
    obs), the two actor samples (the target's, without Gumbel noise, and the update's), the TD
    target, the actor's gradients in the logits and the log-sigma output, and the losses."""

    def __init__(self, batch: int, actor: HCActor, critic: Critic) -> None:
        arch = actor.arch
        self.critic = passes.CriticPass(critic, batch)
        self.both_obs = torch.empty(2 * batch, arch.obs_dim)
        self.gate = passes.MLPPass(actor.gate, 2 * batch)
        self.logstd = passes.MLPPass(actor.logstd_net, 2 * batch)
        self.next = kernels.ActorSample(batch, arch.act_dim, arch.num_subpolicies, gumbel=False)
        self.now = kernels.ActorSample(batch, arch.act_dim, arch.num_subpolicies, gumbel=True)
        self.target = torch.empty(batch, 1)
        self.g_logits = torch.empty(batch, arch.num_subpolicies)
        self.g_lso = torch.empty(batch, arch.act_dim)
        self.scalars = torch.zeros(3)  # critic loss, actor loss, assignment entropy


def validate(cfg: TrainConfig) -> None:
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
    ruled = {"env", "kernels", *ints, *positive, *non_negative, *fractions, *widths}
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
    if cfg.kernels not in KERNELS:
        raise BadInput(f"--kernels is {cfg.kernels!r}, expected one of {', '.join(KERNELS)}")
    for name in widths:
        if any(isinstance(w, bool) or w < 1 for w in getattr(cfg, name)):  # empty: a linear network
            raise BadInput(f"{flag(name)} is {getattr(cfg, name)!r}: every hidden width must be >= 1")


class TensorBoardLog:
    """TensorBoard event files of a run (``train(tensorboard=DIR)``): per evaluation the returns,
    the last update's losses, alpha and assignment entropy as scalars, and the sub-policy usage
    histogram (bucket k = the evaluation steps sub-policy k acted). torch's SummaryWriter, made
    at the first row, so that a refused run leaves no folder; the tensorboard package is optional
    (pip install 'hcexport[tensorboard]')."""

    SCALARS = {"mean_return": "eval/mean_return", "std_return": "eval/std_return",
               "distinct_subpolicies": "eval/distinct_subpolicies", "critic_loss": "train/critic_loss",
               "actor_loss": "train/actor_loss", "alpha": "train/alpha",
               "assignment_entropy": "train/assignment_entropy"}

    def __init__(self, folder: Path) -> None:
        try:
            import tensorboard  # noqa: F401  # torch.utils.tensorboard needs it
        except ImportError:
            raise BadInput(f"--tensorboard {str(folder)!r} needs the tensorboard package: "
                           "pip install 'hcexport[tensorboard]'") from None
        if Path(folder).exists() and not Path(folder).is_dir():
            raise BadInput(f"--tensorboard {str(folder)!r} is not a folder")
        self.folder = Path(folder)
        self.writer: Any = None

    def row(self, row: dict[str, Any]) -> None:
        if self.writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(self.folder))
        step = row["step"]
        for key, tag in self.SCALARS.items():
            if row.get(key) is not None:
                self.writer.add_scalar(tag, float(row[key]), step)
        counts = np.asarray(row["subpolicy_usage"], np.int64)
        d = len(counts)
        self.writer.add_histogram_raw(
            "eval/subpolicy_usage", min=0.0, max=float(d - 1), num=int(counts.sum()),
            sum=float(np.arange(d) @ counts), sum_squares=float((np.arange(d) ** 2) @ counts),
            bucket_limits=[k + 0.5 for k in range(d)], bucket_counts=counts.tolist(), global_step=step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train(cfg: TrainConfig, out: Path, command: str = "",
          progress: Callable[[int, dict[str, Any] | None], None] | None = None,
          resume: bool = False, announce: Callable[[str], None] | None = None,
          tensorboard: Path | None = None) -> dict[str, Any]:
    """Train, evaluate every ``eval_every`` steps, and write ``out`` plus its logs beside it.

    Beside ``out`` (say model.pt): model.train.jsonl (one line per evaluation, with the
    sub-policy usage histogram), model.curve.png, model.command.txt, and model.snapshot.pt,
    the run's whole state, every ``snapshot_every`` steps (formats/snapshot). Every one of them
    is written whole and atomically (a temporary file renamed over the name: a symbolic link
    or hard link planted under a name is replaced, never written through; the log is
    rewritten at each evaluation), and ``out`` itself must not be a symbolic link. One run at
    a time writes an output: the run holds model.lock (formats/lock) from before its first
    write to its end, and a second run into the same output is refused (exit 2) naming the
    first one's pid. ``resume`` continues from the snapshot, with the result an uninterrupted
    run would have had, byte for byte (a snapshot of the last step gets its final evaluation
    and checkpoint); with a larger --steps than the run's it extends the run, finished or not (the
    run's last step is snapshotted too), to what a run begun with that --steps gives, but for the
    command the checkpoint records (docs/training.md); it refuses (exit 2, before any step) when
    there is none, when any field of it is corrupt, or when this command's flags differ from the
    run's (--steps: when it is smaller).
    ``progress(step, row)`` is called after every environment step, with the evaluation's log
    row when one was just made (else None); ``announce(line)`` gets one line per snapshot
    written or resumed from. The UI is the caller's. ``tensorboard``: a folder to write
    TensorBoard event files into as well (TensorBoardLog); not part of the run's identity.
    """
    validate(cfg)
    board = TensorBoardLog(Path(tensorboard)) if tensorboard is not None else None
    out = Path(out)
    if not out.parent.is_dir():
        raise BadInput(f"output folder {str(out.parent)!r} does not exist")
    if out.is_symlink():
        raise BadInput(f"output {str(out)!r} is a symbolic link; train writes a checkpoint of its own and never "
                       f"through a link (remove it or choose another -o)")
    if out.is_dir():
        raise BadInput(f"output {str(out)!r} is a folder; -o names the checkpoint file to write")
    clash = next((x for x in SIDE_SUFFIXES if out.name.endswith(x)), None)
    if clash:
        raise BadInput(f"output {str(out)!r} ends in {clash!r}, the name of a file train writes beside a "
                       f"checkpoint; choose another -o (model.pt)")
    with lock.hold(out):
        try:
            return _train(cfg, out, command, progress, resume, announce, board)
        finally:
            if board is not None:
                board.close()


def finetune(cfg: TrainConfig, out: Path, init_actor: dict[str, torch.Tensor], record: dict[str, Any],
             observed: np.ndarray, command: str = "",
             progress: Callable[[int, dict[str, Any] | None], None] | None = None) -> dict[str, Any]:
    """SAC from ``init_actor`` (an HCActor state dict of ``cfg``'s architecture) instead of a fresh
    actor: imitate's ``--finetune-steps``. Everything else is ``train``'s run (its side files
    included), but each checkpoint's ``training`` also holds ``record``'s keys, and its training
    ranges are those of ``observed`` and the replay buffer together. The caller holds ``out``'s
    lock (formats/lock) and has checked ``out``."""
    validate(cfg)
    return _train(cfg, Path(out), command, progress, False, None, None, init_actor=init_actor, record=record,
                  observed=observed)


def _train(cfg: TrainConfig, out: Path, command: str, progress: Callable[[int, dict[str, Any] | None], None] | None,
           resume: bool, announce: Callable[[str], None] | None, board: TensorBoardLog | None = None,
           init_actor: dict[str, torch.Tensor] | None = None, record: dict[str, Any] | None = None,
           observed: np.ndarray | None = None) -> dict[str, Any]:
    """train's run, as the only writer of ``out`` and its side files (``finetune``'s: from
    ``init_actor``, with ``record`` in the checkpoint and ``observed`` in its ranges)."""
    snap_path = snapshot.path_for(out)
    resumed = snapshot.read(snap_path) if resume else None
    if resumed is not None:
        _check_same_run(snap_path, resumed["config"], cfg)
        snapshot.check_run(snap_path, resumed)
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
    agent = SAC(cfg, arch, init_actor)
    replay = Replay(cfg.steps, arch.obs_dim, arch.act_dim)
    env = envs.load(cfg.env, seed=cfg.seed)
    keys = spec.observation_keys
    log_path = out.with_suffix(".train.jsonl")
    history: list[dict[str, Any]] = []
    updates, t_updates, t_learning = 0, 0.0, 0.0
    info: dict[str, Any] = {}
    first = 1
    extending = resumed is not None and resumed["config"]["steps"] < cfg.steps  # --resume with a larger --steps

    def write_log() -> None:
        atomic_write_bytes(log_path, "".join(json.dumps(row) + "\n" for row in history).encode())

    if resumed is not None:
        obs = learn_state.restore(snap_path, resumed, agent=agent, replay=replay, rng=rng, env=env)
        envs.resumed(env)
        first = resumed["step"] + 1
        old_steps = int(resumed["config"]["steps"])
        if extending and command:  # the command that set the run's new target; the first one stays in command.txt
            command = shareable_command(command)
            text = out.with_suffix(".command.txt")
            before = text.read_text() if text.is_file() else ""
            atomic_write_bytes(text, (before + command + "\n").encode())
        else:
            command = resumed["command"]  # the run's command: the checkpoints record how the run began
        # the rows up to the snapshot, but a final evaluation's: it is made again below (or, extending a
        # finished run, the evaluation a run begun with the larger --steps made at that step)
        history = [row for row in resumed["history"] if row["step"] < min(cfg.steps, old_steps)]
        updates = resumed["trainer"]["updates"]
        info = dict(resumed["trainer"]["info"])
        write_log()  # drop rows after the snapshot
        if announce:
            more = f", extending --steps {old_steps} to {cfg.steps}" if extending else ""
            announce(f"resumed {snap_path} at step {resumed['step']} ({replay.size} transitions in the replay "
                     f"buffer{more})")
    else:
        snap_path.unlink(missing_ok=True)  # a stale snapshot of an earlier run is never resumed into this one
        write_log()
        command = shareable_command(command) if command else command
        if command:
            atomic_write_bytes(out.with_suffix(".command.txt"), (command + "\n").encode())
        ts = env.reset()
        obs = envs.flatten(ts.observation, keys).astype(np.float32)
    t0 = time.perf_counter()

    def save(returns: list[float], seeds: list[int], step: int) -> None:
        training = {**(record or {}), "config": asdict(cfg), "seed": cfg.seed, "steps": step, "command": command}
        if replay.size:  # every observation trained on: each transition's, and the one after it
            seen = np.concatenate([replay.obs[:replay.size], replay.next_obs[:replay.size]]
                                  + ([] if observed is None else [observed.astype(np.float32)]))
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
        history.append(row)  # its keys are those formats/snapshot.ROW_KEYS and INFO_KEYS name
        write_log()
        if board is not None:
            board.row(row)
        save(returns, seeds, step)

    low, high = np.array(spec.action_low, np.float64), np.array(spec.action_high, np.float64)
    updates_here = learned_here = 0  # in this process: the rates are of this process's work
    if extending and first - 1 == old_steps and old_steps % cfg.eval_every == 0:
        # a finished run, extended: its last step had the final evaluation (final_eval_episodes); a run
        # begun with the larger --steps evaluated there with eval_episodes. No evaluation draws from a
        # generator or changes the trainer, so making that one now gives the larger run's log row.
        run_eval(old_steps, cfg.eval_episodes)
    for step in range(first, cfg.steps + 1):
        t_step = time.perf_counter()
        if step <= cfg.seed_steps:
            action = rng.uniform(-1.0, 1.0, arch.act_dim).astype(np.float32)
        else:
            action = agent.explore(obs)
        ts = env.step(scale_action(action.astype(np.float64), low, high))
        next_obs = envs.flatten(ts.observation, keys).astype(np.float32)
        # bootstrap through a time limit (not done), never through a termination (a Gymnasium
        # task's terminated; dm_control's episodes end by their time limit, but lqr's at its goal)
        replay.add(obs, action, float(ts.reward or 0.0), next_obs, done=envs.terminated(ts))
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
        if (step % cfg.snapshot_every == 0 and step < cfg.steps) or step == cfg.steps:
            # and after the final evaluation: a finished run can be extended (--resume, a larger --steps)
            data = learn_state.payload(config=asdict(cfg), command=command, step=step, agent=agent, replay=replay,
                                       rng=rng, env=env, obs=obs, updates=updates,
                                       info={k: float(v) for k, v in info.items()}, history=history)
            snapshot.write(snap_path, data)
            if announce:
                announce(f"step {step}: snapshot {snap_path.name}, {len(data) / 2**20:.1f} MiB "
                         f"({replay.size} transitions in the replay buffer)")
        if progress:
            progress(step, row)
    if first > cfg.steps:  # a snapshot of the last step: its final evaluation and checkpoint, as the run would
        run_eval(cfg.steps, cfg.final_eval_episodes)
    plot_curve(history, out.with_suffix(".curve.png"), cfg.env, cfg.subpolicies)
    return history[-1]


def _check_same_run(path: Path, saved: Any, cfg: TrainConfig) -> None:
    """--resume continues the run the snapshot is of: every flag must be the one it began with, but
    --steps, which may be larger (the run is extended; never smaller)."""
    now = asdict(cfg)
    if isinstance(saved, dict) and "kernels" not in saved:
        saved = {**saved, "kernels": "torch"}  # a snapshot from before --kernels: torch's kernels were all there was
    if not isinstance(saved, dict) or set(saved) != set(now):
        raise snapshot.fail(path, "was written by a trainer with other settings; start the run again without --resume")
    for name, value in now.items():
        if name == "steps" and isinstance(saved[name], int) and value != saved[name]:
            if value < saved[name]:
                raise snapshot.fail(path, f"is of a run with --steps {saved[name]}; this command has {value}: a run can be "
                                          "extended (a larger --steps), not shortened")
            continue
        if saved[name] != value:
            raise snapshot.fail(path, f"is of a run with --{name.replace('_', '-')} {snapshot.show(saved[name])}; "
                                      f"this command has {value!r} (resume with the run's own flags)")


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
    png = io.BytesIO()
    fig.savefig(png, dpi=120, format="png")
    plt.close(fig)
    atomic_write_bytes(path, png.getvalue())  # never through a link planted under the name
