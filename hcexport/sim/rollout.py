"""One rollout: a deterministic episode of a task (dm_control's, or Gymnasium's through
sim/gymtasks) driven by any backend. An episode ends at the task's time limit or, for a
Gymnasium task, when it terminates (``terminated``: the pendulum fell): then it is shorter.

    rollout(task, seed, single(policy), keys)  ->  Episode(obs, k, actions, rewards)
    rollouts(task, seed, [act_a, act_b], keys) ->  [Episode, Episode]   (one model loaded)

``single`` adapts a batched backend (hcexport.backends.Policy) to one observation at a time.
A non-finite action is replaced by 0 before it reaches the physics (and is still recorded, so
the caller sees it).

``rollouts`` runs several episodes from the same task seed in one loaded environment: loading
compiles the task's MJCF model, which for cartpole takes longer than stepping a 1000-step
episode. Before each episode the task's random state is seeded again and the environment
reset (mj_resetData: every state variable back to the model's defaults), so each episode is
bit for bit the one ``rollout`` gives in a freshly loaded environment
(tests/test_rollout.py checks this on several tasks).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hcexport.sim import envs

Act = Callable[[np.ndarray], tuple[np.ndarray, int]]


@dataclass
class Episode:
    obs: np.ndarray
    """float32 [T, obs_dim]: what the policy saw."""
    k: np.ndarray
    """int64 [T]: the sub-policy (or negative error code) it chose."""
    actions: np.ndarray
    """float64 [T, act_dim]: what it did."""
    rewards: np.ndarray
    """float64 [T]"""

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())


class _Batched(Protocol):
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def single(policy: _Batched) -> Act:
    """One float32 observation in, (action, k) out, through a batched backend."""
    def act(x: np.ndarray) -> tuple[np.ndarray, int]:
        a, k = policy.act(x[None])
        return a[0], int(k[0])
    return act


def rollout(env_name: str, seed: int, act: Act, keys: tuple[str, ...], max_steps: int | None = None) -> Episode:
    """One episode driven by ``act`` (one float32 observation in, action and k out)."""
    return _episode(envs.load(env_name, seed=seed), act, keys, max_steps)


def rollouts(env_name: str, seed: int, acts: Sequence[Act], keys: tuple[str, ...],
             max_steps: int | None = None) -> list[Episode]:
    """One episode per ``act``, each from task seed ``seed``: the episodes ``rollout`` gives,
    stepped in one loaded environment."""
    if not acts:
        return []
    env = envs.load(env_name, seed=seed)
    out = []
    for i, act in enumerate(acts):
        if i:
            envs.reseed(env, seed)  # back to what envs.load(seed=seed) starts from
        out.append(_episode(env, act, keys, max_steps))
    return out


def _episode(env: Any, act: Act, keys: tuple[str, ...], max_steps: int | None) -> Episode:
    ts = env.reset()
    obs: list[np.ndarray] = []
    ks: list[int] = []
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    while not ts.last() and (max_steps is None or len(obs) < max_steps):
        x = envs.flatten(ts.observation, keys).astype(np.float32)
        a, k = act(x)
        obs.append(x)
        ks.append(k)
        actions.append(a)
        a64 = np.asarray(a, np.float64)
        ts = env.step(np.where(np.isfinite(a64), a64, 0.0))
        rewards.append(float(ts.reward or 0.0))
    return Episode(np.array(obs, np.float32), np.array(ks, np.int64), np.array(actions, np.float64),
                   np.array(rewards))
