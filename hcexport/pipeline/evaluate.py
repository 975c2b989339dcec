"""A checkpoint's deterministic returns in its task (or another task with the same observation and
action contract): ``hcexport evaluate``, and each sweep cell's figure. A distilled checkpoint
("gate": "tree") is evaluated through its tree gate."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hcexport.backends import NumpyPolicy
from hcexport.formats import checkpoint
from hcexport.learn.train import evaluate
from hcexport.sim import envs
from hcexport.sim.envs import check_seeds
from hcexport.sim.rollout import rollout, single


def checkpoint_returns(model: str | Path, env: str | None = None, episodes: int = 10, seed: int = 0) -> dict[str, Any]:
    """{"env", "returns", "mean", "std", "seeds", "usage"} over task seeds seed .. seed + episodes - 1."""
    check_seeds(seed, episodes)
    ckpt = checkpoint.load(model)
    env = env or ckpt.task.env
    envs.check_contract(env, ckpt.arch.obs_dim, ckpt.arch.act_dim, ckpt.task.observation_keys,
                        what=f"checkpoint {model}")
    seeds = list(range(seed, seed + episodes))
    if ckpt.tree is not None:  # a distilled checkpoint acts through its tree gate (numpy reference)
        policy = checkpoint.to_policy(ckpt)
        eps = [rollout(env, s, single(NumpyPolicy(policy)), policy.observation_keys) for s in seeds]
        returns = [e.ret for e in eps]
        k = np.concatenate([e.k for e in eps])
        counts = np.bincount(k[k >= 0], minlength=policy.num_subpolicies)
    else:
        returns, counts = evaluate(checkpoint.build_actor(ckpt), env, seeds, ckpt.task.observation_keys)
    return {"env": env, "returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns)),
            "seeds": seeds, "usage": counts.tolist()}
