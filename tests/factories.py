"""Seeded test data: randomly initialised checkpoints of any shape, and observations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hcexport.formats import checkpoint
from hcexport.model import Architecture, HCActor
from hcexport.policy import TaskContract
from hcexport.sim import envs


def random_checkpoint(
    path: Path,
    obs_dim: int = 5,
    act_dim: int = 1,
    num_subpolicies: int = 8,
    gate_hidden: tuple[int, ...] = (64, 64),
    seed: int = 0,
    env: str = "cartpole_swingup",
    feature_names: list[str] | None = None,
    action_names: list[str] | None = None,
    scale: float = 1.0,
) -> Path:
    """Write a checkpoint of a randomly initialised HC actor (orthogonal init, random biases).

    Biases are drawn non-zero and coefficients scaled by ``scale`` so that every part of the
    policy (gate biases, the folded map bias, the shared bias) matters to the output.
    """
    torch.manual_seed(seed)
    arch = Architecture(obs_dim=obs_dim, act_dim=act_dim, num_subpolicies=num_subpolicies,
                        gate_hidden=tuple(gate_hidden), logstd_hidden=(16,))
    actor = HCActor(arch)
    with torch.no_grad():
        for m in actor.modules():
            if isinstance(m, torch.nn.Linear):
                m.bias.normal_(0.0, 0.3)
        actor.coef_map.weight.mul_(scale)
        actor.bias.normal_(0.0, 0.3)
    spec = envs.spec(env)
    matches = (spec.obs_dim, spec.act_dim) == (obs_dim, act_dim)
    task = TaskContract(
        env=env,
        # the task's own contract when the dimensions fit it, so verify can run it
        observation_keys=spec.observation_keys if matches else ("observations",),
        feature_names=tuple(feature_names or (spec.feature_names if matches else
                                              [f"observations[{i}]" for i in range(obs_dim)])),
        action_names=tuple(action_names or (spec.action_names if matches else
                                            [f"action[{i}]" for i in range(act_dim)])),
        action_low=tuple([-1.0] * act_dim),
        action_high=tuple([1.0] * act_dim),
    )
    checkpoint.save(Path(path), actor.state_dict(), arch, task, {"config": {}, "seed": seed, "steps": 0},
                    {"returns": [], "seeds": []})
    return Path(path)


def random_observations(obs_dim: int, n: int, seed: int = 0, scale: float = 2.0) -> np.ndarray:
    """float32 observations, normal with the given scale."""
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, obs_dim)) * scale).astype(np.float32)


def boundary_observations(policy, n: int, seed: int = 0, scale: float = 2.0, iterations: int = 40) -> np.ndarray:
    """Observations on the boundaries between sub-policies, found by bisection.

    Pairs of random observations with different float64 choices are bisected along the segment
    between them, 40 times, keeping the end that still chooses the first one's sub-policy. The
    points end up within ~1e-12 of a boundary: near-exact ties, where float32 backends may
    legitimately choose differently. These stress the flip-within-bound accounting.
    """
    from hcexport.analysis.probes import bisect
    from hcexport.reference import gate_forward

    if policy.num_subpolicies < 2:
        return np.zeros((0, policy.obs_dim), np.float32)
    x = random_observations(policy.obs_dim, 8 * n, seed=seed, scale=scale).astype(np.float64)
    k = gate_forward(policy, x).reference_k
    a, b = x[: 4 * n], x[4 * n:]
    keep = k[: 4 * n] != k[4 * n:]
    return bisect(policy, a[keep][:n], b[keep][:n], iterations)


def with_task(policy, **fields):
    """``policy`` with some fields of its task contract replaced (names, keys, bounds)."""
    import dataclasses

    return dataclasses.replace(policy, task=dataclasses.replace(policy.task, **fields))
