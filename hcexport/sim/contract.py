"""The sensor contract of a task, derived from its MuJoCo model and dm_control's task.

    derive("cartpole_swingup") -> hcexport.sensors.SensorContract
    derive("gym:InvertedPendulum-v5")     a Gymnasium task, the same way: its ``_get_obs`` is the
                                          task's observation code (sim/gymtasks), its MjData the
                                          states are set in; the control period is frame_skip times
                                          the model's timestep

The pieces live beside it: the model's names, units and the seeded random states (STATES, SEED,
TOLERANCE, VARIES) in sim.mjmodel, the candidates in sim.candidates, the bundled domains' meanings
and the actuators in sim.meanings; the matching and the contract are here.

What each observation element is, is found by experiment, not read from a table. The task's
own ``get_observation`` is called in STATES random physics states. Each state resets the task
(so whatever it places at random, targets and tendon gains, moves too; not for the tasks of
envs.NEEDS_GL, whose reset needs OpenGL), sets random qpos (unit quaternions for free and ball
joints, limited joints inside their range), qvel, act and ctrl, runs mj_forward, and then
overwrites sensordata with random readings: that tells an observation that reads a sensor from
the kinematic quantity the sensor measures, and makes touch sensors read something other than
zero. Each element of the flattened observation (envs.flatten, in observation_spec order) is
matched against candidate quantities of the same states, in this order of preference:

    qpos[i], qvel[i], act[i], sensordata[i]                        joint space and sensors
    log1p, arcsinh, tanh of sensordata[i]; a rangefinder's tanh with 1 for "no hit" (-1)
    xpos, xmat, xipos, subtree_com, site_xpos, site_xmat, geom_xpos, geom_xmat entries
    V . F[:, k]            a vector V (a position, a velocity, a 3-axis sensor) along axis k of
                           a body, site or geom frame F
    (A - B)[k], (A - B) . F[:, k]   the difference of two vectors of one unit, in the world
                           frame or in the frame of B (its own, then its body's)

A candidate must vary over the states and equal the element, or its negation (written with a
leading "-"), to within TOLERANCE relative in every state. An element that no candidate matches,
or that does not vary, is "unknown" in unit, meaning and source: a unit is never guessed. The
unit follows from the source (a hinge's qpos is rad, a slide's m, a sensor's by its mjtSensor
type); the meaning is derived from the model for every source, and hand-written, with the
physical convention checked in tests/test_contract.py, for the domains of the bundled examples
(cartpole, walker, cheetah).

Source notation (tests/test_contract.py evaluates it); a note in parentheses may follow:

    qpos[i]  qvel[i]  act[i]  sensordata[i]              one entry of mjData
    qvel[a:b]  sensordata[a:b]                           a 3-vector slice of it
    xpos[body 'b'][k]  xipos[body 'b'][k]  subtree_com[body 'b'][k]
    site_xpos[site 's'][k]  geom_xpos[geom 'g'][k]       world position entries (k: 0 x, 1 y, 2 z)
    xmat[body 'b'][r][c]  site_xmat[site 's'][r][c]  geom_xmat[geom 'g'][r][c]
                                                         rotation matrix entries, row r, column c
    linvel[body 'b']  com_linvel[body 'b']  angvel[body 'b']  linvel[site 's']  linvel[geom 'g']
                          mj_objectVelocity in the world frame: linear velocity of a body's
                          origin, of its centre of mass, its angular velocity, of a site, a geom
    log1p(x)  arcsinh(x)  tanh(x)  where(x == -1, 1, tanh(x))
    sin(qpos[i])  cos(qpos[i])  qfrc_constraint[i]       a hinge's angle's sine and cosine, the constraint
                                                         force on a dof (matched last: Gymnasium's tasks)
    V . F[:, k]  (A - B)[k]  (A - B) . F[:, k]           as above
    -X                                                   the negation of X
    (..., clipped to [lo, hi])                           the task's observation clips a velocity (found with
                                                         every qvel at +-CLIP_PROBE: Hopper-v5's [-10, 10])
    an unnamed object is written by its id: body #3

Actions: each actuator's transmission, gain, bias and dynamics, read from model.actuator_*. A
plain motor's action is dimensionless ("1") and its force per unit action is gain * gear, in N
on a slide joint and N*m on a hinge (a fixed tendon: by its joints; a spatial tendon: N). A
position or velocity servo's action is in the unit of its joint's position or velocity and its
force is not a constant per unit action (force_per_unit None). The control period is
env.control_timestep(), a whole number of physics steps.
"""

from __future__ import annotations

import functools
import importlib.metadata
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sensors import UNKNOWN, Actuator, Feature, SensorContract
from hcexport.sim import envs
from hcexport.sim.candidates import (
    _TRANSFORMS,
    _act_found,
    _cartesian_found,
    _frames,
    _pair_found,
    _qpos_found,
    _qvel_found,
    _sensor_found,
    _single,
    _transform_found,
    _Vector,
    _vectors,
)
from hcexport.sim.meanings import DOMAIN_MEANINGS, _actuator
from hcexport.sim.mjmodel import (
    _CARTESIAN,
    _JOINT_KIND,
    _MODEL_PARAMS,
    TOLERANCE,
    VARIES,
    _each_state,
    _Found,
    _joint_of,
    _joint_words,
    _num,
    _signed,
    _State,
    _states,
    _vec,
)

# --- matching ----------------------------------------------------------------------------------

def _varies(values: np.ndarray) -> np.ndarray:
    """[K, N] -> [N] bool: the spread over the states is more than rounding."""
    spread = values.max(axis=0) - values.min(axis=0)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(spread, nan=0.0) > VARIES * (1.0 + np.nan_to_num(np.abs(values).max(axis=0)))


def _matches(target: np.ndarray, values: np.ndarray) -> tuple[int, bool] | None:
    """The first candidate column of ``values`` [K, N] equal to ``target`` [K] in every state,
    then the first equal to its negation: (column, negated), or None."""
    tol = TOLERANCE * (1.0 + np.abs(target))
    with np.errstate(invalid="ignore"):
        for negated in (False, True):
            v = -values if negated else values
            close = np.abs(v[0] - target[0]) <= tol[0]
            cols = np.flatnonzero(close)
            if cols.size:
                sub = v[:, cols]
                ok = np.all(np.abs(sub - target[:, None]) <= tol[:, None], axis=0) & _varies(values[:, cols])
                if ok.any():
                    return int(cols[np.argmax(ok)]), negated
    return None


def _match_all(todo: dict[int, np.ndarray], values: np.ndarray, describe: Callable[[int, bool], _Found | None],
               found: dict[int, _Found]) -> None:
    """Match every element still in ``todo`` against one family of candidates; remove those matched."""
    for i in list(todo):
        m = _matches(todo[i], values)
        if m is not None:
            f = describe(*m)
            if f is not None:
                found[i] = f
                del todo[i]


def _find_sources(model: Any, states: list[_State], actions: tuple[Actuator, ...]) -> dict[int, _Found]:
    obs = np.stack([s.obs for s in states])
    vary = _varies(obs)
    todo = {i: obs[:, i] for i in range(obs.shape[1]) if vary[i]}
    found: dict[int, _Found] = {}

    def family(key: str) -> np.ndarray:
        return np.stack([s.arrays[key] for s in states])

    sensordata = family("sensordata")
    scalar: list[tuple[np.ndarray, Callable[[int], _Found | None]]] = [
        (family("qpos"), functools.partial(_qpos_found, model)),
        (family("qvel"), functools.partial(_qvel_found, model)),
        (family("act"), functools.partial(_act_found, model, actions=actions)),
        (sensordata, functools.partial(_sensor_found, model)),
    ]
    with np.errstate(invalid="ignore", divide="ignore"):
        scalar += [(f(sensordata), functools.partial(_transform_found, model, fn)) for fn, f in _TRANSFORMS.items()]
    scalar += [(family(k), functools.partial(_cartesian_found, model, k)) for k in _CARTESIAN]
    for values, describe in scalar:
        if todo and values.shape[1]:
            _match_all(todo, values, functools.partial(_signed, describe), found)
    if todo:
        _find_vector_sources(model, states, todo, found)
    if todo:  # last, so that no element matched before changes (Gymnasium's observation code uses these)
        qpos = family("qpos")
        hinge = np.array([_JOINT_KIND[int(model.jnt_type[_joint_of(i, np.asarray(model.jnt_qposadr))[0]])] == "hinge"
                          for i in range(model.nq)], dtype=bool)
        late: list[tuple[np.ndarray, Callable[[int], _Found | None]]] = [
            (np.where(hinge, np.sin(qpos), np.nan), functools.partial(_trig_found, model, "sin")),
            (np.where(hinge, np.cos(qpos), np.nan), functools.partial(_trig_found, model, "cos")),
            (family("qfrc_constraint"), functools.partial(_constraint_found, model)),
        ]
        for values, describe in late:
            if todo and values.shape[1]:
                _match_all(todo, values, functools.partial(_signed, describe), found)
    return found


def _trig_found(model: Any, fn: str, i: int) -> _Found:
    """sin or cos of a hinge joint's angle (qpos[i])."""
    j, _ = _joint_of(i, np.asarray(model.jnt_qposadr))
    _, jn, bn = _joint_words(model, j)
    word, zero = ("sine", "0") if fn == "sin" else ("cosine", "1")
    meaning = (f"{word} of the angle of hinge joint {jn} (qpos[{i}], about its axis {_vec(model.jnt_axis[j])} in body "
               f"{bn}'s frame, right-handed); {zero} at angle 0, the model's reference pose")
    return _Found(f"{fn}(qpos[{i}]) (hinge joint {jn})", "1", meaning, ("trig", fn, j))


def _constraint_found(model: Any, i: int) -> _Found | None:
    """Entry i of qfrc_constraint: the constraint force (contacts, limits, equalities) on dof i."""
    j, _ = _joint_of(i, np.asarray(model.jnt_dofadr))
    kind, jn, _ = _joint_words(model, j)
    unit = {"slide": "N", "hinge": "N*m"}.get(kind)
    if unit is None:
        return None
    meaning = (f"generalized constraint force on {kind} joint {jn} (qfrc_constraint[{i}]: contacts, joint limits and "
               f"equality constraints together), {unit}; 0 when no constraint acts")
    return _Found(f"qfrc_constraint[{i}] ({kind} joint {jn})", unit, meaning, ("qfrc_constraint", j))


CLIP_PROBE = 1e3
"""|qvel| of the two states in which clipped velocity observations are looked for."""


def _velocity_clips(name: str, env: Any, keys: tuple[str, ...], found: dict[int, _Found]) -> dict[int, tuple[float, float]]:
    """Elements matched to a qvel entry that the task's observation code clips (Hopper-v5 and
    Walker2d-v5 clip qvel to [-10, 10]): in two states with every qvel at +CLIP_PROBE and
    -CLIP_PROBE, such an element reads a constant below the value; {element: (low, high)}."""
    model, data = env.physics.model, env.physics.data
    qvel_of = {i: f.key for i, f in found.items() if f.key[:1] == ("qvel",) or f.key[:2] == ("neg", "qvel")}
    if not qvel_of:
        return {}
    seen = []
    for sign in (1.0, -1.0):
        next(_each_state(name, env, 1))
        data.qvel[:] = sign * CLIP_PROBE
        mujoco.mj_forward(model.ptr, data.ptr)
        seen.append(envs.flatten(env.task.get_observation(env.physics), keys))
    out = {}
    for i in qvel_of:
        hi, lo = (float(x[i]) for x in seen)
        neg = qvel_of[i][0] == "neg"
        hi, lo = (-lo, -hi) if neg else (hi, lo)
        if abs(hi) < CLIP_PROBE / 2 and abs(lo) < CLIP_PROBE / 2 and lo < hi:
            out[i] = (lo, hi)
    return out


def _find_vector_sources(model: Any, states: list[_State], todo: dict[int, np.ndarray],
                         found: dict[int, _Found]) -> None:
    """Projections of one vector on a frame axis, then differences of two vectors of one unit."""
    frames, mats = _frames(model, states)
    vecs, values = _vectors(model, states)
    nv, nf = len(vecs), len(frames)
    for axis in range(3):
        if not todo:
            return
        proj = np.einsum("svi,sfi->svf", values, mats[:, :, :, axis]).reshape(len(states), nv * nf)
        _match_all(todo, proj, functools.partial(_single, vecs, frames, axis), found)
    for choice in ("world", "body", "own"):
        for unit in sorted({v.unit for v in vecs}):
            idx = np.array([i for i, v in enumerate(vecs) if v.unit == unit])
            if len(idx) < 2 or (choice == "own" and all(vecs[i].frame == vecs[i].body for i in idx)):
                continue
            x = values[:, idx]  # [K, n, 3]
            frame_of = None if choice == "world" else np.array(
                [vecs[i].body if choice == "body" else vecs[i].frame for i in idx])
            for axis in range(3):
                if not todo:
                    return
                if frame_of is None:
                    diff = x[:, :, None, axis] - x[:, None, :, axis]
                else:
                    f = mats[:, :, :, axis][:, frame_of]  # [K, n, 3]: axis of the frame of each b
                    diff = np.einsum("sai,sbi->sab", x, f) - np.einsum("sbi,sbi->sb", x, f)[:, None, :]
                describe = functools.partial(_pair, vecs, frames, idx, frame_of, axis)
                _match_all(todo, diff.reshape(len(states), -1), describe, found)


def _pair(vecs: list[_Vector], frames: list[tuple[str, str]], idx: np.ndarray, frame_of: np.ndarray | None,
          axis: int, j: int, negated: bool) -> _Found | None:
    """Candidate j of the differences idx[a] - idx[b] (j = a * n + b), along ``axis`` of the world
    (frame_of None) or of frame frame_of[b]."""
    n = len(idx)
    a, b = int(idx[j // n]), int(idx[j % n])
    if a == b:
        return None
    frame = None if frame_of is None else frames[int(frame_of[j % n])]
    return _pair_found(vecs[a], vecs[b], frame, axis, negated)


# --- the contract ------------------------------------------------------------------------------

def _feature(domain: str, model: Any, found: _Found | None) -> Feature:
    if found is None or found.unit == UNKNOWN:
        return Feature(unit=UNKNOWN, meaning=UNKNOWN, source=UNKNOWN)
    hand = DOMAIN_MEANINGS.get(domain)
    meaning = (hand(model, found.key) if hand is not None else None) or found.meaning
    return Feature(unit=found.unit, meaning=meaning, source=found.source)


def _timing(env: Any) -> tuple[float, int, float]:
    control = float(env.control_timestep())
    physics = float(env.physics.timestep())
    steps = int(round(control / physics))
    n_sub = getattr(env, "_n_sub_steps", steps)
    if steps < 1 or n_sub != steps or abs(steps * physics - control) > 1e-9 * control:
        raise BadInput(f"control period {control!r} s is not a whole number of physics steps of {physics!r} s")
    return control, steps, physics


@functools.cache
def derive(task_name: str) -> SensorContract:
    """The sensor contract of task ``task_name`` (see the module docstring for the method).
    Tasks of envs.NEEDS_GL are not reset, so no OpenGL is needed."""
    domain, _ = envs.resolve(task_name)
    env = envs.load_unreset(task_name)
    model = env.physics.model
    before = {k: np.array(getattr(model, k), dtype=np.float64) for k in _MODEL_PARAMS}
    states = _states(task_name, env, tuple(env.observation_spec()))
    redrawn = {k for k in _MODEL_PARAMS
               if any(not np.array_equal(s.model_params[k], before[k]) for s in states)}
    for k in redrawn:  # describe the model as loaded, not as the last episode drew it
        getattr(model, k)[:] = before[k]
    actions = tuple(_actuator(model, a, redrawn) for a in range(model.nu))
    found = _find_sources(model, states, actions)
    for i, (lo, hi) in _velocity_clips(task_name, env, tuple(env.observation_spec()), found).items():
        f = found[i]
        source = f.source[:-1] + f", clipped to [{_num(lo)}, {_num(hi)}])" if f.source.endswith(")") else \
            f.source + f" (clipped to [{_num(lo)}, {_num(hi)}])"
        found[i] = _Found(source, f.unit,
                          f.meaning + f"; the task clips it to [{_num(lo)}, {_num(hi)}]", f.key)
    features = tuple(_feature(domain, model, found.get(i)) for i in range(len(states[0].obs)))
    control, steps, physics = _timing(env)
    suite = "gymnasium" if domain == "gym" else "dm_control"
    versions = f"{suite} {importlib.metadata.version(suite)} {task_name}, MuJoCo {mujoco.__version__}"
    return SensorContract(features=features, actions=actions, control_period_s=control,
                          physics_steps_per_control=steps, physics_timestep_s=physics, derived_from=versions)


def for_policy(policy: PiecewiseLinearPolicy) -> SensorContract | None:
    """The contract derived from the policy's task, or None when hcexport offers no such task
    or the task's observations are not the policy's (compile writes it; verify and explain
    derive it again)."""
    if policy.env not in envs.TASKS:
        return None
    try:
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
    except BadInput:
        return None
    return derive(policy.env)


CIRCLE_STATES = 64
CIRCLE_TOLERANCE = 1e-9


def circles(task_name: str) -> tuple[tuple[int, int], ...]:
    """The pairs (i, j), i < j, of observation elements that lie on the unit circle in every
    physical state of the task: x_i^2 + x_j^2 = 1 within CIRCLE_TOLERANCE in CIRCLE_STATES random
    states, each element varying (a cos/sin pair, such as a planar body's rotation-matrix
    entries). Found by experiment, like the contract: random qpos and qvel, mj_forward, then the
    task's own observation (no noise is added to the Cartesian arrays here). Each element is in
    at most one pair; a task that has none gives ()."""
    env = envs.load_unreset(task_name)
    keys = tuple(env.observation_spec())
    x = np.array([envs.flatten(env.task.get_observation(env.physics), keys)
                  for _ in _each_state(task_name, env, CIRCLE_STATES, clean=True)], dtype=np.float64)
    varies = x.std(axis=0) > 0.1
    pairs: list[tuple[int, int]] = []
    used: set[int] = set()
    for i in range(x.shape[1]):
        for j in range(i + 1, x.shape[1]):
            if i in used or j in used or not (varies[i] and varies[j]):
                continue
            if np.max(np.abs(x[:, i] ** 2 + x[:, j] ** 2 - 1.0)) <= CIRCLE_TOLERANCE:
                pairs.append((i, j))
                used |= {i, j}
    return tuple(pairs)
