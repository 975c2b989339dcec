"""What sim.contract reads off a MuJoCo model: names, numbers and units of its joints, sensors and
objects (``_name``, ``_num``), what a matched candidate is (``_Found``), and the random physics
states every element is matched in (``_states``, ``_each_state``: seeded, deterministic)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from hcexport.sensors import UNKNOWN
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


def _joint_of(index: int, adr: np.ndarray) -> tuple[int, int]:
    """The joint whose entries start at ``adr`` (jnt_qposadr or jnt_dofadr, ascending) that
    entry ``index`` belongs to, and the offset in it."""
    j = int(np.searchsorted(adr, index, side="right") - 1)
    return j, index - int(adr[j])


def _joint_words(model: Any, j: int) -> tuple[str, str, str]:
    kind = _JOINT_KIND[int(model.jnt_type[j])]
    return kind, _name(model, "joint", j), _name(model, "body", int(model.jnt_bodyid[j]))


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
