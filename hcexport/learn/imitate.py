"""An HC actor imitating a trained policy, by DAgger (Ross et al. 2011; VIPER's loop, with the
HyperCombinator as the student).

    iteration 0:  the TEACHER drives E episodes on fresh data seeds (DATA_SEED + i E + e)
    iteration i:  the STUDENT of iteration i-1 drives them (deterministic: the first maximal
                  logit, model.deployed_action, as every backend deploys it)
    every one:    the teacher labels every visited state with its deterministic action; the
                  states and labels join the data set (aggregation); the student is fitted
                  for ``epochs`` passes over the whole data set, warm-started from the last
                  iterate (Adam, minibatches)
    at the end:   student and teacher on the held-out evaluation seeds (0 .. N-1 by default,
                  disjoint from the data seeds), and their agreement on the student's states

What is fitted. The student's action is tanh(theta_k x + b) in the scaled action space [-1, 1]
(the task's action is low + (s + 1) / 2 (high - low)). It is fitted in pre-tanh space: the
target is the teacher's own pre-tanh value where it has one (an HC or SB3 SAC/TD3 teacher), else
atanh(clip(s, -1 + EPS, 1 - EPS)); both clipped to |u| <= atanh(1 - EPS) = 3.8, since beyond
that tanh is 1 to within EPS and an unbounded target (a bang-bang teacher's 40) would dominate
the squared error for no change in action. The loss is the mean squared error between the
student's pre-activation theta_k x + b and that target, a least-squares problem in theta_k for
a fixed assignment. The assignment is drawn as in training: a hard straight-through
Gumbel-softmax at the architecture's temperature (model.gumbel_straight_through), so the forward
pass uses one sub-policy and the gate learns through the soft sample. The log-sigma network
keeps its initial weights: the deployed policy never reads it.

The figures of each iteration (the checkpoint's ``training.imitation.iterations``): the states
in the data set, the fit's final mean loss, the mean |s_student - s_teacher| and the share of
states where every element differs by less than ``tolerance`` (both on the states that
iteration visited, before its fit: the on-policy error DAgger corrects), and the driver's
mean return. Everything is seeded (torch, the minibatch order, the task seeds): the same
command writes the same checkpoint.
"""

from __future__ import annotations

import math
import os
import shlex
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hcexport.errors import BadInput
from hcexport.formats import checkpoint, lock
from hcexport.formats.teachers import Teacher
from hcexport.learn.config import TrainConfig
from hcexport.learn.train import SIDE_SUFFIXES, finetune
from hcexport.learn.train import validate as validate_train
from hcexport.model import Architecture, HCActor, deployed_action, first_argmax_onehot, gumbel_straight_through
from hcexport.provenance import shareable_command
from hcexport.sensors import FeatureRanges
from hcexport.sim import envs
from hcexport.sim.rollout import Episode, rollout

DATA_SEED = 10_000
"""First task seed of the DAgger rollouts (the evaluation seeds start at 0)."""
EPS = 1e-3
"""Targets are clipped to |u| <= atanh(1 - EPS)."""
U_MAX = math.atanh(1.0 - EPS)


@dataclass(frozen=True)
class ImitateConfig:
    env: str
    """Task the teacher and the student act in."""
    subpolicies: int = 8
    """d_G: the student's linear sub-policies."""
    iterations: int = 6
    """DAgger iterations (the first on the teacher's own states)."""
    episodes: int = 2
    """Episodes per iteration, on fresh task seeds from 10000."""
    epochs: int = 100
    """Passes over the aggregated data set after each iteration."""
    seed: int = 0
    """torch's seed (initial weights, Gumbel draws, minibatch order)."""
    gate_hidden: tuple[int, ...] = (64, 64)
    logstd_hidden: tuple[int, ...] = (256, 256)
    temperature: float = 1.0
    """The Gumbel-softmax temperature (the architecture's)."""
    lr: float = 3e-3
    batch_size: int = 256
    tolerance: float = 0.1
    """Two actions agree when every scaled element differs by less than this."""
    eval_seed: int = 0
    eval_episodes: int = 10
    max_steps: int | None = None
    """Truncate every episode (tests and quick looks)."""
    threads: int = 1
    finetune_steps: int = 0
    """After imitation, this many steps of hcexport's SAC (learn/train) from the imitated actor; 0: none."""


FINETUNE_SEED_STEPS = 1000
"""Fine-tuning's first min(N, this) steps act uniformly at random to fill the replay buffer
(train's --seed-steps, 5000 there): the critics start from nothing, the actor from the student."""


@dataclass
class ImitateResult:
    config: ImitateConfig
    teacher: Teacher
    history: list[dict[str, Any]]
    student_returns: list[float]
    teacher_returns: list[float]
    eval_seeds: list[int]
    action_error: float
    agreement: float
    usage: list[int]
    seconds: float
    output: Path
    extra: dict[str, Any] = field(default_factory=dict)

    def report(self) -> dict[str, Any]:
        return {"output": str(self.output), "env": self.config.env, "subpolicies": self.config.subpolicies,
                "teacher": teacher_record(self.teacher), "iterations": self.history,
                "eval_seeds": self.eval_seeds, "student_returns": self.student_returns,
                "teacher_returns": self.teacher_returns,
                "student_mean_return": float(np.mean(self.student_returns)),
                "teacher_mean_return": float(np.mean(self.teacher_returns)),
                "action_error": self.action_error, "agreement": self.agreement,
                "tolerance": self.config.tolerance, "usage": self.usage,
                "distinct_subpolicies": int(sum(1 for c in self.usage if c)), "seconds": round(self.seconds, 1),
                **({"finetune": self.extra["finetune"]} if "finetune" in self.extra else {})}


def teacher_record(t: Teacher) -> dict[str, Any]:
    """The teacher as the checkpoint and the report record it: its file as provenance shares a
    path (relative to the working folder, else its name alone; never a private folder)."""
    source = t.source
    if os.path.isabs(source):
        source = shlex.split(shareable_command(shlex.quote(source)))[0]
    return {"kind": t.kind, "source": source, "sha256": t.sha256, "info": dict(t.info)}


def validate(cfg: ImitateConfig) -> envs.TaskSpec:
    envs.resolve(cfg.env)
    ints = {"subpolicies": (1, checkpoint.MAX_SUBPOLICIES), "iterations": (1, 1000), "episodes": (1, 10_000),
            "epochs": (0, 100_000), "seed": (0, 2**63 - 1), "batch_size": (1, 1 << 20), "eval_seed": (0, envs.MAX_SEED),
            "eval_episodes": (1, 10_000), "threads": (1, 256),
            "finetune_steps": (0, 100_000_000)}
    for name, (lo, hi) in ints.items():
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise BadInput(f"--{name.replace('_', '-')} is {v!r}, expected an integer {lo} .. {hi}")
    if cfg.max_steps is not None and (isinstance(cfg.max_steps, bool) or not isinstance(cfg.max_steps, int)
                                      or cfg.max_steps < 1):
        raise BadInput(f"--max-steps is {cfg.max_steps!r}, expected an integer >= 1")
    for name in ("temperature", "lr", "tolerance"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise BadInput(f"--{name} is {v!r}, expected a finite number > 0")
    for name in ("gate_hidden", "logstd_hidden"):
        widths = getattr(cfg, name)
        if any(isinstance(w, bool) or not isinstance(w, int) or not 1 <= w <= checkpoint.MAX_WIDTH for w in widths):
            raise BadInput(f"--{name.replace('_', '-')} is {list(widths)!r}: every hidden width must be 1 .. "
                           f"{checkpoint.MAX_WIDTH}")
    envs.check_seeds(cfg.eval_seed, cfg.eval_episodes, "--eval-seed")
    if cfg.finetune_steps:  # train's own rules (its --seed range), before any episode is run
        validate_train(finetune_config(cfg))
    return envs.spec(cfg.env)


def targets(scaled: np.ndarray, pre: np.ndarray | None) -> np.ndarray:
    """The pre-tanh targets: the teacher's own where it has them, else atanh of its scaled
    action, clipped to |u| <= U_MAX (see the module's docstring)."""
    if pre is None:
        pre = np.arctanh(np.clip(scaled, -1.0 + EPS, 1.0 - EPS))
    return np.clip(pre, -U_MAX, U_MAX).astype(np.float32)


class Student:
    """The HC actor, acting as deployed: one observation, first argmax, model.deployed_action."""

    def __init__(self, actor: HCActor, low: np.ndarray, high: np.ndarray) -> None:
        self.actor = actor
        self.low = torch.tensor(low, dtype=torch.float32)
        self.high = torch.tensor(high, dtype=torch.float32)

    def act(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        with torch.inference_mode():
            t = torch.from_numpy(np.ascontiguousarray(x, np.float32))[None]
            onehot = first_argmax_onehot(self.actor.logits(t))
            a = deployed_action(self.actor.pre_activation(t, onehot), self.low, self.high)
        return a[0].numpy().astype(np.float64), int(onehot.argmax(-1))

    def scaled(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """tanh(theta_k x + b) at a batch of states, and k."""
        with torch.inference_mode():
            t = torch.from_numpy(np.ascontiguousarray(obs, np.float32))
            onehot = first_argmax_onehot(self.actor.logits(t))
            s = torch.tanh(self.actor.pre_activation(t, onehot))
        return s.numpy().astype(np.float64), onehot.argmax(-1).numpy()


def labels(teacher: Teacher, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The teacher's deterministic action at each visited state, row for row: the scaled action
    and its pre-tanh value where the teacher has one (tests/test_imitate_relu.py plants labels
    taken from the wrong states here and sees the student miss the teacher)."""
    return teacher.label(obs)


def _teacher_act(teacher: Teacher, low: np.ndarray, high: np.ndarray) -> Callable[[np.ndarray], tuple[np.ndarray, int]]:
    def act(x: np.ndarray) -> tuple[np.ndarray, int]:
        s, _ = teacher.label(x[None])
        return low + (s[0] + 1.0) / 2.0 * (high - low), -1
    return act


def fit(actor: HCActor, opt: torch.optim.Optimizer, x: torch.Tensor, u: torch.Tensor, epochs: int, batch: int,
        gen: torch.Generator) -> float:
    """``epochs`` passes of minibatch Adam on mean((theta_k x + b - u)^2), k drawn by the hard
    straight-through Gumbel-softmax; the last epoch's mean loss."""
    actor.train()
    last = float("nan")
    for _ in range(epochs):
        order = torch.randperm(len(x), generator=gen)
        total, seen = 0.0, 0
        for start in range(0, len(x), batch):
            idx = order[start:start + batch]
            xb, ub = x[idx], u[idx]
            onehot = gumbel_straight_through(actor.logits(xb), actor.arch.temperature)
            loss = torch.mean((actor.pre_activation(xb, onehot) - ub) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
        last = total / max(seen, 1)
    actor.eval()
    return last


def compare(student: Student, teacher: Teacher, obs: np.ndarray, tol: float) -> tuple[float, float]:
    """Mean |s_student - s_teacher| over every element, and the share of states where all agree within tol."""
    s_t, _ = teacher.label(obs)
    s_s, _ = student.scaled(obs)
    d = np.abs(s_s - s_t)
    return float(d.mean()), float((d.max(axis=1) < tol).mean())


def check_output(out: Path, force: bool, finetune: bool = False) -> None:
    if not out.parent.is_dir():
        raise BadInput(f"output folder {str(out.parent)!r} does not exist")
    if out.is_symlink():
        raise BadInput(f"output {str(out)!r} is a symbolic link; imitate never writes through a link")
    if out.is_dir():
        raise BadInput(f"output {str(out)!r} is a folder; -o names the checkpoint file to write")
    if out.exists() and not force:
        raise BadInput(f"output {str(out)!r} exists; pass --force to replace it")
    clash = next((x for x in SIDE_SUFFIXES if out.name.endswith(x)), None)
    if finetune and clash:
        raise BadInput(f"output {str(out)!r} ends in {clash!r}, the name of a file fine-tuning writes beside "
                       f"the checkpoint; choose another -o (model.pt)")


def imitate(teacher: Teacher, cfg: ImitateConfig, out: str | Path, command: str = "", force: bool = False,
            progress: Callable[[dict[str, Any]], None] | None = None) -> ImitateResult:
    """DAgger (the module's docstring); writes the student's checkpoint to ``out`` (atomically,
    holding out's lock) and returns the figures."""
    spec = validate(cfg)
    out = Path(out)
    if (teacher.obs_dim, teacher.act_dim) != (spec.obs_dim, spec.act_dim):
        raise BadInput(f"teacher {teacher.source!r} reads {teacher.obs_dim} features and gives {teacher.act_dim} actions; "
                       f"task {cfg.env} has {spec.obs_dim} and {spec.act_dim}")
    check_output(out, force, bool(cfg.finetune_steps))
    with lock.hold(out):
        return _imitate(teacher, cfg, spec, out, command, progress)


def finetune_config(cfg: ImitateConfig) -> TrainConfig:
    """The SAC run of ``--finetune-steps``: train's defaults, the student's architecture and seed,
    one evaluation and one snapshot at the end (on cfg.eval_episodes task seeds from 0)."""
    n = cfg.finetune_steps
    return TrainConfig(env=cfg.env, subpolicies=cfg.subpolicies, steps=n, seed=cfg.seed,
                       gate_hidden=list(cfg.gate_hidden), logstd_hidden=list(cfg.logstd_hidden),
                       temperature=float(cfg.temperature), seed_steps=min(n, FINETUNE_SEED_STEPS), eval_every=n,
                       final_eval_episodes=cfg.eval_episodes, snapshot_every=n, threads=cfg.threads)


def _imitate(teacher: Teacher, cfg: ImitateConfig, spec: envs.TaskSpec, out: Path, command: str,
             progress: Callable[[dict[str, Any]], None] | None) -> ImitateResult:
    t0 = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    arch = Architecture(obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=cfg.subpolicies,
                        gate_hidden=tuple(cfg.gate_hidden), logstd_hidden=tuple(cfg.logstd_hidden),
                        temperature=float(cfg.temperature))
    actor = HCActor(arch)
    actor.eval()
    trained = [p for name, p in actor.named_parameters() if not name.startswith("logstd_net.")]
    opt = torch.optim.Adam(trained, lr=cfg.lr)
    low, high = np.asarray(spec.action_low, np.float64), np.asarray(spec.action_high, np.float64)
    student = Student(actor, low, high)
    keys = spec.observation_keys
    xs: list[np.ndarray] = []
    us: list[np.ndarray] = []
    history: list[dict[str, Any]] = []
    for it in range(cfg.iterations):
        seeds = [DATA_SEED + it * cfg.episodes + e for e in range(cfg.episodes)]
        act = _teacher_act(teacher, low, high) if it == 0 else student.act
        episodes: list[Episode] = [rollout(cfg.env, s, act, keys, cfg.max_steps) for s in seeds]
        obs = np.concatenate([e.obs for e in episodes])
        s_t, pre_t = labels(teacher, obs)
        err, agree = compare(student, teacher, obs, cfg.tolerance)
        xs.append(obs)
        us.append(targets(s_t, pre_t))
        x = torch.from_numpy(np.concatenate(xs))
        u = torch.from_numpy(np.concatenate(us))
        loss = fit(actor, opt, x, u, cfg.epochs, cfg.batch_size, gen)
        row = {"iteration": it, "driver": "teacher" if it == 0 else "student", "seeds": seeds,
               "visited": int(len(obs)), "states": int(len(x)), "loss": loss,
               "action_error": err, "agreement": agree,
               "driver_return": float(np.mean([e.ret for e in episodes])),
               "elapsed_s": round(time.perf_counter() - t0, 1)}
        history.append(row)
        if progress:
            progress(row)

    eval_seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    s_eps = [rollout(cfg.env, s, student.act, keys, cfg.max_steps) for s in eval_seeds]
    t_eps = [rollout(cfg.env, s, _teacher_act(teacher, low, high), keys, cfg.max_steps) for s in eval_seeds]
    s_obs = np.concatenate([e.obs for e in s_eps])
    err, agree = compare(student, teacher, s_obs, cfg.tolerance)
    usage = np.bincount(np.concatenate([e.k for e in s_eps]), minlength=cfg.subpolicies).tolist()
    result = ImitateResult(cfg, teacher, history, [e.ret for e in s_eps], [e.ret for e in t_eps], eval_seeds,
                           err, agree, usage, time.perf_counter() - t0, out)
    record = {"teacher": teacher_record(teacher), "config": {k: list(v) if isinstance(v, tuple) else v
                                                             for k, v in asdict(cfg).items()},
              "target": "pre-tanh", "data_seed": DATA_SEED, "iterations": history,
              "eval": {k: v for k, v in result.report().items() if k not in ("iterations", "teacher", "output")}}
    seen = np.concatenate(xs + [s_obs]).astype(np.float64)
    training = {"imitation": record, "seed": cfg.seed, "command": command,
                checkpoint.RANGES_KEY: FeatureRanges.measure(seen, "replay").to_dict()}
    evaluation = {"returns": [float(r) for r in result.student_returns], "seeds": eval_seeds,
                  "teacher_returns": [float(r) for r in result.teacher_returns]}
    if not cfg.finetune_steps:
        checkpoint.save(out, actor.state_dict(), arch, spec, training, evaluation)
        return result
    # SAC from the imitated actor (train's run, its side files beside out); the checkpoint's training
    # holds the imitation's record beside train's config, its evaluation train's final one
    t1 = time.perf_counter()
    tcfg = finetune_config(cfg)
    record["finetune"] = {"steps": cfg.finetune_steps, "init": "the imitated actor",
                          "seed_steps": tcfg.seed_steps, "returns_before": evaluation["returns"],
                          "seeds_before": eval_seeds}
    init = {k: v.detach().clone() for k, v in actor.state_dict().items()}
    last = finetune(tcfg, out, init, {"imitation": record}, seen, command)
    result.extra["finetune"] = {"steps": cfg.finetune_steps, "returns": last["returns"], "seeds": last["seeds"],
                                "seconds": round(time.perf_counter() - t1, 1)}
    result.seconds = time.perf_counter() - t0
    return result
