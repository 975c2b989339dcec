"""The candidates sim.contract matches every observation element against: scalar ones (a joint's
position or velocity, an actuator's activation, a sensor, a transform of one) and vector ones
(Cartesian positions, orientations and velocities, in the world or a body's frame), each with the
words that describe it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from hcexport.sensors import UNKNOWN, Actuator
from hcexport.sim.mjmodel import (
    _JOINT_KIND,
    _JOINT_POS_UNIT,
    _JOINT_VEL_UNIT,
    _O,
    _S,
    AXES,
    _Found,
    _joint_of,
    _joint_words,
    _name,
    _num,
    _State,
    _tendon_unit,
    _vec,
)

# --- scalar candidates -------------------------------------------------------------------------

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
