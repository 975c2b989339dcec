"""`hcexport evaluate`: deterministic returns of a checkpoint in its task (or another task with
the same observation and action contract)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hcexport.formats import checkpoint
from hcexport.learn.train import evaluate
from hcexport.sim import envs
from hcexport.sim.envs import check_seeds


def run(model: str | Path, env: str | None = None, episodes: int = 10, seed: int = 0) -> dict[str, Any]:
    """{"env", "returns", "mean", "std", "seeds", "usage"} over task seeds seed .. seed + episodes - 1."""
    check_seeds(seed, episodes)
    ckpt = checkpoint.load(model)
    env = env or ckpt.task.env
    envs.check_contract(env, ckpt.arch.obs_dim, ckpt.arch.act_dim, ckpt.task.observation_keys,
                        what=f"checkpoint {model}")
    seeds = list(range(seed, seed + episodes))
    returns, counts = evaluate(checkpoint.build_actor(ckpt), env, seeds, ckpt.task.observation_keys)
    return {"env": env, "returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns)),
            "seeds": seeds, "usage": counts.tolist()}
