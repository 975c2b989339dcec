"""Gymnasium MuJoCo tasks, behind the interface of a dm_control environment.

A Gymnasium task is named ``gym:ID`` (``gym:InvertedPendulum-v5``). ``GymTask`` wraps the
environment's ``unwrapped`` MujocoEnv (none of Gymnasium's wrappers: the time limit, the order
enforcing and the passive checker are this class's own) so that everything that runs a dm_control
task runs it unchanged: ``reset()`` and ``step(action)`` give dm_env TimeSteps whose one
observation array is ``"observation"``; ``physics`` is a dm_control Physics over the environment's
own MjData (the same memory: setting a state there is setting it in the environment); ``task``
has ``random`` (a numpy RandomState) and ``get_observation(physics)`` (the environment's own
``_get_obs``); ``control_timestep()`` is frame_skip times the model's timestep.

Episodes end as Gymnasium ends them: ``terminated`` is a dm_env termination (discount 0: the
trainer does not bootstrap through it), the task's ``max_episode_steps`` a truncation (discount
1). Seeds: the first episode after ``GymTask(name, seed)`` (or ``reseed``) is Gymnasium's
``reset(seed=seed)``, bit for bit; each later reset is ``reset(seed=s)`` with s drawn from
``task.random`` = RandomState(seed), so a training run's episodes, and a snapshot of them (the
RandomState, the physics state and the step count: hcexport.learn.state), are reproducible.

Gymnasium is imported here only, when a ``gym:`` task is used (``pip install hcexport[gym]``).
"""

from __future__ import annotations

import collections
import importlib.util
import math
import os
from typing import Any

import numpy as np

from hcexport.errors import BadInput

PREFIX = "gym:"
IDS = ("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5",
       "Swimmer-v5", "Reacher-v5")
"""The Gymnasium MuJoCo tasks offered (flat Box observations and actions)."""
TASKS: dict[str, tuple[str, str]] = {f"{PREFIX}{i}": ("gym", i) for i in IDS}
"""gym:ID -> ("gym", ID), as envs.TASKS maps dm_control's names to (domain, task)."""
KEY = "observation"
"""The one observation array's key."""
SEED_DRAW = 2 ** 31
"""Later resets draw their Gymnasium seed from task.random in 0 .. SEED_DRAW - 1."""


def available() -> bool:
    return importlib.util.find_spec("gymnasium") is not None


def _gymnasium() -> Any:
    if not available():
        raise BadInput("Gymnasium tasks (gym:ID) need gymnasium: pip install 'hcexport[gym]'")
    os.environ.setdefault("MUJOCO_GL", "disable")
    import gymnasium

    return gymnasium


def _make(gid: str) -> tuple[Any, Any]:
    """The unwrapped MujocoEnv of ``gid`` and its EnvSpec."""
    gymnasium = _gymnasium()
    from absl import logging as absl_logging

    # Hopper's and Walker2d's models use a compiler attribute MuJoCo 4 deprecates ("settotalmass"):
    # a warning about Gymnasium's files, not the user's input, kept off stderr
    verbosity = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        env = gymnasium.make(gid)
    finally:
        absl_logging.set_verbosity(verbosity)
    return env.unwrapped, env.spec


class _Task:
    """What dm_control's Task offers that hcexport reads: the random state and the observation."""

    def __init__(self, env: Any, random: np.random.RandomState) -> None:
        self._env = env
        self.random = random

    def get_observation(self, physics: Any) -> collections.OrderedDict:
        """The environment's own observation code over its current data (``physics`` is the
        same MjData)."""
        return collections.OrderedDict([(KEY, np.asarray(self._env._get_obs(), dtype=np.float64))])


class GymTask:
    """A Gymnasium MuJoCo task as a dm_control environment (see the module docstring)."""

    def __init__(self, gid: str, seed: int | None = None) -> None:
        import dm_env  # noqa: F401  (dm_control's dependency)
        from dm_control.mujoco import Physics
        from dm_control.mujoco.wrapper import MjData

        self.gid = gid
        self._env, spec = _make(gid)
        self.physics = Physics(MjData(self._env.data))
        self.task = _Task(self._env, np.random.RandomState(seed))
        self._pending_seed: int | None = seed
        self._first = True
        limit = spec.max_episode_steps
        self._step_limit = math.inf if limit is None else int(limit)
        self._step_count = 0
        self._reset_next_step = True
        self._n_sub_steps = int(self._env.frame_skip)

    # -- seeds --------------------------------------------------------------------------------
    def reseed(self, seed: int | None) -> None:
        """As a fresh GymTask(gid, seed): the next reset is reset(seed=seed)."""
        self.task.random.seed(seed)
        self._pending_seed = seed
        self._first = True

    def resumed(self) -> None:
        """After a snapshot restored task.random, the physics and the step count: the next
        reset draws its seed (the run's first reset happened before the snapshot)."""
        self._first = False
        self._pending_seed = None

    # -- dm_control's Environment interface ----------------------------------------------------
    def reset(self) -> Any:
        import dm_env

        if self._first:
            seed, self._first = self._pending_seed, False
        else:
            seed = int(self.task.random.randint(0, SEED_DRAW))
        obs, _ = self._env.reset(seed=seed)
        self._step_count = 0
        self._reset_next_step = False
        return dm_env.restart(self._observation(obs))

    def step(self, action: Any) -> Any:
        import dm_env

        if self._reset_next_step:
            return self.reset()
        obs, reward, terminated, truncated, _ = self._env.step(np.asarray(action, dtype=np.float64))
        self._step_count += 1
        observation = self._observation(obs)
        if terminated:
            self._reset_next_step = True
            return dm_env.termination(float(reward), observation)
        if truncated or self._step_count >= self._step_limit:
            self._reset_next_step = True
            return dm_env.truncation(float(reward), observation)
        return dm_env.transition(float(reward), observation)

    def _observation(self, obs: Any) -> collections.OrderedDict:
        return collections.OrderedDict([(KEY, np.asarray(obs, dtype=np.float64))])

    def observation_spec(self) -> collections.OrderedDict:
        from dm_env import specs

        shape = self._env.observation_space.shape
        return collections.OrderedDict([(KEY, specs.Array(shape, np.float64, name=KEY))])

    def action_spec(self) -> Any:
        from dm_env import specs

        space = self._env.action_space
        return specs.BoundedArray(space.shape, np.float64, np.asarray(space.low, np.float64),
                                  np.asarray(space.high, np.float64), name="action")

    def control_timestep(self) -> float:
        return float(self._n_sub_steps * self._env.model.opt.timestep)


def check_flat(gid: str, env: GymTask) -> None:
    """A task whose observation or action is not one flat Box cannot be offered."""
    obs, act = env._env.observation_space, env._env.action_space
    if len(getattr(obs, "shape", ()) or ()) != 1 or len(getattr(act, "shape", ()) or ()) != 1:
        raise BadInput(f"Gymnasium task {gid!r} does not have flat Box observations and actions")


_JOINT_WORD = {2: "position", 3: "angle"}
"""mjtJoint slide (2) and hinge (3): what a one-dof joint's qpos is."""


def feature_names(env: GymTask, states: int = 4, seed: int = 20240611) -> list[str]:
    """A name per observation element, derived from the MuJoCo model: the element is matched, in
    ``states`` random joint states, against qpos[i] (``JOINT_position``/``JOINT_angle``), qvel[i]
    (``JOINT_velocity``) and the sine and cosine of a hinge's qpos (``JOINT_sin``, ``JOINT_cos``);
    an element none matches is ``observation[i]``. (hcexport.sim.contract derives the units,
    meanings and sources the same way, with many more candidates.)"""
    import mujoco

    model, data = env._env.model, env._env.data
    rng = np.random.default_rng(seed)
    rows, cands = [], []
    for _ in range(states):
        data.qpos[:] = model.qpos0 + rng.uniform(-1.0, 1.0, model.nq)
        data.qvel[:] = rng.normal(0.0, 1.0, model.nv)  # inside any observation clip of 10
        mujoco.mj_forward(model, data)
        rows.append(np.asarray(env._env._get_obs(), dtype=np.float64).ravel())
        cands.append(np.concatenate([data.qpos, data.qvel, np.sin(data.qpos), np.cos(data.qpos)]))
    obs, cand = np.array(rows), np.array(cands)
    env._env.reset(seed=0)  # leave it as a fresh reset would
    names = []
    labels = _candidate_labels(model)
    for i in range(obs.shape[1]):
        name = f"{KEY}[{i}]"
        if np.ptp(obs[:, i]) > 1e-7:
            hit = np.flatnonzero(np.all(np.abs(cand - obs[:, i:i + 1]) <= 1e-9 * (1 + np.abs(obs[:, i:i + 1])), axis=0))
            found = next((label for label in (labels[c] for c in hit) if label is not None), None)
            name = found or name
        names.append(name)
    # names must be distinct: a second element with the same source keeps its generic name
    seen: set[str] = set()
    out = []
    for i, n in enumerate(names):
        out.append(n if n not in seen else f"{KEY}[{i}]")
        seen.add(n)
    return out


def actuator_name(model: Any, i: int) -> str:
    """An unnamed actuator's name (Gymnasium's models leave most unnamed): the joint it drives,
    ``JOINT_motor``; "" when it drives something else."""
    if int(model.actuator_trntype[i]) != 0:  # mjTRN_JOINT
        return ""
    joint = model.id2name(int(model.actuator_trnid[i][0]), "joint")
    return f"{joint}_motor" if joint else ""


def _candidate_labels(model: Any) -> list[str | None]:
    """Labels of feature_names' candidates: qpos, qvel, sin(qpos), cos(qpos), entry by entry."""
    import mujoco

    qpos: list[str | None] = [None] * model.nq
    qvel: list[str | None] = [None] * model.nv
    hinge: list[bool] = [False] * model.nq
    for j in range(model.njnt):
        kind = int(model.jnt_type[j])
        if kind not in _JOINT_WORD:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        qpos[int(model.jnt_qposadr[j])] = f"{name}_{_JOINT_WORD[kind]}"
        qvel[int(model.jnt_dofadr[j])] = f"{name}_{'angular_' if kind == 3 else ''}velocity"
        hinge[int(model.jnt_qposadr[j])] = kind == 3
    sin = [f"{n.rsplit('_', 1)[0]}_sin" if n and h else None for n, h in zip(qpos, hinge)]
    cos = [f"{n.rsplit('_', 1)[0]}_cos" if n and h else None for n, h in zip(qpos, hinge)]
    return [*qpos, *qvel, *sin, *cos]
