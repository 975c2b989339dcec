"""Train the Stable-Baselines3 SAC teacher that examples/ ships for `hcexport imitate` (issue 30).

    .venv/bin/python scripts/train_sb3_teacher.py [--env InvertedPendulum-v5] [--steps 20000]
                                                  [--seed 0] -o examples/gym_inverted_pendulum_sac.zip

An SB3 SAC ``MlpPolicy`` with ``net_arch=[64, 64]`` (a zip of about 0.4 MB with its optimiser
state; hcexport reads only ``data``'s plain JSON and ``policy.pth``), trained on Gymnasium's own
environment (``gymnasium.make(ID)``, whose observation is hcexport's ``gym:ID`` vector), seeded
through SB3's ``seed=`` (torch, numpy, the environment and its action space), one thread, on the
CPU. It writes, beside the zip, ``NAME.train.json``: the SB3, Gymnasium, MuJoCo and torch
versions, the options, the wall time and the deterministic return on Gymnasium seeds 0-4 (SB3's
``predict(deterministic=True)``). SB3 is in the ``bench`` and ``dev`` extras; this script is
not part of the package.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="InvertedPendulum-v5", help="Gymnasium ID (hcexport names it gym:ID)")
    p.add_argument("--steps", type=int, default=20_000, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument("--net-arch", default="64,64", help="hidden widths of the actor and the critics")
    p.add_argument("-o", "--out", type=Path, required=True, help="the zip to write (model.save)")
    a = p.parse_args(argv)

    import gymnasium as gym
    import mujoco
    import numpy as np
    import stable_baselines3 as sb3
    import torch

    torch.set_num_threads(1)
    net_arch = [int(w) for w in a.net_arch.split(",")]
    env = gym.make(a.env)
    model = sb3.SAC("MlpPolicy", env, seed=a.seed, device="cpu", learning_starts=a.learning_starts,
                    policy_kwargs={"net_arch": net_arch}, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=a.steps)
    seconds = time.perf_counter() - t0
    model.save(a.out)

    returns = []
    ev = gym.make(a.env)
    for s in range(5):
        obs, _ = ev.reset(seed=s)
        total, done = 0.0, False
        while not done:
            act, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = ev.step(act)
            total += float(r)
            done = term or trunc
        returns.append(total)
    record = {"script": "scripts/train_sb3_teacher.py", "argv": sys.argv[1:] if argv is None else argv,
              "env": a.env, "steps": a.steps, "seed": a.seed, "learning_starts": a.learning_starts,
              "net_arch": net_arch, "algorithm": "SAC", "policy": "MlpPolicy",
              "versions": {"stable_baselines3": sb3.__version__, "gymnasium": gym.__version__,
                           "mujoco": mujoco.__version__, "torch": torch.__version__,
                           "numpy": np.__version__, "python": platform.python_version()},
              "train_seconds": round(seconds, 1), "gym_seeds": list(range(5)), "returns": returns,
              "zip_bytes": a.out.stat().st_size}
    side = a.out.with_name(a.out.name.removesuffix(".zip") + ".train.json")
    side.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
