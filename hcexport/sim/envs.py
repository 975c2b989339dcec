"""Tasks by name, the observation contract, and feature and action names.

A dm_control task is named ``domain_task`` (``cartpole_swingup``, ``ball_in_cup_catch``); a
Gymnasium MuJoCo task ``gym:ID`` (``gym:InvertedPendulum-v5``, hcexport.sim.gymtasks, which gives
it dm_control's interface). Its observation vector is the concatenation of the task's
observation arrays, in the order of the keys of ``observation_spec()``, each flattened (a scalar
is one element; a Gymnasium task has one array, ``observation``). That order is the contract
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
from hcexport.sim import gymtasks

# dm_control needs a GL backend choice before import; tests and verify need none.
os.environ.setdefault("MUJOCO_GL", "disable")

from dm_control import suite  # noqa: E402  (must follow the MUJOCO_GL default)

# Tasks of suite.ALL_TASKS with an observation array of more than one dimension
# (measured: manipulator's and stacker's arm_pos is [8, 2]); they are not offered.
_NOT_FLAT = {"manipulator", "stacker"}

DM_TASKS: dict[str, tuple[str, str]] = {
    f"{domain}_{task}": (domain, task)
    for domain, task in suite.ALL_TASKS
    if domain not in _NOT_FLAT
}
TASKS: dict[str, tuple[str, str]] = {**DM_TASKS, **gymtasks.TASKS}
"""Every task offered: dm_control's (domain_task -> (domain, task)) and Gymnasium's (gym:ID ->
("gym", ID)). A Gymnasium task needs gymnasium installed only when it is loaded."""

# Tasks whose reset uploads a heightfield through a GL context (measured: only this one).
NEEDS_GL = {"quadruped_escape"}


@dataclass(frozen=True, eq=False)
class TaskSpec(TaskContract):
    """What dm_control says of a task: its contract (hcexport.policy.TaskContract: keys, names,
    bounds), and the size of each observation array."""

    observation_sizes: tuple[int, ...] = ()
    control_period_s: float = 0.0
    """Seconds between two actions: dm_control's control_timestep(), Gymnasium's frame_skip *
    the model's timestep."""
    names_from: str = ""
    """How the feature names were made: "hand-written" (every key's, by envs._readable_names:
    cartpole's swing-up and balance tasks, walker, cheetah) or "derived" (from
    the observation keys, ``position[0]``, or for a Gymnasium task from the MuJoCo joint each
    element reads, gymtasks.feature_names)."""

    @property
    def name(self) -> str:
        return self.env

    @property
    def suite(self) -> str:
        return "gymnasium" if is_gym(self.env) else "dm_control"


def is_gym(name: str) -> bool:
    """Whether ``name`` is a Gymnasium task (gym:ID)."""
    return name.startswith(gymtasks.PREFIX)


def resolve(name: str) -> tuple[str, str]:
    """``cartpole_swingup`` -> ("cartpole", "swingup"), or a one-line error with suggestions."""
    if name in TASKS:
        return TASKS[name]
    close = difflib.get_close_matches(name, list(TASKS), n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    known = [*sorted(DM_TASKS), *gymtasks.TASKS]
    raise BadInput(f"unknown task {name!r}{hint}; known tasks: {', '.join(known)} (hcexport tasks lists them)")


def load(name: str, seed: int | None = None) -> Any:
    """An environment for task ``name`` with task seed ``seed``: dm_control's, or a Gymnasium
    task behind dm_control's interface (gymtasks.GymTask)."""
    domain, task = resolve(name)
    if domain == "gym":
        return gymtasks.GymTask(task, seed)
    if name in NEEDS_GL and os.environ.get("MUJOCO_GL") == "disable":
        raise BadInput(f"task {name!r} builds its terrain through an OpenGL context, and MUJOCO_GL is 'disable';"
                       " run with MUJOCO_GL=egl")
    return suite.load(domain, task, task_kwargs={"random": seed})


def load_unreset(name: str) -> Any:
    """Task ``name`` with task seed 0, never reset (no OpenGL even for the tasks of NEEDS_GL):
    what spec and sim.contract read the model and the observation code from."""
    domain, task = resolve(name)
    if domain == "gym":
        return gymtasks.GymTask(task, 0)
    return suite.load(domain, task, task_kwargs={"random": 0})


def resumed(env: Any) -> None:
    """After a snapshot restored a loaded environment's state (hcexport.learn.state): for a
    Gymnasium task, its next reset draws its seed from the restored RandomState (the run's first
    reset, reset(seed=SEED), was before the snapshot). dm_control's needs nothing."""
    if isinstance(env, gymtasks.GymTask):
        env.resumed()


def terminated(ts: Any) -> bool:
    """Whether a TimeStep ends its episode by termination (dm_env's discount 0: a Gymnasium task's
    ``terminated``, dm_control's lqr reaching its goal), not by the time limit (discount 1): the
    trainer bootstraps through a time limit only."""
    return bool(ts.last() and ts.discount is not None and ts.discount == 0.0)


def reseed(env: Any, seed: int | None) -> None:
    """Put a loaded environment back where ``load(name, seed)`` starts from: its next reset is
    the first episode of task seed ``seed``."""
    if isinstance(env, gymtasks.GymTask):
        env.reseed(seed)
    else:
        env.task.random.seed(seed)  # what load(seed=seed) starts from: RandomState(seed)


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
    """Sizes and names for task ``name``, read from dm_control (or Gymnasium) itself (no reset,
    so no GL)."""
    domain, _ = resolve(name)
    env = load_unreset(name)
    obs_spec = env.observation_spec()
    keys = tuple(obs_spec)
    sizes = tuple(int(np.prod(obs_spec[k].shape)) for k in keys)
    features: list[str] = []
    hand = domain != "gym"
    if domain == "gym":
        gymtasks.check_flat(name, env)
        features = gymtasks.feature_names(env)
    else:
        for key, size in zip(keys, sizes):
            readable = _readable_names(domain, env.physics, key, size)
            hand = hand and bool(readable)
            features += readable if readable else [f"{key}[{i}]" for i in range(size)]
    physics = env.physics
    actions = tuple(physics.model.id2name(i, "actuator") or (gymtasks.actuator_name(physics.model, i) if domain == "gym"
                    else "") or f"action[{i}]" for i in range(physics.model.nu))
    action_spec = env.action_spec()
    low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(float)
    high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(float)
    return TaskSpec(env=name, observation_keys=keys, feature_names=tuple(features), action_names=actions,
                    action_low=low, action_high=high, observation_sizes=sizes,
                    control_period_s=float(env.control_timestep()),
                    names_from="hand-written" if hand else "derived")


def catalog(include_gym: bool | None = None) -> list[TaskSpec]:
    """Every task's spec, dm_control's then Gymnasium's (each sorted by name); Gymnasium's only
    where gymnasium is installed (``include_gym`` None) or asked for."""
    gym = gymtasks.available() if include_gym is None else include_gym
    return [spec(n) for n in sorted(DM_TASKS)] + ([spec(n) for n in gymtasks.TASKS] if gym else [])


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
"""dm_control seeds numpy's RandomState, which takes 0 .. 2**32 - 1; episode e uses seed + e.
(Gymnasium's reset(seed=...) takes any integer >= 0; the same range is used.)"""


def check_seeds(seed: object, episodes: object, flag: str = "--seed") -> None:
    """Task seeds seed .. seed + episodes - 1 must all be valid dm_control seeds."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise BadInput(f"--episodes is {episodes!r}, expected an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 or seed + episodes - 1 > MAX_SEED:
        raise BadInput(f"{flag} is {seed!r}; the task seeds ({flag} to {flag} + --episodes - 1) must lie in "
                       f"0 .. {MAX_SEED}")
