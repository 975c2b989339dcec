"""How long `hcexport verify` takes, next to the bare dm_control rollouts of the same episodes.

    .venv/bin/python benchmarks/bench_verify.py [--env cartpole_swingup] [--episodes 10] [--repeats 5]
                                                [--workers N] [--serial]

Verify checks a ready artifact (compiled before the clock starts): it regenerates every file
and compares bytes, builds the C, runs the self-test in a subprocess, computes the reachability
witnesses, then, per task seed, one open-loop episode driven by torch (every backend acting on
the same observations, batched) and one closed-loop episode per exported backend (in worker
processes, one per core unless --workers says otherwise), and last the probe observations. The
bare figure replays the same number of episodes through dm_control with a constant action,
each in a freshly loaded environment, so the ratio shows what the checking costs on top of the
physics. The verify runs and the bare runs are interleaved (verify, bare, verify, bare, ...) and
the medians, ranges and the ratio of medians are printed; ``--serial`` also times verify with
one worker in the same rounds. CPU seconds are the process's and its children's (workers,
compilers), from os.times.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def bare_rollouts(env_name: str, episodes: int, keys: tuple[str, ...]) -> float:
    from hcexport.sim import envs

    t0 = time.perf_counter()
    for seed in range(episodes):
        env = envs.load(env_name, seed=seed)
        ts = env.reset()
        action = np.zeros(env.action_spec().shape)
        while not ts.last():
            envs.flatten(ts.observation, keys).astype(np.float32)
            ts = env.step(action)
    return time.perf_counter() - t0


def cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def spread(ts: list[float]) -> str:
    return f"median {statistics.median(ts):.2f} s (min {min(ts):.2f}, max {max(ts):.2f})"


def main() -> None:
    from hcexport.commands.compile import compile_file
    from hcexport.commands.verify import run as verify
    from hcexport.commands.verify.run import VerifyOptions, default_model, run
    from hcexport.formats import checkpoint

    parallel = hasattr(verify, "workers")  # False in a checkout from before the worker processes

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cartpole_swingup")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--repeats", type=int, default=5, help="rounds of (verify, bare); medians are reported")
    p.add_argument("--workers", type=int, default=None, help="verify's worker processes (default: one per core)")
    p.add_argument("--serial", action="store_true", help="also time verify with one worker in each round")
    args = p.parse_args()

    model = default_model(args.env)
    keys = checkpoint.load(model).task.observation_keys
    backends = ("torch", "onnx", "c")
    kinds = {"verify": args.workers, **({"verify serial": 1} if args.serial else {})}
    times: dict[str, list[float]] = {k: [] for k in [*kinds, "bare"]}
    cpus: dict[str, list[float]] = {k: [] for k in kinds}
    reports: dict[str, list[dict]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        compile_file(model, Path(tmp) / "art")  # a ready artifact, as in the README's main job
        opts = VerifyOptions(env=args.env, episodes=args.episodes, backends=backends, artifact=Path(tmp) / "art")
        n = verify.workers(VerifyOptions(env=args.env, workers=args.workers)) if parallel else 1
        print(f"verify workers: {n} (cores available: {len(os.sched_getaffinity(0))}); "
              f"load average before: {os.getloadavg()[0]:.2f}")
        for _ in range(args.repeats):
            for kind, n in kinds.items():
                c0, t0 = cpu(), time.perf_counter()
                o = VerifyOptions(**{**opts.__dict__, "workers": n}) if parallel else opts
                reports[kind].append(run(o).report)
                times[kind].append(time.perf_counter() - t0)
                cpus[kind].append(cpu() - c0)
            times["bare"].append(bare_rollouts(args.env, args.episodes, keys))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    for kind in kinds:
        report = reports[kind][0]
        for r in reports[kind]:
            if not r["passed"]:
                print(f"{kind}: a run FAILED: {verify.failure_summary(r)}")
        print(f"{kind} {args.env}: {args.episodes} episodes, {report['steps']} steps, backends "
              f"{','.join(backends)}, open and closed loop: {spread(times[kind])}; CPU {spread(cpus[kind])}")
    t_bare = statistics.median(times["bare"])
    print(f"bare dm_control rollouts of the same {args.episodes} episodes (a fresh environment each): "
          f"{spread(times['bare'])}; verify steps {3 * args.episodes} episodes (torch's open loop, one closed "
          f"loop per exported backend): {3 * t_bare:.2f} s of bare physics")
    for kind in kinds:
        per_round = [v / b for v, b in zip(times[kind], times["bare"])]
        print(f"ratio {kind} / bare rollouts: {statistics.median(times[kind]) / t_bare:.2f}x (ratio of medians; "
              f"per round {min(per_round):.2f}-{max(per_round):.2f})")
        i = sorted(range(len(times[kind])), key=times[kind].__getitem__)[len(times[kind]) // 2]
        stages = reports[kind][i]["seconds"]
        print(f"  stages of the median {kind} run (s): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
              + f"; the rest (loading the checkpoint, torch's actor) {times[kind][i] - sum(stages.values()):.2f}")


if __name__ == "__main__":
    main()
