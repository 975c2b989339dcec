"""hcexport's SAC trainer against Stable-Baselines3 SAC at the same sizes (issue 14, part 1).

    .venv/bin/pip install -e '.[bench]'          # stable-baselines3 and gymnasium, benchmark only
    .venv/bin/python benchmarks/bench_train.py [--reps 5] [--learn-steps 1500] [--old [NAME=]PATH ...]
    .venv/bin/python benchmarks/bench_train.py --interleaved [--rounds 20] [--chunk 25] [--old [NAME=]PATH ...]

Both train on dm_control cartpole_swingup (the real task; for SB3 through a small gymnasium
wrapper written here) with critics [256, 256], batch 256, one gradient update per environment
step, torch threads 1, on the CPU, after --seed-steps uniform random steps. hcexport's actor is
its HC8 actor (gate [64, 64], log-sigma [256, 256]); SB3's is its default MLP actor [256, 256].

Each measurement is a fresh process; the trainers alternate within every repetition (hcexport,
SB3, then SB3, hcexport, ...), so that load from other processes on the machine falls on both.
Reported, per trainer, the median and min/max over repetitions of

* updates/s: gradient updates per second spent in the update itself (sampling the batch
  included), for SB3 the time inside ``SAC.train``;
* steps/s: environment steps per second of the whole loop after learning starts (acting, the
  task's step, storing, the update), evaluations excluded;
* updates per CPU second: the same updates over the CPU time of the thread that ran them
  (time.thread_time; torch threads 1, so the update runs in that thread), which time spent
  waiting for a core does not inflate. On a machine that others load, this is the figure that
  compares the trainers' own cost; updates/s is what a user of an idle machine sees.

``--old [NAME=]PATH`` (repeatable) adds a trainer: hcexport's trainer as it is in another checkout
(PATH/hcexport, say a ``git worktree`` of an earlier commit), measured the same way and in the
same rotation; its steps/s only where that checkout logs it.

``--torch-kernels`` (with --interleaved) adds this checkout's trainer with ``--kernels torch``:
the same update with torch's kernels between the matmuls instead of learn/kernels' C.

``--interleaved`` times the updates alone instead, every trainer in one process, taking turns
every --chunk updates (SB3's ``train`` called once per update, as its learn() calls it here):
on a machine whose load changes from minute to minute, a fresh process per measurement
leaves each trainer a different machine, and minutes-long repetitions give ranges that
overlap whatever the trainers do; chunks a second or two long, alternated, give each round a
paired ratio. Figures: updates/s and updates per CPU second per trainer (median and min/max
over rounds), and the ratios, of the medians and per round.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SIZES = {"critic_hidden": [256, 256], "batch_size": 256, "threads": 1}


def run_hcexport(seed_steps: int, learn_steps: int) -> dict:
    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig

    cpu = {"s": 0.0, "updates": 0}
    real_update, real_sample = train_module.SAC.update, train_module.Replay.sample

    def update(self, batch, step):
        t = time.thread_time()
        info = real_update(self, batch, step)
        cpu["s"] += time.thread_time() - t
        cpu["updates"] += 1
        return info

    def sample(self, rng, n):  # drawing the batch is part of the update, as in SB3's train
        t = time.thread_time()
        batch = real_sample(self, rng, n)
        cpu["s"] += time.thread_time() - t
        return batch

    train_module.SAC.update, train_module.Replay.sample = update, sample
    steps = seed_steps + learn_steps
    cfg = TrainConfig(env="cartpole_swingup", steps=steps, seed=0, seed_steps=seed_steps, eval_every=steps + 1,
                      eval_episodes=1, final_eval_episodes=1, **SIZES)
    if hasattr(cfg, "snapshot_every"):
        cfg.snapshot_every = steps + 1
    with tempfile.TemporaryDirectory() as d:
        row = train_module.train(cfg, Path(d) / "m.pt")
    assert cpu["updates"] == learn_steps, cpu
    return {"updates_per_s": row["updates_per_s"], "steps_per_s": row.get("steps_per_s"),
            "updates_per_cpu_s": round(learn_steps / cpu["s"], 1)}


def dm_control_env():  # noqa: ANN201 (a gymnasium.Env, imported here only)
    """dm_control cartpole_swingup as a gymnasium env, for SB3."""
    import gymnasium as gym
    import numpy as np

    from hcexport.sim import envs

    spec = envs.spec("cartpole_swingup")

    class DmControl(gym.Env):
        """dm_control cartpole_swingup as a gymnasium env: flat float32 observation, actions in
        [-1, 1] scaled to the task's bounds, truncated (never terminated) at the time limit."""

        def __init__(self) -> None:
            self.env = envs.load("cartpole_swingup", seed=0)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32)
            self.low, self.high = np.array(spec.action_low), np.array(spec.action_high)

        def _obs(self, ts) -> np.ndarray:
            return envs.flatten(ts.observation, spec.observation_keys).astype(np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self._obs(self.env.reset()), {}

        def step(self, action):
            a = self.low + (np.asarray(action, np.float64) + 1.0) / 2.0 * (self.high - self.low)
            ts = self.env.step(a)
            return self._obs(ts), float(ts.reward or 0.0), False, ts.last(), {}

    return DmControl()


def sb3_model(steps: int, learning_starts: int):  # noqa: ANN201 (an SB3 SAC)
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", dm_control_env(), learning_starts=learning_starts, batch_size=SIZES["batch_size"],
               train_freq=1, gradient_steps=1, buffer_size=steps, device="cpu", seed=0, verbose=0,
               policy_kwargs={"net_arch": {"pi": [256, 256], "qf": SIZES["critic_hidden"]}})


def run_sb3(seed_steps: int, learn_steps: int) -> dict:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(SIZES["threads"])
    steps = seed_steps + learn_steps
    model = sb3_model(steps, seed_steps)
    spent = {"train": 0.0, "cpu": 0.0, "updates": 0}
    real_train = model.train

    def timed_train(gradient_steps: int, batch_size: int = 64) -> None:
        t, c = time.perf_counter(), time.thread_time()
        real_train(gradient_steps=gradient_steps, batch_size=batch_size)
        spent["train"] += time.perf_counter() - t
        spent["cpu"] += time.thread_time() - c
        spent["updates"] += gradient_steps

    model.train = timed_train  # type: ignore[method-assign]

    class Clock(BaseCallback):
        start: float | None = None

        def _on_step(self) -> bool:
            if self.num_timesteps == seed_steps:
                self.start = time.perf_counter()
            return True

    clock = Clock()
    model.learn(total_timesteps=steps, callback=clock)
    end = time.perf_counter()
    assert clock.start is not None and spent["updates"] == learn_steps, spent
    return {"updates_per_s": round(spent["updates"] / spent["train"], 1),
            "steps_per_s": round(learn_steps / (end - clock.start), 1),
            "updates_per_cpu_s": round(spent["updates"] / spent["cpu"], 1)}


def load_trainer(checkout: Path):  # noqa: ANN201 (a module)
    """Another checkout's hcexport/learn/train.py as a module of its own, run against this
    checkout's other modules (its model, formats, sim): for --interleaved only."""
    import types

    path = checkout / "hcexport" / "learn" / "train.py"
    module = types.ModuleType(f"train_{abs(hash(str(path)))}")
    module.__file__ = str(path)
    exec(compile(path.read_text(), str(path), "exec"), module.__dict__)
    return module


def interleaved(args: argparse.Namespace, olds: dict[str, Path]) -> None:
    """--interleaved: the updates alone, every trainer in this one process, each running
    --chunk updates in turn for --rounds rounds (the order reversed every other round), from
    replay buffers of the same --seed-steps random transitions of the real task (SB3's: its
    own random steps). Load that changes over minutes falls on every trainer alike, and each
    round gives a paired ratio."""
    import numpy as np
    import torch

    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig
    from hcexport.model import Architecture
    from hcexport.policy import scale_action
    from hcexport.sim import envs

    torch.set_num_threads(SIZES["threads"])
    cfg = TrainConfig(env="cartpole_swingup", seed=0, **SIZES)  # type: ignore[arg-type]
    spec = envs.spec(cfg.env)
    arch = Architecture(obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=cfg.subpolicies,
                        gate_hidden=tuple(cfg.gate_hidden), logstd_hidden=tuple(cfg.logstd_hidden),
                        temperature=cfg.temperature)
    rng = np.random.default_rng(0)
    env = envs.load(cfg.env, seed=0)
    keys, low, high = spec.observation_keys, np.array(spec.action_low), np.array(spec.action_high)
    transitions = []
    obs = envs.flatten(env.reset().observation, keys).astype(np.float32)
    for _ in range(args.seed_steps):
        a = rng.uniform(-1.0, 1.0, arch.act_dim).astype(np.float32)
        ts = env.step(scale_action(a.astype(np.float64), low, high))
        nxt = envs.flatten(ts.observation, keys).astype(np.float32)
        transitions.append((obs, a, float(ts.reward or 0.0), nxt, False))
        obs = nxt if not ts.last() else envs.flatten(env.reset().observation, keys).astype(np.float32)

    def hcexport_runner(module, config=cfg):  # noqa: ANN001, ANN202
        torch.manual_seed(0)
        agent = module.SAC(config, arch)
        replay = module.Replay(len(transitions), arch.obs_dim, arch.act_dim)
        for t in transitions:
            replay.add(*t)
        draw = np.random.default_rng(1)
        count = [0]

        def run(n: int) -> None:
            for _ in range(n):
                count[0] += 1
                agent.update(replay.sample(draw, cfg.batch_size), count[0])
        return run

    runners = {"hcexport": hcexport_runner(train_module)}
    model = sb3_model(args.seed_steps + 10, args.seed_steps)
    model.learn(total_timesteps=args.seed_steps)  # its random steps; no update yet

    def sb3_run(n: int) -> None:  # as its learn() calls it with train_freq=1, gradient_steps=1
        for _ in range(n):
            model.train(gradient_steps=1, batch_size=SIZES["batch_size"])
    runners["sb3"] = sb3_run
    if args.torch_kernels:
        runners["torch-kernels"] = hcexport_runner(train_module, dataclasses.replace(cfg, kernels="torch"))
    for name, path in olds.items():
        runners[name] = hcexport_runner(load_trainer(path))
    for run in runners.values():  # warm up: allocations, first-call costs
        run(args.chunk)
    wall: dict[str, list[float]] = {k: [] for k in runners}
    cpu: dict[str, list[float]] = {k: [] for k in runners}
    for r in range(args.rounds):
        for name in (list(runners) if r % 2 == 0 else list(runners)[::-1]):
            t, c = time.perf_counter(), time.thread_time()
            runners[name](args.chunk)
            wall[name].append(args.chunk / (time.perf_counter() - t))
            cpu[name].append(args.chunk / (time.thread_time() - c))
    print(f"cartpole_swingup, critics [256, 256], batch 256, torch threads 1; updates only, in one process: "
          f"{args.rounds} rounds of {args.chunk} updates per trainer, interleaved, after {args.seed_steps} random steps")
    for name, path in olds.items():
        print(f"{name}: the trainer in {path}")

    def cell(v: list[float]) -> str:
        return f"{statistics.median(v):.1f} [{min(v):.1f}, {max(v):.1f}]"

    print(f"{'trainer':14s} {'updates/s median [min, max]':>30s} {'updates per CPU s median [min, max]':>38s}")
    for name in runners:
        print(f"{name:14s} {cell(wall[name]):>30s} {cell(cpu[name]):>38s}")
    print()
    for other in [k for k in runners if k != "hcexport"]:
        for label, d in (("updates/s", wall), ("updates per CPU s", cpu)):
            paired = [a / b for a, b in zip(d["hcexport"], d[other])]
            ratio = statistics.median(d["hcexport"]) / statistics.median(d[other])
            print(f"hcexport / {other} {label}: medians' ratio {ratio:.2f}x, per round {statistics.median(paired):.2f}x "
                  f"[{min(paired):.2f}, {max(paired):.2f}]" + (" (target >= 1.5x)" if other == "sb3" else ""))


def measure(which: str, args: argparse.Namespace, olds: dict[str, Path]) -> dict:
    checkout = olds.get(which, REPO)
    env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONPATH": str(checkout)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", "sb3" if which == "sb3" else "hcexport",
           "--seed-steps", str(args.seed_steps), "--learn-steps", str(args.learn_steps)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=checkout)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--seed-steps", type=int, default=1000)
    p.add_argument("--learn-steps", type=int, default=1500)
    p.add_argument("--old", action="append", default=[], metavar="[NAME=]PATH",
                   help="another checkout whose hcexport trainer to measure too (repeatable)")
    p.add_argument("--interleaved", action="store_true",
                   help="time the updates alone, all trainers in one process, in alternating chunks")
    p.add_argument("--rounds", type=int, default=20, help="--interleaved: rounds")
    p.add_argument("--chunk", type=int, default=25, help="--interleaved: updates per trainer per round")
    p.add_argument("--torch-kernels", action="store_true",
                   help="--interleaved: also this checkout's trainer with --kernels torch (torch's kernels alone)")
    p.add_argument("--one", choices=["hcexport", "sb3"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        fn = run_hcexport if args.one == "hcexport" else run_sb3
        print(json.dumps(fn(args.seed_steps, args.learn_steps)))
        return
    olds: dict[str, Path] = {}
    for item in args.old:
        name, _, path = item.rpartition("=")
        name = name or ("old" if not olds else f"old{len(olds) + 1}")
        if name in ("hcexport", "sb3", *olds) or not (Path(path) / "hcexport").is_dir():
            p.error(f"--old {item!r}: expected [NAME=]PATH of a checkout holding hcexport/, with a new NAME")
        olds[name] = Path(path).resolve()
    if args.interleaved:
        interleaved(args, olds)
        return
    order = ["hcexport", "sb3", *olds]
    results: dict[str, list[dict]] = {k: [] for k in order}
    for rep in range(args.reps):
        for which in (order if rep % 2 == 0 else order[::-1]):
            r = measure(which, args, olds)
            results[which].append(r)
            print(f"rep {rep}: {which:8s} {r}", flush=True)
    print(f"\ncartpole_swingup, critics [256, 256], batch 256, 1 update/step, torch threads 1; {args.seed_steps} "
          f"random steps, then {args.learn_steps} learning steps; {args.reps} repetitions, interleaved")
    for name, path in olds.items():
        print(f"{name}: the trainer in {path}")
    keys = {"updates_per_s": "updates/s", "steps_per_s": "steps/s", "updates_per_cpu_s": "updates per CPU s"}
    print(f"{'trainer':10s} " + " ".join(f"{label + ' median [min, max]':>34s}" for label in keys.values()))
    med: dict[str, dict[str, float]] = {k: {} for k in keys}
    for which, rs in results.items():
        cells = []
        for key in keys:
            v = [r[key] for r in rs if r.get(key) is not None]
            cells.append(f"{statistics.median(v):.1f} [{min(v):.1f}, {max(v):.1f}]" if v else "-")
            if v:
                med[key][which] = statistics.median(v)
        print(f"{which:10s} " + " ".join(f"{c:>34s}" for c in cells))
    print()
    for key in ("updates_per_s", "updates_per_cpu_s"):
        m = med[key]
        print(f"hcexport / SB3 {keys[key]} (medians): {m['hcexport'] / m['sb3']:.2f}x (target >= 1.5x)")
        for name in olds:
            print(f"hcexport / {name} {keys[key]} (medians): {m['hcexport'] / m[name]:.2f}x")


if __name__ == "__main__":
    main()
