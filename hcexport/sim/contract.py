"""The sensor contract of a task, derived from its MuJoCo model and dm_control's task.

    derive("cartpole_swingup") -> hcexport.sensors.SensorContract
    derive("gym:InvertedPendulum-v5")     a Gymnasium task, the same way: its ``_get_obs`` is the
                                          task's observation code (sim/gymtasks), its MjData the
                                          states are set in; the control period is frame_skip times
                                          the model's timestep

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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sensors import UNKNOWN, Actuator, Feature, SensorContract
from hcexport.sim import envs

STATES = 4
"""Random physics states each element is matched in."""
TOLERANCE = 1e-9
"""A candidate matches an element if |element - candidate| <= TOLERANCE * (1 + |element|) in every state."""
VARIES = 1e-7
"""A quantity varies if its spread over the states exceeds VARIES * (1 + its largest magnitude)."""
SEED = 20240611
"""Seed of the random states (derive is deterministic)."""

AXES = "xyz"
_J = mujoco.mjtJoint
_S = mujoco.mjtSensor
_O = mujoco.mjtObj
_JOINT_KIND = {int(_J.mjJNT_FREE): "free", int(_J.mjJNT_BALL): "ball", int(_J.mjJNT_SLIDE): "slide",
               int(_J.mjJNT_HINGE): "hinge"}
_JOINT_POS_UNIT = {"slide": "m", "hinge": "rad"}
_JOINT_VEL_UNIT = {"slide": "m/s", "hinge": "rad/s"}
_JOINT_FORCE_UNIT = {"slide": "N", "hinge": "N*m", "ball": "N*m"}


def _name(model: Any, kind: str, i: int) -> str:
    """``'pole_1'``, or ``#3`` for an unnamed object."""
    n = model.id2name(int(i), kind)
    return f"'{n}'" if n else f"#{int(i)}"


def _num(x: float) -> str:
    return f"{float(x):.6g}"


def _vec(v: Any) -> str:
    return "(" + ", ".join(_num(x) for x in np.ravel(v)) + ")"


# --- what a matched candidate is ---------------------------------------------------------------

@dataclass(frozen=True)
class _Found:
    """A candidate quantity: its source text, unit, derived meaning, and a structured key
    (kind, ids...) that the bundled domains' meanings are chosen by."""

    source: str
    unit: str
    meaning: str
    key: tuple = ()


def _signed(describe: Callable[[int], _Found | None], j: int, negated: bool) -> _Found | None:
    """What candidate j is, or its negation."""
    f = describe(j)
    if f is None or not negated:
        return f
    return _Found("-" + f.source, f.unit, "minus " + f.meaning, ("neg", *f.key))


# --- the physics states ------------------------------------------------------------------------

@dataclass
class _State:
    """Copies of what one state's observation could have been computed from."""

    obs: np.ndarray
    arrays: dict[str, np.ndarray]
    model_params: dict[str, np.ndarray]


_CARTESIAN = ("xpos", "xmat", "xipos", "subtree_com", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat")
_ARRAYS = ("qpos", "qvel", "act", "sensordata", *_CARTESIAN, "qfrc_constraint")
_MODEL_PARAMS = ("wrap_prm", "actuator_gainprm", "actuator_biasprm", "actuator_gear", "actuator_dynprm")


def _random_state(model: Any, data: Any, rng: np.random.Generator, first: bool) -> None:
    """Random qpos (unit quaternions; limited joints inside their range), qvel, act, ctrl,
    mj_forward; then every Cartesian array moved by independent noise and sensordata replaced
    by random readings (touch >= 0; rangefinders -1, "no hit", in the first state), so that each
    entry of mjData an observation could read varies on its own."""
    qpos = np.array(model.qpos0, dtype=np.float64)
    for j in range(model.njnt):
        kind, adr = _JOINT_KIND[int(model.jnt_type[j])], int(model.jnt_qposadr[j])
        lo, hi = (float(x) for x in model.jnt_range[j])
        limited = bool(model.jnt_limited[j]) if hasattr(model, "jnt_limited") else lo < hi
        if kind in ("hinge", "slide"):
            if limited and lo < hi:
                qpos[adr] = rng.uniform(lo, hi)
            else:
                qpos[adr] = rng.uniform(-np.pi, np.pi) if kind == "hinge" else qpos[adr] + rng.uniform(-1, 1)
        else:
            start = adr
            if kind == "free":
                qpos[adr:adr + 3] += rng.uniform(-1, 1, 3)
                start = adr + 3
            q = rng.normal(size=4)
            qpos[start:start + 4] = q / np.linalg.norm(q)
    data.qpos[:] = qpos
    data.qvel[:] = rng.normal(0.0, 1.0, model.nv)
    if model.na:
        data.act[:] = rng.uniform(-1.0, 1.0, model.na)
        for i in range(model.nu):
            n, adr = int(model.actuator_actnum[i]), int(model.actuator_actadr[i])
            if n and model.actuator_actlimited[i]:
                lo, hi = model.actuator_actrange[i]
                data.act[adr:adr + n] = rng.uniform(lo, hi, n)
    if model.nu:
        data.ctrl[:] = rng.uniform(-1.0, 1.0, len(data.ctrl))
    mujoco.mj_forward(model.ptr, data.ptr)
    for key in _CARTESIAN:
        array = getattr(data, key)
        array += rng.normal(0.0, 0.3, array.shape)
    for s in range(model.nsensor):
        adr, dim, stype = int(model.sensor_adr[s]), int(model.sensor_dim[s]), int(model.sensor_type[s])
        if stype == _S.mjSENS_TOUCH:
            reading = rng.uniform(0.1, 10.0, dim)
        elif stype == _S.mjSENS_RANGEFINDER:
            reading = np.full(dim, -1.0) if first else rng.uniform(0.05, 3.0, dim)
        else:
            reading = rng.normal(0.0, 2.0, dim)
        data.sensordata[adr:adr + dim] = reading


def _each_state(name: str, env: Any, count: int, clean: bool = False) -> Iterator[None]:
    """Put the task into ``count`` random physics states, one per step of the iteration (reset,
    then _random_state; ``clean`` runs mj_forward again, so the Cartesian arrays hold the
    physics without the noise _random_state adds to tell them apart)."""
    model, data = env.physics.model, env.physics.data
    rng = np.random.default_rng(SEED)
    for s in range(count):
        if name not in envs.NEEDS_GL:
            env.reset()
        _random_state(model, data, rng, first=s == 0)
        if clean:
            mujoco.mj_forward(model.ptr, data.ptr)
        yield


def _states(name: str, env: Any, keys: tuple[str, ...]) -> list[_State]:
    physics = env.physics
    model, data = physics.model, physics.data
    out = []
    for _ in _each_state(name, env, STATES):
        obs = envs.flatten(env.task.get_observation(physics), keys)
        arrays = {k: np.array(getattr(data, k), dtype=np.float64).reshape(-1) for k in _ARRAYS}
        arrays.update(_velocities(model, data))
        out.append(_State(obs, arrays, {k: np.array(getattr(model, k), dtype=np.float64) for k in _MODEL_PARAMS}))
    return out


def _velocities(model: Any, data: Any) -> dict[str, np.ndarray]:
    """mj_objectVelocity in the world frame: linear velocity of each body's origin (XBODY), of
    its centre of mass (BODY), its angular velocity, and the linear velocity of each site and geom."""
    v = np.zeros(6)
    out: dict[str, list[np.ndarray]] = {"linvel_body": [], "com_linvel": [], "angvel": [], "linvel_site": [],
                                        "linvel_geom": []}
    for b in range(model.nbody):
        mujoco.mj_objectVelocity(model.ptr, data.ptr, _O.mjOBJ_XBODY, b, v, 0)
        out["linvel_body"].append(v[3:].copy())
        out["angvel"].append(v[:3].copy())
        mujoco.mj_objectVelocity(model.ptr, data.ptr, _O.mjOBJ_BODY, b, v, 0)
        out["com_linvel"].append(v[3:].copy())
    for kind, n, obj in (("site", model.nsite, _O.mjOBJ_SITE), ("geom", model.ngeom, _O.mjOBJ_GEOM)):
        for i in range(n):
            mujoco.mj_objectVelocity(model.ptr, data.ptr, obj, i, v, 0)
            out[f"linvel_{kind}"].append(v[3:].copy())
    return {k: np.array(x, dtype=np.float64).reshape(-1) for k, x in out.items()}


# --- scalar candidates -------------------------------------------------------------------------

def _joint_of(index: int, adr: np.ndarray) -> tuple[int, int]:
    """The joint whose entries start at ``adr`` (jnt_qposadr or jnt_dofadr, ascending) that
    entry ``index`` belongs to, and the offset in it."""
    j = int(np.searchsorted(adr, index, side="right") - 1)
    return j, index - int(adr[j])


def _joint_words(model: Any, j: int) -> tuple[str, str, str]:
    kind = _JOINT_KIND[int(model.jnt_type[j])]
    return kind, _name(model, "joint", j), _name(model, "body", int(model.jnt_bodyid[j]))


def _qpos_found(model: Any, i: int) -> _Found:
    j, sub = _joint_of(i, np.asarray(model.jnt_qposadr))
    kind, jn, bn = _joint_words(model, j)
    key = ("qpos", j, sub)
    ref = _num(model.qpos0[i])
    if kind in ("hinge", "slide"):
        axis = _vec(model.jnt_axis[j])
        unit = _JOINT_POS_UNIT[kind]
        what = ("angle" if kind == "hinge" else "displacement") + f" of {kind} joint {jn}"
        about = "about" if kind == "hinge" else "along"
        hand = ", right-handed" if kind == "hinge" else ""
        meaning = (f"{what} {about} its axis {axis} in body {bn}'s frame{hand}, {unit}; "
                   f"{ref} in the model's reference pose (qpos0)")
        return _Found(f"qpos[{i}] ({kind} joint {jn})", unit, meaning, key)
    if kind == "free" and sub < 3:
        meaning = f"world {AXES[sub]} position of body {bn}'s origin (free joint {jn}), m; 0 = world origin"
        return _Found(f"qpos[{i}] (free joint {jn}, {AXES[sub]})", "m", meaning, key)
    q = sub - 3 if kind == "free" else sub
    frame = "the world frame" if kind == "free" else "its parent body's frame"
    meaning = (f"component {'wxyz'[q]} of the unit quaternion of body {bn}'s orientation in {frame} "
               f"({kind} joint {jn}); (1, 0, 0, 0) = axes aligned")
    return _Found(f"qpos[{i}] ({kind} joint {jn}, quaternion {'wxyz'[q]})", "1", meaning, key)


def _qvel_found(model: Any, i: int) -> _Found:
    j, sub = _joint_of(i, np.asarray(model.jnt_dofadr))
    kind, jn, bn = _joint_words(model, j)
    key = ("qvel", j, sub)
    if kind in ("hinge", "slide"):
        axis = _vec(model.jnt_axis[j])
        unit = _JOINT_VEL_UNIT[kind]
        what = "angular velocity" if kind == "hinge" else "velocity"
        about = "about" if kind == "hinge" else "along"
        hand = ", right-handed" if kind == "hinge" else ""
        meaning = f"{what} of {kind} joint {jn} {about} its axis {axis} in body {bn}'s frame{hand}, {unit}"
        return _Found(f"qvel[{i}] ({kind} joint {jn})", unit, meaning, key)
    if kind == "free" and sub < 3:
        meaning = f"world {AXES[sub]} velocity of body {bn}'s origin (free joint {jn}), m/s"
        return _Found(f"qvel[{i}] (free joint {jn}, linear {AXES[sub]})", "m/s", meaning, key)
    a = sub - 3 if kind == "free" else sub
    rel = "" if kind == "free" else " relative to its parent"
    meaning = (f"angular velocity of body {bn}{rel} about its own {AXES[a]} axis ({kind} joint {jn}), rad/s, "
               "right-handed")
    return _Found(f"qvel[{i}] ({kind} joint {jn}, angular {AXES[a]})", "rad/s", meaning, key)


def _act_found(model: Any, i: int, actions: tuple[Actuator, ...] = ()) -> _Found | None:
    a = next(k for k in range(model.nu)
             if model.actuator_actadr[k] <= i < model.actuator_actadr[k] + model.actuator_actnum[k])
    dyn = int(model.actuator_dyntype[a])
    an = _name(model, "actuator", a)
    ctrl_unit = actions[a].unit
    if dyn in (mujoco.mjtDyn.mjDYN_FILTER, mujoco.mjtDyn.mjDYN_FILTEREXACT) and ctrl_unit != UNKNOWN:
        tau = _num(model.actuator_dynprm[a][0])
        meaning = (f"activation of actuator {an}: its action low-pass filtered with time constant {tau} s "
                   f"(act' = (action - act) / {tau}), in the action's unit ({ctrl_unit})")
        return _Found(f"act[{i}] (actuator {an}, filter)", ctrl_unit, meaning, ("act", a))
    integrated = {"1": "s", "rad/s": "rad", "m/s": "m"}
    if dyn == mujoco.mjtDyn.mjDYN_INTEGRATOR and ctrl_unit in integrated:
        meaning = f"activation of actuator {an}: the time integral of its action (act' = action)"
        return _Found(f"act[{i}] (actuator {an}, integrator)", integrated[ctrl_unit], meaning, ("act", a))
    return None


_SENSOR_UNIT = {
    _S.mjSENS_TOUCH: "N", _S.mjSENS_ACCELEROMETER: "m/s^2", _S.mjSENS_VELOCIMETER: "m/s", _S.mjSENS_GYRO: "rad/s",
    _S.mjSENS_FORCE: "N", _S.mjSENS_TORQUE: "N*m", _S.mjSENS_RANGEFINDER: "m", _S.mjSENS_FRAMEPOS: "m",
    _S.mjSENS_FRAMEQUAT: "1", _S.mjSENS_FRAMEXAXIS: "1", _S.mjSENS_FRAMEYAXIS: "1", _S.mjSENS_FRAMEZAXIS: "1",
    _S.mjSENS_FRAMELINVEL: "m/s", _S.mjSENS_FRAMEANGVEL: "rad/s", _S.mjSENS_FRAMELINACC: "m/s^2",
    _S.mjSENS_FRAMEANGACC: "rad/s^2", _S.mjSENS_SUBTREECOM: "m", _S.mjSENS_SUBTREELINVEL: "m/s",
    _S.mjSENS_SUBTREEANGMOM: "kg*m^2/s", _S.mjSENS_BALLQUAT: "1", _S.mjSENS_BALLANGVEL: "rad/s",
    _S.mjSENS_CLOCK: "s",
}
"""Units of the mjtSensor types whose unit does not depend on the object (MuJoCo's documentation)."""
_POINT_SENSORS = (_S.mjSENS_FRAMEPOS, _S.mjSENS_SUBTREECOM)


def _sensor_name(model: Any, s: int) -> str:
    return mujoco.mjtSensor(int(model.sensor_type[s])).name[len("mjSENS_"):].lower()


def _object(model: Any, objtype: int, objid: int) -> tuple[str, int | None]:
    """("site 'imu'", the frame index (see _Frames) it moves with) for a sensor's object."""
    if objid < 0:
        return "the world", 0
    if objtype in (_O.mjOBJ_BODY, _O.mjOBJ_XBODY):
        return f"body {_name(model, 'body', objid)}", objid
    if objtype == _O.mjOBJ_SITE:
        return f"site {_name(model, 'site', objid)}", model.nbody + objid
    if objtype == _O.mjOBJ_GEOM:
        return f"geom {_name(model, 'geom', objid)}", model.nbody + model.nsite + objid
    if objtype == _O.mjOBJ_JOINT:
        return f"joint {_name(model, 'joint', objid)}", int(model.jnt_bodyid[objid])
    return f"{mujoco.mjtObj(objtype).name[len('mjOBJ_'):].lower()} #{objid}", None


def _sensor_unit(model: Any, s: int) -> str:
    kind = int(model.sensor_type[s])
    if kind in _SENSOR_UNIT:
        return _SENSOR_UNIT[kind]
    if kind in (_S.mjSENS_JOINTPOS, _S.mjSENS_JOINTVEL):
        jkind = _JOINT_KIND[int(model.jnt_type[model.sensor_objid[s]])]
        return (_JOINT_POS_UNIT if kind == _S.mjSENS_JOINTPOS else _JOINT_VEL_UNIT).get(jkind, UNKNOWN)
    if kind in (_S.mjSENS_TENDONPOS, _S.mjSENS_TENDONVEL):
        unit = _tendon_unit(model, int(model.sensor_objid[s]))
        return unit if kind == _S.mjSENS_TENDONPOS or unit == UNKNOWN else unit + "/s"
    return UNKNOWN


def _sensor_found(model: Any, i: int) -> _Found | None:
    s = int(np.searchsorted(model.sensor_adr, i, side="right") - 1)
    axis = i - int(model.sensor_adr[s])
    dim = int(model.sensor_dim[s])
    kind, sn = int(model.sensor_type[s]), _name(model, "sensor", s)
    unit = _sensor_unit(model, s)
    if unit == UNKNOWN:
        return None
    tname = _sensor_name(model, s)
    obj, _ = _object(model, int(model.sensor_objtype[s]), int(model.sensor_objid[s]))
    ax = AXES[axis] if dim == 3 else str(axis)
    if int(model.sensor_reftype[s]) != _O.mjOBJ_UNKNOWN and model.sensor_refid[s] >= 0:
        ref, _ = _object(model, int(model.sensor_reftype[s]), int(model.sensor_refid[s]))
        frame = f"{ref}'s frame"
    else:
        frame = "the world frame"
    meanings = {
        _S.mjSENS_TOUCH: f"normal contact force inside the touch zone of {obj}, N; 0 = no contact",
        _S.mjSENS_ACCELEROMETER: (f"linear acceleration of {obj} along its {ax} axis, gravity included (at rest "
                                  "it reads +|g| upward), m/s^2"),
        _S.mjSENS_VELOCIMETER: f"linear velocity of {obj} along its {ax} axis, m/s",
        _S.mjSENS_GYRO: f"angular velocity of {obj} about its {ax} axis, rad/s, right-handed",
        _S.mjSENS_FORCE: f"force between the body of {obj} and its parent, along the {ax} axis of {obj}, N",
        _S.mjSENS_TORQUE: f"torque between the body of {obj} and its parent, about the {ax} axis of {obj}, N*m",
        _S.mjSENS_RANGEFINDER: f"distance from {obj} along its +z axis to the nearest surface, m; -1 = no hit",
        _S.mjSENS_FRAMEPOS: f"{ax} position of {obj} in {frame}, m",
        _S.mjSENS_FRAMELINVEL: f"{ax} linear velocity of {obj} in {frame}, m/s",
        _S.mjSENS_FRAMEANGVEL: f"{ax} angular velocity of {obj} in {frame}, rad/s",
        _S.mjSENS_SUBTREECOM: f"world {ax} position of the centre of mass of the subtree of {obj}, m",
        _S.mjSENS_SUBTREELINVEL: f"world {ax} velocity of the centre of mass of the subtree of {obj}, m/s",
        _S.mjSENS_JOINTPOS: f"position of {obj} (as its qpos), {unit}",
        _S.mjSENS_JOINTVEL: f"velocity of {obj} (as its qvel), {unit}",
    }
    meaning = meanings.get(kind, f"{tname} sensor reading of {obj}, component {axis}, {unit}")
    note = f"{tname} {sn}" + (f", axis {axis}" if dim > 1 else "")
    return _Found(f"sensordata[{i}] ({note})", unit, meaning, ("sensordata", s, axis))


_TRANSFORMS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "log1p": np.log1p,
    "arcsinh": np.arcsinh,
    "tanh": np.tanh,
    "where": lambda x: np.where(x == -1.0, 1.0, np.tanh(x)),
}
_TRANSFORM_WORDS = {"log1p": "ln(1 + x)", "arcsinh": "arcsinh(x)", "tanh": "tanh(x)",
                    "where": "tanh(x), and 1 where x reads -1 (no hit)"}


def _transform_found(model: Any, fn: str, i: int) -> _Found | None:
    inner = _sensor_found(model, i)
    if inner is None:
        return None
    expr, _, note = inner.source.partition(" ")
    x = f"sensordata[{i}]"
    text = f"where({x} == -1, 1, tanh({x}))" if fn == "where" else f"{fn}({x})"
    meaning = f"{_TRANSFORM_WORDS[fn]}, where x is the number of {inner.unit} of: {inner.meaning}"
    return _Found(f"{text} {note}", "1", meaning, ("fn", fn, *inner.key))


def _cartesian_found(model: Any, kind: str, j: int) -> _Found:
    """Entry j of a flattened xpos-like ([n, 3]) or xmat-like ([n, 9]) array."""
    obj, what = {"xpos": ("body", "origin of body"), "xipos": ("body", "centre of mass of body"),
                 "subtree_com": ("body", "centre of mass of the subtree of body"),
                 "site_xpos": ("site", "site"), "geom_xpos": ("geom", "centre of geom"),
                 "xmat": ("body", "body"), "site_xmat": ("site", "site"), "geom_xmat": ("geom", "geom")}[kind]
    if kind.endswith("xmat"):
        i, r, c = j // 9, (j % 9) // 3, j % 3
        n = _name(model, obj, i)
        meaning = (f"cosine between {what} {n}'s {AXES[c]} axis and the world {AXES[r]} axis "
                   f"(1 = aligned, -1 = opposite)")
        return _Found(f"{kind}[{obj} {n}][{r}][{c}] ({AXES[r]}{AXES[c]})", "1", meaning, (kind, i, r, c))
    i, k = j // 3, j % 3
    n = _name(model, obj, i)
    meaning = f"world {AXES[k]} coordinate of the {what} {n}, m; 0 = world origin"
    return _Found(f"{kind}[{obj} {n}][{k}] ({AXES[k]})", "m", meaning, (kind, i, k))


# --- vector candidates -------------------------------------------------------------------------

@dataclass(frozen=True)
class _Vector:
    text: str
    unit: str
    what: str
    frame: int
    """Index (in _frames) of the frame it is attached to: its own (a site's, a geom's) or its body's."""
    body: int
    """Index of the frame of the body it moves with."""
    note: str = ""
    point: bool = False


def _frames(model: Any, states: list[_State]) -> tuple[list[tuple[str, str]], np.ndarray]:
    """Every body, site and geom frame: (source text, words) and rotation matrices [K, F, 3, 3]."""
    names = [(f"xmat[body {_name(model, 'body', b)}]", f"body {_name(model, 'body', b)}") for b in range(model.nbody)]
    names += [(f"site_xmat[site {_name(model, 'site', s)}]", f"site {_name(model, 'site', s)}")
              for s in range(model.nsite)]
    names += [(f"geom_xmat[geom {_name(model, 'geom', g)}]", f"geom {_name(model, 'geom', g)}")
              for g in range(model.ngeom)]
    mats = np.stack([np.concatenate([st.arrays[k].reshape(-1, 3, 3) for k in ("xmat", "site_xmat", "geom_xmat")])
                     for st in states])
    return names, mats


def _vectors(model: Any, states: list[_State]) -> tuple[list[_Vector], np.ndarray]:
    """Positions and velocities (3-vectors, world frame unless said) and their values [K, V, 3]."""
    vecs: list[_Vector] = []
    cols: list[tuple[str, int]] = []  # (array, start index) of each vector's values

    def add(v: _Vector, array: str, start: int) -> None:
        vecs.append(v)
        cols.append((array, start))

    nb, ns = model.nbody, model.nsite
    for b in range(nb):
        n = _name(model, "body", b)
        add(_Vector(f"xpos[body {n}]", "m", f"the origin of body {n}", b, b, point=True), "xpos", 3 * b)
        add(_Vector(f"xipos[body {n}]", "m", f"the centre of mass of body {n}", b, b, point=True), "xipos", 3 * b)
        add(_Vector(f"subtree_com[body {n}]", "m", f"the centre of mass of the subtree of body {n}", b, b,
                    point=True), "subtree_com", 3 * b)
    for s in range(ns):
        n, b = _name(model, "site", s), int(model.site_bodyid[s])
        add(_Vector(f"site_xpos[site {n}]", "m", f"site {n}", nb + s, b, point=True), "site_xpos", 3 * s)
    for g in range(model.ngeom):
        n, b = _name(model, "geom", g), int(model.geom_bodyid[g])
        add(_Vector(f"geom_xpos[geom {n}]", "m", f"the centre of geom {n}", nb + ns + g, b, point=True),
            "geom_xpos", 3 * g)
    for b in range(nb):
        n = _name(model, "body", b)
        add(_Vector(f"linvel[body {n}]", "m/s", f"the world velocity of body {n}'s origin", b, b), "linvel_body", 3 * b)
        add(_Vector(f"com_linvel[body {n}]", "m/s", f"the world velocity of body {n}'s centre of mass", b, b),
            "com_linvel", 3 * b)
        add(_Vector(f"angvel[body {n}]", "rad/s", f"the world angular velocity of body {n}", b, b), "angvel", 3 * b)
    for s in range(ns):
        n, b = _name(model, "site", s), int(model.site_bodyid[s])
        add(_Vector(f"linvel[site {n}]", "m/s", f"the world velocity of site {n}", nb + s, b), "linvel_site", 3 * s)
    for g in range(model.ngeom):
        n, b = _name(model, "geom", g), int(model.geom_bodyid[g])
        add(_Vector(f"linvel[geom {n}]", "m/s", f"the world velocity of geom {n}", nb + ns + g, b), "linvel_geom",
            3 * g)
    for j in range(model.njnt):
        kind, jn, bn = _joint_words(model, j)
        adr, b = int(model.jnt_dofadr[j]), int(model.jnt_bodyid[j])
        if kind == "free":
            add(_Vector(f"qvel[{adr}:{adr + 3}]", "m/s", f"the world velocity of body {bn}'s origin (free joint {jn})",
                        b, b, f"free joint {jn}, linear"), "qvel", adr)
            adr += 3
        if kind in ("free", "ball"):
            add(_Vector(f"qvel[{adr}:{adr + 3}]", "rad/s",
                        f"the angular velocity of body {bn} in its own axes ({kind} joint {jn})", b, b,
                        f"{kind} joint {jn}, angular"), "qvel", adr)
    for s in range(model.nsensor):
        unit = _sensor_unit(model, s)
        if int(model.sensor_dim[s]) != 3 or unit == UNKNOWN:
            continue
        obj, frame = _object(model, int(model.sensor_objtype[s]), int(model.sensor_objid[s]))
        if frame is None:
            continue
        body = frame if frame < nb else (int(model.site_bodyid[frame - nb]) if frame < nb + ns
                                         else int(model.geom_bodyid[frame - nb - ns]))
        kind, sn, adr = _sensor_name(model, s), _name(model, "sensor", s), int(model.sensor_adr[s])
        point = int(model.sensor_type[s]) in _POINT_SENSORS
        what = f"{obj} as {kind} sensor {sn} reads it" if point else f"the reading of {kind} sensor {sn} ({obj})"
        add(_Vector(f"sensordata[{adr}:{adr + 3}]", unit, what, frame, body, f"{kind} {sn}", point=point),
            "sensordata", adr)
    values = np.stack([np.stack([st.arrays[a][i:i + 3] for a, i in cols]) for st in states])
    return vecs, values


def _component(axis: int, frame: str | None) -> str:
    return f"world {AXES[axis]} component" if frame is None else f"component along {frame}'s {AXES[axis]} axis"


def _notes(*vs: _Vector) -> str:
    notes = [v.note for v in vs if v.note]
    return f" ({'; '.join(notes)})" if notes else ""


def _single(vecs: list[_Vector], frames: list[tuple[str, str]], axis: int, j: int, negated: bool) -> _Found:
    """Candidate j of the projections of every vector on every frame's axis ``axis``."""
    return _single_found(vecs[j // len(frames)], frames[j % len(frames)], axis, negated)


def _single_found(v: _Vector, frame: tuple[str, str], axis: int, negated: bool) -> _Found:
    text = f"{v.text} . {frame[0]}[:, {axis}]"
    if v.point:
        what = (f"the position of the world origin relative to {v.what}" if negated
                else f"the position of {v.what} relative to the world origin")
    else:
        what = f"minus {v.what}" if negated else v.what
    meaning = f"{_component(axis, frame[1])} of {what}, {v.unit}"
    if negated:
        text = "-" + text
    return _Found(text + _notes(v), v.unit, meaning, ("single", v.text, frame[0], axis, negated))


def _pair_found(a: _Vector, b: _Vector, frame: tuple[str, str] | None, axis: int, negated: bool) -> _Found:
    if negated:
        a, b = b, a
    diff = f"({a.text} - {b.text})"
    text = f"{diff}[{axis}]" if frame is None else f"{diff} . {frame[0]}[:, {axis}]"
    what = f"the position of {a.what} relative to {b.what}" if a.point and b.point else f"{a.what} minus {b.what}"
    meaning = f"{_component(axis, None if frame is None else frame[1])} of {what}, {a.unit}"
    return _Found(text + _notes(a, b), a.unit, meaning, ("pair", a.text, b.text, frame and frame[0], axis))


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


# --- the bundled domains' meanings -------------------------------------------------------------

def _joint_of_key(model: Any, key: tuple) -> tuple[str, str, str] | None:
    """(kind, joint name, body name) of a qpos/qvel key of a one-dof joint."""
    if len(key) == 3 and key[0] in ("qpos", "qvel") and _JOINT_KIND[int(model.jnt_type[key[1]])] in ("hinge", "slide"):
        return (key[0], model.id2name(key[1], "joint"), model.id2name(int(model.jnt_bodyid[key[1]]), "body"))
    return None


def _cartpole_meaning(model: Any, key: tuple) -> str | None:
    j = _joint_of_key(model, key)
    if j == ("qpos", "slider", "cart"):
        return ("cart position along the rail, m: 0 = the rail's centre, where the model puts the cart; "
                "+ = toward world +x (the slider's axis)")
    if j == ("qvel", "slider", "cart"):
        return "cart velocity along the rail, m/s; + = toward world +x"
    if j is not None and j[0] == "qvel":
        parent = model.id2name(int(model.body_parentid[model.name2id(j[2], "body")]), "body")
        return (f"angular velocity of hinge '{j[1]}' (pole '{j[2]}' relative to '{parent}'), rad/s, right-handed "
                "about world +y: + turns an upright pole's tip toward +x")
    if key[:1] == ("xmat",) and key[2:] == (2, 2):
        pole = model.id2name(key[1], "body")
        return (f"cosine of pole '{pole}''s angle from upright (world vertical): 1 = upright, tip straight above "
                "its hinge; -1 = hanging straight down")
    if key[:1] == ("xmat",) and key[2:] == (0, 2):
        pole = model.id2name(key[1], "body")
        return (f"sine of pole '{pole}''s angle from upright: > 0 when its tip leans toward +x (the cart's + "
                "direction), < 0 toward -x, 0 when vertical")
    return None


def _planar_joint_words(model: Any, jid: int) -> str:
    """What a positive angle of a hinge about +-y does, for the planar walker and cheetah."""
    y = float(model.jnt_axis[jid][1])
    if y > 0:
        return "right-handed about +y: + moves what is below the joint backward (-x) and what is ahead of it down"
    return "right-handed about -y: + moves what is below the joint forward (+x) and what is ahead of it up"


def _walker_meaning(model: Any, key: tuple) -> str | None:
    j = _joint_of_key(model, key)
    if key[:1] == ("xmat",) and key[2:] in ((0, 0), (0, 2)):
        body = model.id2name(key[1], "body")
        if key[2:] == (0, 0):
            return (f"cosine of body '{body}''s pitch, its rotation about world +y from the standing reference "
                    "pose: 1 = as in that pose, -1 = upside down")
        return (f"sine of body '{body}''s pitch, its rotation about world +y from the standing reference pose: "
                "> 0 when its z axis (pointing up in that pose) leans forward, toward +x (the walking direction); "
                "< 0 leaning back")
    if key == ("xpos", model.name2id("torso", "body"), 2):
        height = _num(model.body_pos[model.name2id("torso", "body")][2])
        return (f"height of the torso's centre (body 'torso' origin) above the floor plane (world z = 0), m; "
                f"{height} in the standing reference pose")
    if j == ("qvel", "rootz", "torso"):
        return "vertical velocity of the torso, m/s; + = up"
    if j == ("qvel", "rootx", "torso"):
        return "forward velocity of the torso, m/s; + = toward +x, the walking direction"
    if j == ("qvel", "rooty", "torso"):
        return "pitch rate of the torso, rad/s; + = tilting forward (its top toward +x)"
    if j is not None and j[0] == "qvel":
        parent = model.id2name(int(model.body_parentid[model.name2id(j[2], "body")]), "body")
        return (f"angular velocity of joint '{j[1]}' (body '{j[2]}' relative to '{parent}'), rad/s; "
                f"{_planar_joint_words(model, key[1])}")
    return None


def _cheetah_meaning(model: Any, key: tuple) -> str | None:
    j = _joint_of_key(model, key)
    if j is None:
        return None
    torso = model.name2id("torso", "body")
    if j == ("qpos", "rootz", "torso"):
        return (f"height of the torso above its reference pose (its origin {_num(model.body_pos[torso][2])} m above "
                "the ground plane at z = 0), m; + = up")
    if j == ("qpos", "rooty", "torso"):
        return "pitch of the torso, rad; 0 = level as in the reference pose; + = nose (the +x end) down, tail up"
    if j == ("qvel", "rootx", "torso"):
        return "forward velocity of the torso, m/s; + = toward +x, the running direction"
    if j == ("qvel", "rootz", "torso"):
        return "vertical velocity of the torso, m/s; + = up"
    if j == ("qvel", "rooty", "torso"):
        return "pitch rate of the torso, rad/s; + = nose (the +x end) going down"
    parent = model.id2name(int(model.body_parentid[model.name2id(j[2], "body")]), "body")
    what = "angle" if j[0] == "qpos" else "angular velocity"
    unit = "rad; 0 = the reference pose" if j[0] == "qpos" else "rad/s"
    return f"{what} of joint '{j[1]}' (body '{j[2]}' relative to '{parent}'), {unit}; {_planar_joint_words(model, key[1])}"


DOMAIN_MEANINGS: dict[str, Callable[[Any, tuple], str | None]] = {
    "cartpole": _cartpole_meaning,
    "walker": _walker_meaning,
    "cheetah": _cheetah_meaning,
}
"""Hand-written meanings (the physical convention) for the domains of the bundled examples."""


# --- actions -----------------------------------------------------------------------------------

def _tendon_joints(model: Any, t: int) -> list[tuple[int, float]] | None:
    """(joint id, coefficient) of a fixed tendon, or None for a spatial one."""
    adr, num = int(model.tendon_adr[t]), int(model.tendon_num[t])
    wraps = range(adr, adr + num)
    if not all(int(model.wrap_type[w]) == mujoco.mjtWrap.mjWRAP_JOINT for w in wraps):
        return None
    return [(int(model.wrap_objid[w]), float(model.wrap_prm[w])) for w in wraps]


def _tendon_unit(model: Any, t: int) -> str:
    """A tendon's length unit: m (spatial, or fixed on slide joints), rad (fixed on hinges), else unknown."""
    joints = _tendon_joints(model, t)
    if joints is None:
        return "m"
    kinds = {_JOINT_KIND[int(model.jnt_type[j])] for j, _ in joints}
    return {frozenset({"slide"}): "m", frozenset({"hinge"}): "rad"}.get(frozenset(kinds), UNKNOWN)


_FORCE_OF_LENGTH = {"m": "N", "rad": "N*m"}


def _transmission(model: Any, a: int, redrawn: bool) -> tuple[str, str, str]:
    """(words, length unit, force unit) of actuator a's transmission."""
    trn, tid = int(model.actuator_trntype[a]), int(model.actuator_trnid[a][0])
    if trn == mujoco.mjtTrn.mjTRN_JOINT:
        kind, jn, _ = _joint_words(model, tid)
        return f"{kind} joint {jn}", _JOINT_POS_UNIT.get(kind, UNKNOWN), _JOINT_FORCE_UNIT.get(kind, UNKNOWN)
    if trn == mujoco.mjtTrn.mjTRN_TENDON:
        tn, joints, unit = _name(model, "tendon", tid), _tendon_joints(model, tid), _tendon_unit(model, tid)
        if joints is None:
            return f"spatial tendon {tn} (length L)", unit, _FORCE_OF_LENGTH.get(unit, UNKNOWN)
        names = [_name(model, "joint", j) for j, _ in joints]
        if redrawn:
            words = (f"fixed tendon {tn} (length L = sum of coef * q of joints {', '.join(names)}; the task "
                     "redraws the coefficients every episode)")
        else:
            terms = [f"{_num(c)}*q[{n}]" for n, (_, c) in zip(names, joints)]
            if len(terms) > 3:
                terms = terms[:2] + [f"... ({len(terms)} joints)"]
            words = f"fixed tendon {tn} (length L = {' + '.join(terms)})"
        return words, unit, _FORCE_OF_LENGTH.get(unit, UNKNOWN)
    kind = mujoco.mjtTrn(trn).name[len("mjTRN_"):].lower()
    return f"{kind} transmission #{tid}", UNKNOWN, UNKNOWN


def _actuator(model: Any, a: int, redrawn: set[str]) -> Actuator:
    an = _name(model, "actuator", a)
    tendon_redrawn = (int(model.actuator_trntype[a]) == mujoco.mjtTrn.mjTRN_TENDON and "wrap_prm" in redrawn)
    trn, length_unit, force_unit = _transmission(model, a, tendon_redrawn)
    gain, bias = int(model.actuator_gaintype[a]), int(model.actuator_biastype[a])
    gp, bp, dyn = model.actuator_gainprm[a], model.actuator_biasprm[a], int(model.actuator_dyntype[a])
    gear = float(model.actuator_gear[a][0])
    one_dof = int(model.actuator_trntype[a]) in (mujoco.mjtTrn.mjTRN_JOINT, mujoco.mjtTrn.mjTRN_TENDON)
    clamp = ""
    if model.actuator_ctrllimited[a]:
        lo, hi = model.actuator_ctrlrange[a]
        clamp = f"; action clamped to [{_num(lo)}, {_num(hi)}]"
    if model.actuator_forcelimited[a]:
        lo, hi = model.actuator_forcerange[a]
        clamp += f"; actuator force clamped to [{_num(lo)}, {_num(hi)}]"
    changed = sorted(k for k in redrawn if k.startswith("actuator_"))
    if changed:
        clamp += f"; the task redraws {', '.join(changed)} every episode"
    filtered = dyn in (mujoco.mjtDyn.mjDYN_FILTER, mujoco.mjtDyn.mjDYN_FILTEREXACT)
    tau = _num(model.actuator_dynprm[a][0])
    through = f", filtered (act follows the action with time constant {tau} s)" if filtered else ""
    inp = "act" if filtered else "action"
    fixed, no_bias, affine = (gain == mujoco.mjtGain.mjGAIN_FIXED, bias == mujoco.mjtBias.mjBIAS_NONE,
                              bias == mujoco.mjtBias.mjBIAS_AFFINE)
    known_dyn = dyn == mujoco.mjtDyn.mjDYN_NONE or filtered
    if fixed and no_bias and known_dyn and one_dof and force_unit != UNKNOWN and not changed:
        per_unit = float(gp[0]) * gear
        per = "per unit act, so per unit action once the filter has settled" if filtered else "per unit action"
        force = ("tendon force (each joint gets its coefficient times it)"
                 if int(model.actuator_trntype[a]) == mujoco.mjtTrn.mjTRN_TENDON else "force")
        drives = (f"motor {an} on {trn}, gear {_num(gear)}, gain {_num(gp[0])}{through}: {force} = "
                  f"{_num(per_unit)} {force_unit} {per}{clamp}")
        return Actuator(unit="1", drives=drives, force_per_unit=per_unit, force_unit=force_unit)
    kp, kv = float(gp[0]), -float(bp[2]) + 0.0
    sym = "q" if int(model.actuator_trntype[a]) == mujoco.mjtTrn.mjTRN_JOINT else "L"
    length = f"{_num(gear)} * {sym}" if gear != 1 else sym
    if fixed and affine and known_dyn and one_dof and kp != 0 and bp[0] == 0 and length_unit != UNKNOWN:
        if bp[1] == -kp:
            damping = f" - {_num(kv)} * d({length})/dt" if kv else ""
            drives = (f"position servo {an} on {trn}, gear {_num(gear)}{through}: force = {_num(kp)} * ({inp} - "
                      f"{length}){damping}, in {force_unit}; the action is the target of {length}, in "
                      f"{length_unit}{clamp}")
            return Actuator(unit=length_unit, drives=drives, force_per_unit=None, force_unit=UNKNOWN)
        if bp[1] == 0 and kv == kp:
            drives = (f"velocity servo {an} on {trn}, gear {_num(gear)}{through}: force = {_num(kv)} * ({inp} - "
                      f"d({length})/dt), in {force_unit}; the action is the target of d({length})/dt, in "
                      f"{length_unit}/s{clamp}")
            return Actuator(unit=length_unit + "/s", drives=drives, force_per_unit=None, force_unit=UNKNOWN)
    kinds = ", ".join(f"{e.__name__[3:].lower()} {e(v).name.split('_', 1)[1].lower()}"
                      for e, v in ((mujoco.mjtDyn, dyn), (mujoco.mjtGain, gain), (mujoco.mjtBias, bias)))
    drives = f"actuator {an} on {trn}, gear {_num(gear)}, {kinds}: its action's unit is not derived{clamp}"
    return Actuator(unit=UNKNOWN, drives=drives, force_per_unit=None, force_unit=UNKNOWN)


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
