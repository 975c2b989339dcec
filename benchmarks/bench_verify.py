"""How long `hcexport verify` takes, next to the bare dm_control rollouts of the same episodes.

    .venv/bin/python benchmarks/bench_verify.py [--env cartpole_swingup] [--episodes 10]

Verify checks a ready artifact (compiled before the clock starts): it regenerates every file
and compares bytes, builds the C, runs the self-test in a subprocess, then, per episode, one
open-loop episode driven by torch (every backend acting on the same observations, batched) and
one closed-loop episode per exported backend, and last the probe observations. The bare
figure replays the same number of episodes through dm_control with a constant action, so the
ratio shows what the checking itself costs on top of the physics.
"""

from __future__ import annotations

import argparse
import sys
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


def main() -> None:
    from hcexport.commands.verify.run import VerifyOptions, default_model, run
    from hcexport.formats import checkpoint

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cartpole_swingup")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3, help="verify runs; the median is reported")
    args = p.parse_args()
    import tempfile

    from hcexport.commands.compile import compile_file

    model = default_model(args.env)
    keys = checkpoint.load(model).task.observation_keys
    backends = ("torch", "onnx", "c")
    times, reports = [], []
    with tempfile.TemporaryDirectory() as tmp:
        compile_file(model, Path(tmp) / "art")  # a ready artifact, as in the README's main job
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            reports.append(run(VerifyOptions(env=args.env, episodes=args.episodes, backends=backends,
                                             artifact=Path(tmp) / "art")).report)
            times.append(time.perf_counter() - t0)
    i = sorted(range(len(times)), key=times.__getitem__)[len(times) // 2]
    t_verify, report = times[i], reports[i]
    print(f"verify runs: {', '.join(f'{t:.1f}' for t in times)} s; the median is shown")
    episodes_run = args.episodes * (1 + len(backends) - 1)  # open loop (torch) + one closed loop per export
    t_bare = bare_rollouts(args.env, args.episodes, keys)
    print(f"verify {args.env}: {args.episodes} episodes, {report['steps']} steps, backends {','.join(backends)}, "
          f"open and closed loop: {t_verify:.1f} s (passed: {report['passed']})")
    print(f"bare dm_control rollouts of the same {args.episodes} episodes: {t_bare:.1f} s "
          f"({episodes_run} episodes are stepped by verify: {episodes_run * t_bare / args.episodes:.1f} s of physics)")
    print(f"ratio verify / bare rollouts: {t_verify / t_bare:.1f}x")
    stages = report["seconds"]
    print("stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
          + f"; the rest (loading the checkpoint, torch) {t_verify - sum(stages.values()):.2f}")


if __name__ == "__main__":
    main()
