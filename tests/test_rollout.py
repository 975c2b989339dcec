"""sim.rollout.rollouts: several episodes of one task seed in one loaded environment are, bit for
bit, the episodes of freshly loaded ones (what lets verify load each task model once per seed)."""

import numpy as np
import pytest

from hcexport.sim import envs
from hcexport.sim.rollout import rollout, rollouts


def _policy(act_dim: int, gain: float):
    """A deterministic feedback policy: the action depends on the observation, so any difference
    in the state shows up in the actions too."""
    def act(x):
        a = np.tanh(gain * np.resize(x.astype(np.float64), act_dim))
        return a, int(x[0] > 0)
    return act


def _same(a, b):
    for f in ("obs", "k", "actions", "rewards"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), f


# cartpole and walker are bundled; fish, finger and reacher write the model (target positions)
# in their resets; point_mass randomises its joints.
@pytest.mark.parametrize("task", ["cartpole_swingup", "walker_walk", "fish_swim", "finger_turn_easy",
                                  "reacher_easy", "point_mass_easy"])
def test_rollouts_are_the_episodes_of_fresh_environments(task):
    s = envs.spec(task)
    acts = [_policy(s.act_dim, g) for g in (0.3, -0.7, 1.1)]
    got = rollouts(task, 5, acts, s.observation_keys, max_steps=40)
    for act, ep in zip(acts, got):
        _same(ep, rollout(task, 5, act, s.observation_keys, max_steps=40))
    assert not np.array_equal(got[0].actions, got[1].actions)  # the policies did differ


def test_without_the_seed_again_the_second_episode_differs(monkeypatch):
    """Planted: the reuse without seeding the task's random state again starts the second
    episode elsewhere, which the comparison above would catch."""
    s = envs.spec("cartpole_swingup")
    act = _policy(s.act_dim, 0.3)
    env = envs.load("cartpole_swingup", seed=5)
    monkeypatch.setattr(envs, "load", lambda name, seed=None: env)

    class Unseeded(np.random.RandomState):
        def seed(self, seed=None):  # the fault: seeding again does nothing
            pass

    monkeypatch.setattr(env.task, "_random", Unseeded(5))
    first, second = rollouts("cartpole_swingup", 5, [act, act], s.observation_keys, max_steps=5)
    assert first.obs.tobytes() != second.obs.tobytes()
