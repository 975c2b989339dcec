"""dm_control tasks by name, the observation contract, and feature and action names.

A task is named ``domain_task`` (``cartpole_swingup``, ``ball_in_cup_catch``). Its observation
vector is the concatenation of the task's observation arrays, in the order of the keys of
``observation_spec()``, each flattened (a scalar is one element). That order is the contract
between training and deployment: it is recorded in every checkpoint, manifest and C header.
"""

from __future__ import annotations

import difflib
import functools
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import TaskContract

# dm_control needs a GL backend choice before import; tests and verify need none.
os.environ.setdefault("MUJOCO_GL", "disable")

from dm_control import suite  # noqa: E402  (must follow the MUJOCO_GL default)

# Tasks of suite.ALL_TASKS with an observation array of more than one dimension
# (measured: manipulator's and stacker's arm_pos is [8, 2]); they are not offered.
_NOT_FLAT = {"manipulator", "stacker"}

TASKS: dict[str, tuple[str, str]] = {
    f"{domain}_{task}": (domain, task)
    for domain, task in suite.ALL_TASKS
    if domain not in _NOT_FLAT
}

# Tasks whose reset uploads a heightfield through a GL context (measured: only this one).
NEEDS_GL = {"quadruped_escape"}


@dataclass(frozen=True, eq=False)
class TaskSpec(TaskContract):
    """What dm_control says of a task: its contract (hcexport.policy.TaskContract: keys, names,
    bounds), and the size of each observation array."""

    observation_sizes: tuple[int, ...] = ()

    @property
    def name(self) -> str:
        return self.env


def resolve(name: str) -> tuple[str, str]:
    """``cartpole_swingup`` -> ("cartpole", "swingup"), or a one-line error with suggestions."""
    if name in TASKS:
        return TASKS[name]
    close = difflib.get_close_matches(name, list(TASKS), n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; known tasks: {', '.join(sorted(TASKS)[:8])}, ..."
    raise BadInput(f"unknown task {name!r}{hint}")


def load(name: str, seed: int | None = None) -> Any:
    """A dm_control environment for task ``name`` with task seed ``seed``."""
    domain, task = resolve(name)
    if name in NEEDS_GL and os.environ.get("MUJOCO_GL") == "disable":
        raise BadInput(f"task {name!r} builds its terrain through an OpenGL context, and MUJOCO_GL is 'disable';"
                       " run with MUJOCO_GL=egl")
    return suite.load(domain, task, task_kwargs={"random": seed})


def flatten(observation: dict[str, Any], keys: tuple[str, ...] | None = None) -> np.ndarray:
    """The observation vector: every array of ``observation``, in key order, flattened."""
    keys = tuple(observation) if keys is None else keys
    return np.concatenate([np.asarray(observation[k], dtype=np.float64).ravel() for k in keys])


def _readable_names(domain: str, physics: Any, key: str, size: int) -> list[str] | None:
    """Readable names for the observation arrays of the tasks shipped in examples/.

    Each list follows the task's own code in dm_control.suite (checked in tests/test_envs.py):
      cartpole:  position = (cart x, cos pole angle, sin pole angle); velocity = qvel
      walker:    orientations = xx, xz of every body's frame but the world; height; velocity = qvel
      cheetah:   position = qpos[1:] (root x excluded); velocity = qvel
    """
    model = physics.model
    joints = [model.id2name(i, "joint") for i in range(model.njnt)]
    if domain == "cartpole":
        if key == "position" and size == 3:
            return ["cart_position", "pole_angle_cos", "pole_angle_sin"]
        if key == "velocity" and size == 2:
            return ["cart_velocity", "pole_angular_velocity"]
    if domain == "walker":
        if key == "orientations":
            bodies = [model.id2name(i, "body") for i in range(1, model.nbody)]
            names = [f"{b}_{axis}" for b in bodies for axis in ("xx", "xz")]
            return names if len(names) == size else None
        if key == "height" and size == 1:
            return ["torso_height"]
        if key == "velocity" and len(joints) == size:
            return [f"{j}_velocity" for j in joints]
    if domain == "cheetah":
        if key == "position" and len(joints) - 1 == size:
            return [f"{j}_position" for j in joints[1:]]
        if key == "velocity" and len(joints) == size:
            return [f"{j}_velocity" for j in joints]
    return None


@functools.cache
def spec(name: str) -> TaskSpec:
    """Sizes and names for task ``name``, read from dm_control itself (no reset, so no GL)."""
    domain, task = resolve(name)
    env = suite.load(domain, task, task_kwargs={"random": 0})
    obs_spec = env.observation_spec()
    keys = tuple(obs_spec)
    sizes = tuple(int(np.prod(obs_spec[k].shape)) for k in keys)
    features: list[str] = []
    for key, size in zip(keys, sizes):
        readable = _readable_names(domain, env.physics, key, size)
        features += readable if readable else [f"{key}[{i}]" for i in range(size)]
    physics = env.physics
    actions = tuple(physics.model.id2name(i, "actuator") or f"action[{i}]" for i in range(physics.model.nu))
    action_spec = env.action_spec()
    low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(float)
    high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(float)
    return TaskSpec(env=name, observation_keys=keys, feature_names=tuple(features), action_names=actions,
                    action_low=low, action_high=high, observation_sizes=sizes)


def check_contract(env: str, obs_dim: int, act_dim: int, observation_keys: tuple[str, ...] | list[str],
                   what: str = "policy") -> TaskSpec:
    """The task must give the observations a policy reads and take the actions it gives: the
    same sizes and the same observation keys, in order. Returns the task's spec."""
    s = spec(env)
    if (obs_dim, act_dim) != (s.obs_dim, s.act_dim) or tuple(observation_keys) != s.observation_keys:
        raise BadInput(f"{what} reads {obs_dim} features from keys {list(observation_keys)[:8]} and gives "
                       f"{act_dim} actions; task {env} has {s.obs_dim} features from keys "
                       f"{list(s.observation_keys)} and {s.act_dim} actions")
    return s


MAX_SEED = 2**32 - 1
"""dm_control seeds numpy's RandomState, which takes 0 .. 2**32 - 1; episode e uses seed + e."""


def check_seeds(seed: object, episodes: object, flag: str = "--seed") -> None:
    """Task seeds seed .. seed + episodes - 1 must all be valid dm_control seeds."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise BadInput(f"--episodes is {episodes!r}, expected an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 or seed + episodes - 1 > MAX_SEED:
        raise BadInput(f"{flag} is {seed!r}; the task seeds ({flag} to {flag} + --episodes - 1) must lie in "
                       f"0 .. {MAX_SEED}")
