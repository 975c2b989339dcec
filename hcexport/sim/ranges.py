"""Training ranges measured from episodes, for a policy whose checkpoint did not record them.

    measure(policy, N, seed) -> FeatureRanges(source="episodes:N", seed=seed)

Episodes seed .. seed + N - 1 are run in the policy's task: the first ceil(N / 2) with the
deterministic policy, the others with Gaussian noise of standard deviation NOISE times the
half-range added to every action (then clipped to [low, high]), so the ranges also cover the
states a perturbed controller reaches. The noise comes from numpy's PCG64 seeded with
``seed``, so measuring again with the same N and seed gives the same ranges, bit for bit, on
the same dm_control and MuJoCo: hcexport verify does exactly that to check them.
"""

from __future__ import annotations

import numpy as np

from hcexport.backends import NumpyPolicy
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sensors import FeatureRanges
from hcexport.sim import envs
from hcexport.sim.rollout import rollout, single

NOISE = 0.3
"""Standard deviation of the action noise in the noisy episodes, as a share of the half-range."""
MAX_EPISODES = 10_000


def measure(policy: PiecewiseLinearPolicy, episodes: int, seed: int = 0) -> FeatureRanges:
    """The ranges of every observation of ``episodes`` rollouts of ``policy`` in its task."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"--ranges-from-episodes is {episodes!r}, expected an integer in 1 .. {MAX_EPISODES}")
    envs.check_seeds(seed, episodes)
    envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
    deterministic = single(NumpyPolicy(policy))
    low, high = policy.action_low.astype(np.float64), policy.action_high.astype(np.float64)
    sigma = NOISE * (high - low) / 2.0
    rng = np.random.default_rng(seed)

    def noisy(x: np.ndarray) -> tuple[np.ndarray, int]:
        a, k = deterministic(x)
        return np.clip(a + rng.normal(0.0, sigma), low, high), k

    observations = []
    for e in range(episodes):
        act = deterministic if e < (episodes + 1) // 2 else noisy
        observations.append(rollout(policy.env, seed + e, act, policy.observation_keys).obs)
    return FeatureRanges.measure(np.concatenate(observations), f"episodes:{episodes}", seed=seed)
