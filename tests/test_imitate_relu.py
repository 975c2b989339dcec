"""imitate learns a teacher that is not an HC (issue 30): a fixed linear-plus-ReLU policy written
here, imitated on a short run, matched by the student on held-out states to a stated tolerance;
and a planted fault (the labels of a shuffled state batch, so each state is fitted to another
state's action) that the same check catches by behaviour.

The teacher, on cartpole_swingup's 5 features: a = tanh(v . relu(W x + c) + d), two ReLU units,
so its pre-tanh action is piecewise linear with at most 4 regions; an HC4 can represent it exactly
when its gate learns the partition. Held-out states: the teacher's own episodes on task seeds
0-2 (DAgger's data seeds are 10000 and up), 150 steps each.
"""

from __future__ import annotations

import numpy as np
import pytest

import hcexport
from hcexport import reference
from hcexport.formats import checkpoint
from hcexport.learn import imitate as learn_imitate
from hcexport.sim import envs
from hcexport.sim.rollout import rollout

ENV = "cartpole_swingup"
STEPS = 150
W = np.array([[0.0, 0.3, -1.2, 0.4, 0.6], [-0.5, 0.0, 0.8, -0.3, 0.2]])
C = np.array([0.1, -0.2])
V = np.array([0.8, -1.2])
D = -0.1
MEAN_TOL = 0.05
"""The student's mean |a_student - a_teacher| on the held-out states (actions in [-1, 1]).
Measured (2026-12-24, 2-core AMD EPYC VM, shared): 0.0099 as built (100 % of the states within
0.1); 0.378 with the planted fault (12 % within 0.1)."""
SHARE_TOL = 0.9
"""... and the share of held-out states where they differ by less than 0.1."""


def teacher(x: np.ndarray) -> np.ndarray:
    return np.tanh(V @ np.maximum(W @ np.asarray(x, np.float64) + C, 0.0) + D)[None]


def held_out_states() -> np.ndarray:
    keys = envs.spec(ENV).observation_keys
    eps = [rollout(ENV, s, lambda x: (teacher(x), -1), keys, STEPS) for s in range(3)]
    return np.concatenate([e.obs for e in eps]).astype(np.float32)


def imitated_error(tmp_path) -> tuple[float, float]:
    out = tmp_path / "relu_student.pt"
    hcexport.imitate(teacher, env=ENV, subpolicies=4, out=out, iterations=4, episodes=3, epochs=300,
                     eval_episodes=1, max_steps=STEPS, seed=0)
    pol = checkpoint.to_policy(checkpoint.load(out))
    x = held_out_states()
    a_s, _ = reference.act(pol, x)
    a_t = np.stack([teacher(xi) for xi in x])
    d = np.abs(a_s - a_t).max(axis=1)
    return float(d.mean()), float((d < 0.1).mean())


def test_a_relu_teacher_is_matched_on_held_out_states(tmp_path):
    mean, share = imitated_error(tmp_path)
    assert mean < MEAN_TOL and share > SHARE_TOL, (mean, share)


def test_labels_from_the_wrong_states_are_caught(tmp_path, monkeypatch):
    """The planted fault: every iteration's labels are the teacher's actions at a shuffled copy of
    its states. The same check as above must fail."""
    right = learn_imitate.labels

    def shuffled(t, obs):
        perm = np.random.default_rng(0).permutation(len(obs))
        if len(obs) > 1 and np.array_equal(perm, np.arange(len(obs))):
            pytest.fail("the plant changed nothing")
        return right(t, obs[perm])

    monkeypatch.setattr(learn_imitate, "labels", shuffled)
    mean, share = imitated_error(tmp_path)
    assert not (mean < MEAN_TOL and share > SHARE_TOL), (mean, share)
