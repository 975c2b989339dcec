"""The sensor contract (hcexport.sim.contract.derive) checked against the physics.

The checks are functions that return the problems they find, so each is applied both to the
derived contract (no problems) and to planted-bad copies of it, which it must catch: a wrong
source index, a flipped sign, a wrong unit, a unit without a source, a meaning with the wrong
sign convention, a wrong force per unit action, a wrong control period.

The source notation is evaluated here by its own parser (the notation is documented in
hcexport/sim/contract.py), and units follow from the source kind by the rules below, not by
asking the module under test.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import re

import mujoco
import numpy as np
import pytest
from dm_control import suite

from hcexport.errors import BadInput
from hcexport.sensors import UNKNOWN, SensorContract
from hcexport.sim import contract, envs

BUNDLED = ("cartpole_swingup", "walker_walk", "cheetah_run")
TOL = 1e-9

_J = mujoco.mjtJoint
_NAME = r"'[^']*'|#\d+"
_OBJ = rf"(body|site|geom) ({_NAME})"
SENSOR_UNITS = {
    "touch": "N", "accelerometer": "m/s^2", "velocimeter": "m/s", "gyro": "rad/s", "force": "N", "torque": "N*m",
    "rangefinder": "m", "framepos": "m", "framequat": "1", "framexaxis": "1", "frameyaxis": "1", "framezaxis": "1",
    "framelinvel": "m/s", "frameangvel": "rad/s", "framelinacc": "m/s^2", "frameangacc": "rad/s^2",
    "subtreecom": "m", "subtreelinvel": "m/s", "subtreeangmom": "kg*m^2/s", "ballquat": "1", "ballangvel": "rad/s",
    "clock": "s",
}
"""The unit of each mjtSensor type's reading (MuJoCo's documentation); joint sensors below."""


# --- the source notation, evaluated independently ------------------------------------------------

def _id(model, kind: str, name: str) -> int:
    i = int(name[1:]) if name.startswith("#") else int(mujoco.mj_name2id(model.ptr, getattr(
        mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name[1:-1]))
    if i < 0:
        raise ValueError(f"no {kind} {name}")
    return i


def _joint_at(model, index: int, adr) -> tuple[int, int]:
    j = max(j for j in range(model.njnt) if adr[j] <= index)
    return j, index - int(adr[j])


def _dof_unit(model, index: int, space: str) -> str:
    j, off = _joint_at(model, index, model.jnt_qposadr if space == "qpos" else model.jnt_dofadr)
    kind = int(model.jnt_type[j])
    pos = space == "qpos"
    if kind == _J.mjJNT_HINGE:
        return "rad" if pos else "rad/s"
    if kind == _J.mjJNT_SLIDE:
        return "m" if pos else "m/s"
    if kind == _J.mjJNT_FREE:
        return ("m" if off < 3 else "1") if pos else ("m/s" if off < 3 else "rad/s")
    return "1" if pos else "rad/s"


def _sensor_unit(model, s: int) -> str:
    kind = mujoco.mjtSensor(int(model.sensor_type[s])).name[len("mjSENS_"):].lower()
    if kind in ("jointpos", "jointvel"):
        j = int(model.sensor_objid[s])
        return _dof_unit(model, int(model.jnt_qposadr[j] if kind == "jointpos" else model.jnt_dofadr[j]),
                         "qpos" if kind == "jointpos" else "qvel")
    return SENSOR_UNITS.get(kind, UNKNOWN)


def _sensor_at(model, index: int) -> int:
    return max(s for s in range(model.nsensor) if model.sensor_adr[s] <= index)


def _act_unit(model, index: int, actions) -> str:
    a = next(a for a in range(model.nu) if model.actuator_actadr[a] <= index < model.actuator_actadr[a]
             + model.actuator_actnum[a])
    if int(model.actuator_dyntype[a]) in (mujoco.mjtDyn.mjDYN_FILTER, mujoco.mjtDyn.mjDYN_FILTEREXACT):
        return actions[a].unit  # a filter's state is its action, delayed
    return UNKNOWN


def _vector(expr: str, physics) -> tuple[np.ndarray, str]:
    m, d = physics.model, physics.data
    if r := re.fullmatch(r"(qvel|sensordata)\[(\d+):(\d+)\]", expr):
        a, b = int(r[2]), int(r[3])
        if b - a != 3:
            raise ValueError(f"{expr} is not a 3-vector")
        if r[1] == "qvel":
            j, off = _joint_at(m, a, m.jnt_dofadr)
            free, ball = int(m.jnt_type[j]) == _J.mjJNT_FREE, int(m.jnt_type[j]) == _J.mjJNT_BALL
            unit = "m/s" if free and off == 0 else "rad/s" if (free and off == 3) or (ball and off == 0) else UNKNOWN
        else:
            s = _sensor_at(m, a)
            unit = _sensor_unit(m, s) if m.sensor_adr[s] == a and m.sensor_dim[s] == 3 else UNKNOWN
        return np.array(getattr(d, r[1])[a:b]), unit
    r = re.fullmatch(rf"(\w+)\[{_OBJ}\]", expr)
    if r is None:
        raise ValueError(f"{expr!r} is not a vector")
    field, kind, i = r[1], r[2], _id(m, r[2], r[3])
    positions = {"xpos": "body", "xipos": "body", "subtree_com": "body", "site_xpos": "site", "geom_xpos": "geom"}
    if positions.get(field) == kind:
        return np.array(getattr(d, field)[i]), "m"
    objtype = {("linvel", "body"): mujoco.mjtObj.mjOBJ_XBODY, ("angvel", "body"): mujoco.mjtObj.mjOBJ_XBODY,
               ("com_linvel", "body"): mujoco.mjtObj.mjOBJ_BODY, ("linvel", "site"): mujoco.mjtObj.mjOBJ_SITE,
               ("linvel", "geom"): mujoco.mjtObj.mjOBJ_GEOM}[(field, kind)]
    v = np.zeros(6)
    mujoco.mj_objectVelocity(m.ptr, d.ptr, objtype, i, v, 0)  # (angular, linear), world frame
    return (v[:3], "rad/s") if field == "angvel" else (v[3:], "m/s")


def _frame(expr: str, physics) -> np.ndarray:
    r = re.fullmatch(rf"(xmat|site_xmat|geom_xmat)\[{_OBJ}\]", expr)
    if r is None or {"xmat": "body", "site_xmat": "site", "geom_xmat": "geom"}[r[1]] != r[2]:
        raise ValueError(f"{expr!r} is not a frame")
    return np.array(getattr(physics.data, r[1])[_id(physics.model, r[2], r[3])]).reshape(3, 3)


def _scalar(expr: str, physics, actions) -> tuple[float, str]:
    m, d = physics.model, physics.data
    if expr.startswith("-"):
        v, unit = _scalar(expr[1:], physics, actions)
        return -v, unit
    if r := re.fullmatch(r"where\((.+) == -1, 1, tanh\((.+)\)\)", expr):
        if r[1] != r[2]:
            raise ValueError(f"{expr!r}: two different arguments")
        x, unit = _scalar(r[1], physics, actions)
        return (1.0 if x == -1 else float(np.tanh(x))), "1" if unit != UNKNOWN else UNKNOWN
    if r := re.fullmatch(r"(log1p|arcsinh|tanh)\((.+)\)", expr):
        x, unit = _scalar(r[2], physics, actions)
        return float(getattr(np, r[1])(x)), "1" if unit != UNKNOWN else UNKNOWN
    if r := re.fullmatch(r"(sin|cos)\(qpos\[(\d+)\]\)", expr):
        i = int(r[2])
        j, _ = _joint_at(m, i, m.jnt_qposadr)
        unit = "1" if int(m.jnt_type[j]) == _J.mjJNT_HINGE else UNKNOWN
        return float(getattr(np, r[1])(d.qpos[i])), unit
    if r := re.fullmatch(r"qfrc_constraint\[(\d+)\]", expr):
        i = int(r[1])
        j, _ = _joint_at(m, i, m.jnt_dofadr)
        unit = {int(_J.mjJNT_SLIDE): "N", int(_J.mjJNT_HINGE): "N*m"}.get(int(m.jnt_type[j]), UNKNOWN)
        return float(d.qfrc_constraint[i]), unit
    if r := re.fullmatch(r"(qpos|qvel|act|sensordata)\[(\d+)\]", expr):
        i = int(r[2])
        value = float(getattr(d, r[1])[i])
        if r[1] in ("qpos", "qvel"):
            return value, _dof_unit(m, i, r[1])
        if r[1] == "act":
            return value, _act_unit(m, i, actions)
        return value, _sensor_unit(m, _sensor_at(m, i))
    if r := re.fullmatch(rf"(xpos|xipos|subtree_com|site_xpos|geom_xpos)\[{_OBJ}\]\[([0-2])\]", expr):
        v, unit = _vector(f"{r[1]}[{r[2]} {r[3]}]", physics)
        return float(v[int(r[4])]), unit
    if r := re.fullmatch(rf"((?:site_|geom_)?xmat\[{_OBJ}\])\[([0-2])\]\[([0-2])\]", expr):
        return float(_frame(r[1], physics)[int(r[4]), int(r[5])]), "1"
    if r := re.fullmatch(r"\((.+) - (.+)\)\[([0-2])\]", expr):
        (a, ua), (b, ub) = _vector(r[1], physics), _vector(r[2], physics)
        return float(a[int(r[3])] - b[int(r[3])]), ua if ua == ub else UNKNOWN
    if r := re.fullmatch(r"\((.+) - (.+)\) \. (.+)\[:, ([0-2])\]", expr):
        (a, ua), (b, ub) = _vector(r[1], physics), _vector(r[2], physics)
        return float((a - b) @ _frame(r[3], physics)[:, int(r[4])]), ua if ua == ub else UNKNOWN
    if r := re.fullmatch(r"(.+) \. (.+)\[:, ([0-2])\]", expr):
        a, unit = _vector(r[1], physics)
        return float(a @ _frame(r[2], physics)[:, int(r[3])]), unit
    raise ValueError(f"{expr!r} is not in the source notation")


def evaluate(source: str, physics, actions) -> tuple[float, str]:
    """The value of a contract source in the physics' current state, and the unit its kind implies."""
    expr = re.fullmatch(r"(.*?)(?: \([^()]*\))?", source)[1]
    return _scalar(expr, physics, actions)


# --- states ---------------------------------------------------------------------------------------

def random_state(name: str, env, seed: int) -> np.ndarray:
    """A new random state (the task reset unless it needs GL; random joints, velocities,
    activations; random sensor readings) and the observation the task gives in it."""
    rng = np.random.default_rng(seed)
    physics = env.physics
    m, d = physics.model, physics.data
    if name not in envs.NEEDS_GL:
        env.reset()
    qpos = np.array(m.qpos0)
    for j in range(m.njnt):
        adr, kind = int(m.jnt_qposadr[j]), int(m.jnt_type[j])
        lo, hi = m.jnt_range[j]
        if kind in (_J.mjJNT_HINGE, _J.mjJNT_SLIDE):
            qpos[adr] = rng.uniform(lo, hi) if lo < hi else qpos[adr] + rng.uniform(-0.7, 0.7)
        else:
            if kind == _J.mjJNT_FREE:
                qpos[adr:adr + 3] += rng.normal(0, 0.3, 3)
                adr += 3
            q = rng.normal(size=4)
            qpos[adr:adr + 4] = q / np.linalg.norm(q)
    d.qpos[:] = qpos
    d.qvel[:] = rng.normal(0, 0.5, m.nv)
    d.act[:] = rng.uniform(-0.5, 0.5, m.na)
    d.ctrl[:] = rng.uniform(-1, 1, m.nu)
    mujoco.mj_forward(m.ptr, d.ptr)
    d.sensordata[:] = rng.uniform(0.0, 3.0, m.nsensordata)
    for s in range(m.nsensor):
        if int(m.sensor_type[s]) == mujoco.mjtSensor.mjSENS_RANGEFINDER and s % 2:
            d.sensordata[m.sensor_adr[s]] = -1.0
    return envs.flatten(env.task.get_observation(physics), tuple(env.observation_spec()))


def load(name: str, seed: int = 99):
    domain, task = envs.resolve(name)
    if domain == "gym":
        return envs.load(name, seed)  # Gymnasium's task behind dm_control's interface
    return suite.load(domain, task, task_kwargs={"random": seed})


# --- the checks -----------------------------------------------------------------------------------

ACTION_UNITS = {"1", "m", "rad", "m/s", "rad/s", UNKNOWN}


def feature_problems(c: SensorContract, physics, obs: np.ndarray) -> list[str]:
    """Every feature with a unit has a source that reproduces its observation element in this
    state and implies that unit; a feature without one is unknown in unit and source alike."""
    problems = []
    if len(c.features) != len(obs):
        return [f"{len(c.features)} features for {len(obs)} observation elements"]
    for i, (f, x) in enumerate(zip(c.features, obs)):
        if f.unit == UNKNOWN or f.source == UNKNOWN:
            if (f.unit, f.source) != (UNKNOWN, UNKNOWN):
                problems.append(f"[{i}] unit {f.unit!r} with source {f.source!r}: both are derived or both unknown")
            continue
        try:
            value, unit = evaluate(f.source, physics, c.actions)
        except (ValueError, KeyError, IndexError, TypeError) as e:
            problems.append(f"[{i}] source {f.source!r} cannot be evaluated: {e}")
            continue
        if unit != f.unit:
            problems.append(f"[{i}] unit {f.unit!r}, but source {f.source!r} is in {unit!r}")
        if not abs(value - x) <= TOL * (1 + abs(x)):
            problems.append(f"[{i}] source {f.source!r} gives {value!r}, the observation is {x!r}")
    return problems


def action_problems(c: SensorContract, physics) -> list[str]:
    """Units are from the known set; a constant force per unit action is what MuJoCo applies:
    one unit of action (and of activation, for a filtered actuator) at rest gives that force on
    the joint, or on each joint of a fixed tendon times its coefficient, in the unit of the joint."""
    m, d = physics.model, physics.data
    problems = []
    if len(c.actions) != m.nu:
        return [f"{len(c.actions)} actions for {m.nu} actuators"]
    for a, act in enumerate(c.actions):
        if act.unit not in ACTION_UNITS:
            problems.append(f"action [{a}] unit {act.unit!r}")
        if act.force_per_unit is None:
            if act.force_unit != UNKNOWN:
                problems.append(f"action [{a}] has force unit {act.force_unit!r} and no force per unit")
            continue
        d.qvel[:] = 0
        d.ctrl[:] = 0
        d.act[:] = 0
        d.ctrl[a] = 1.0
        if m.actuator_actnum[a]:
            d.act[m.actuator_actadr[a]] = 1.0
        mujoco.mj_forward(m.ptr, d.ptr)
        tid = int(m.actuator_trnid[a][0])
        expected = np.zeros(m.nv)
        if int(m.actuator_trntype[a]) == mujoco.mjtTrn.mjTRN_JOINT:
            joints = [(tid, 1.0)]
        else:
            adr = int(m.tendon_adr[tid])
            joints = [(int(m.wrap_objid[w]), float(m.wrap_prm[w])) for w in range(adr, adr + int(m.tendon_num[tid]))]
        for j, coef in joints:
            expected[m.jnt_dofadr[j]] += coef * act.force_per_unit
        if not np.allclose(d.qfrc_actuator, expected, rtol=1e-9, atol=1e-12):
            problems.append(f"action [{a}]: 1 unit gives qfrc_actuator {d.qfrc_actuator[np.abs(expected) > 0]}, "
                            f"the contract says {act.force_per_unit}")
        kinds = {int(m.jnt_type[j]) for j, _ in joints}
        unit = {frozenset({_J.mjJNT_SLIDE}): "N", frozenset({_J.mjJNT_HINGE}): "N*m"}.get(frozenset(kinds))
        if act.force_unit != unit:
            problems.append(f"action [{a}] force unit {act.force_unit!r}, the joints make it {unit!r}")
    return problems


def timing_problems(c: SensorContract, env) -> list[str]:
    """One env.step advances physics time by the control period, in whole physics steps."""
    env.reset()
    t0 = env.physics.data.time
    env.step(np.zeros(env.action_spec().shape))
    dt = env.physics.data.time - t0
    problems = []
    if abs(dt - c.control_period_s) > 1e-9:
        problems.append(f"one step takes {dt} s, the contract says {c.control_period_s}")
    if c.physics_timestep_s != env.physics.model.opt.timestep:
        problems.append(f"physics timestep {c.physics_timestep_s}, the model's is {env.physics.model.opt.timestep}")
    if round(dt / env.physics.model.opt.timestep) != c.physics_steps_per_control:
        problems.append(f"{dt / env.physics.model.opt.timestep} physics steps per control, the contract says "
                        f"{c.physics_steps_per_control}")
    return problems


# What each bundled feature must mean, checked physically: (unit, phrases its meaning must hold,
# the value the physics gives for it, computed here from positions and joint angles, not from
# the source). ``P`` is a view of the physics in the known state.

class P:
    def __init__(self, physics):
        self.physics, self.m, self.d = physics, physics.model, physics.data

    def body(self, name):
        return self.m.name2id(name, "body")

    def q(self, joint):
        return float(self.d.qpos[self.m.jnt_qposadr[self.m.name2id(joint, "joint")]])

    def v(self, joint):
        return float(self.d.qvel[self.m.jnt_dofadr[self.m.name2id(joint, "joint")]])

    def pitch(self, body):
        """A planar body's rotation about world +y from its pose in the model, measured from
        positions alone: where a point fixed on it (a geom, its joint's anchor, a child's joint
        anchor, off its origin) is now, against where the model puts it. Positive turns its +z
        end toward +x and its +x end down."""
        m, d, b = self.m, self.d, self.body(body)
        points = [(m.geom_pos[g], d.geom_xpos[g]) for g in range(m.ngeom) if m.geom_bodyid[g] == b]
        points += [(m.jnt_pos[j], d.xanchor[j]) for j in range(m.njnt) if m.jnt_bodyid[j] == b]
        for j in range(m.njnt):
            child = int(m.jnt_bodyid[j])
            if m.body_parentid[child] == b and child != b:
                assert np.array_equal(m.body_quat[child], [1, 0, 0, 0])  # the anchor's place in b is then this
                points.append((m.body_pos[child] + m.jnt_pos[j], d.xanchor[j]))
        local, world = next((o, w) for o, w in points if np.hypot(o[0], o[2]) > 0.05)
        off = world - d.xpos[b]
        return float(np.arctan2(local[2], local[0]) - np.arctan2(off[2], off[0]))


def _pole_tip(p: P, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Pole k's hinge and tip in the world (the ends of its capsule, centred on its geom)."""
    hinge = p.d.xpos[p.body(f"pole_{k}")]
    return hinge, hinge + 2 * (p.d.geom_xpos[p.m.name2id(f"pole_{k}", "geom")] - hinge)


def _lean(p: P, k: int) -> tuple[float, float]:
    """(cos, sin) of pole k's angle from upright, from where its tip is: sin > 0 toward +x."""
    hinge, tip = _pole_tip(p, k)
    u = (tip - hinge) / np.linalg.norm(tip - hinge)
    return float(u[2]), float(u[0])


def _rail_centre(p: P) -> float:
    return float(np.mean([p.d.geom_xpos[p.m.name2id(g, "geom")][0] for g in ("rail1", "rail2")]))


CARTPOLE = {
    0: ("m", ["0 = the rail's centre", "+ = toward world +x"],
        lambda p: p.d.xpos[p.body("cart")][0] - _rail_centre(p)),
    1: ("1", ["1 = upright", "-1 = hanging straight down"], lambda p: _lean(p, 1)[0]),
    2: ("1", ["> 0 when its tip leans toward +x"], lambda p: _lean(p, 1)[1]),
    3: ("m/s", ["+ = toward world +x"], lambda p: p.v("slider")),
    4: ("rad/s", ["+ turns an upright pole's tip toward +x"], lambda p: p.v("hinge_1")),
}


def _walker_claims():
    bodies = ["torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot"]
    claims = {}
    for n, b in enumerate(bodies):
        claims[2 * n] = ("1", ["cosine", "1 = as in that pose"], lambda p, b=b: np.cos(p.pitch(b)))
        claims[2 * n + 1] = ("1", ["leans forward, toward +x"], lambda p, b=b: np.sin(p.pitch(b)))
    claims[14] = ("m", ["above the floor plane (world z = 0)"],
                  lambda p: p.d.xpos[p.body("torso")][2] - p.d.geom_xpos[p.m.name2id("floor", "geom")][2])
    for n, j in enumerate(["rootz", "rootx", "rooty", "right_hip", "right_knee", "right_ankle", "left_hip",
                           "left_knee", "left_ankle"]):
        phrase = {"rootz": "+ = up", "rootx": "+ = toward +x", "rooty": "+ = tilting forward"}.get(
            j, "+ moves what is below the joint forward (+x) and what is ahead of it up")
        claims[15 + n] = ("m/s" if j in ("rootz", "rootx") else "rad/s", [phrase], lambda p, j=j: p.v(j))
    return claims


def _cheetah_claims():
    joints = ["rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    down = "+ moves what is below the joint backward (-x) and what is ahead of it down"
    claims = {0: ("m", ["+ = up"], lambda p: p.d.xpos[p.body("torso")][2] - p.m.body_pos[p.body("torso")][2]),
              1: ("rad", ["+ = nose (the +x end) down"], lambda p: p.pitch("torso"))}
    for n, j in enumerate(joints[2:]):
        claims[2 + n] = ("rad", [down], lambda p, j=j: p.q(j))
    for n, j in enumerate(["rootx", *joints]):
        phrase = {"rootx": "+ = toward +x", "rootz": "+ = up", "rooty": "+ = nose (the +x end) going down"}.get(j, down)
        claims[8 + n] = ("m/s" if j in ("rootx", "rootz") else "rad/s", [phrase], lambda p, j=j: p.v(j))
    return claims


CLAIMS = {"cartpole_swingup": CARTPOLE, "walker_walk": _walker_claims(), "cheetah_run": _cheetah_claims()}
KNOWN_STATES = {
    "cartpole_swingup": {"slider": (0.3, 0.5), "hinge_1": (0.2, -0.7)},
    "walker_walk": {"rootz": (0.05, 0.3), "rootx": (0.4, 1.1), "rooty": (0.1, -0.4), "right_hip": (0.3, 0.6),
                    "right_knee": (-0.5, 0.2), "right_ankle": (0.2, -0.3), "left_hip": (-0.2, 0.5),
                    "left_knee": (-0.3, -0.6), "left_ankle": (-0.1, 0.8)},
    "cheetah_run": {"rootx": (0.2, 1.5), "rootz": (0.05, -0.2), "rooty": (0.1, 0.3), "bthigh": (0.2, 0.4),
                    "bshin": (-0.3, -0.5), "bfoot": (0.4, 0.6), "fthigh": (-0.2, 0.7), "fshin": (0.3, -0.8),
                    "ffoot": (-0.1, 0.9)},
}
"""joint: (qpos, qvel) of the known state each bundled task is checked in."""


def set_known_state(name: str, env) -> np.ndarray:
    physics = env.physics
    env.reset()
    with physics.reset_context():
        physics.data.qpos[:] = physics.model.qpos0
        physics.data.qvel[:] = 0
        for joint, (q, v) in KNOWN_STATES[name].items():
            physics.named.data.qpos[joint] = q
            physics.named.data.qvel[joint] = v
    return envs.flatten(env.task.get_observation(physics), tuple(env.observation_spec()))


def joint_sign_problems(c: SensorContract, env) -> list[str]:
    """A hinge's meaning says where a positive rotation moves things; check it by turning only
    that joint, at +1 rad/s from the model's pose, and reading the angular velocity w of its body:
    a point below the joint moves along x by (w x -z)[0], one ahead of it along z by (w x x)[2],
    one above it along x by (w x z)[0]."""
    physics = env.physics
    m, d = physics.model, physics.data
    problems = []
    for i, f in enumerate(c.features):
        r = re.match(r"q(?:pos|vel)\[\d+\] \(hinge joint '(\w+)'\)", f.source)
        if r is None:
            continue
        j = m.name2id(r[1], "joint")
        with physics.reset_context():
            d.qpos[:] = m.qpos0
            d.qvel[:] = 0
            d.qvel[m.jnt_dofadr[j]] = 1.0
        v = np.zeros(6)
        mujoco.mj_objectVelocity(m.ptr, d.ptr, mujoco.mjtObj.mjOBJ_XBODY, int(m.jnt_bodyid[j]), v, 0)
        w = v[:3]
        below, ahead, above = np.cross(w, [0, 0, -1])[0], np.cross(w, [1, 0, 0])[2], np.cross(w, [0, 0, 1])[0]
        says = {"what is below the joint forward (+x) and what is ahead of it up": below > 0 and ahead > 0,
                "what is below the joint backward (-x) and what is ahead of it down": below < 0 and ahead < 0,
                "tilting forward (its top toward +x)": above > 0, "turns an upright pole's tip toward +x": above > 0,
                "nose (the +x end)": ahead < 0}
        claimed = [phrase for phrase in says if phrase in f.meaning]
        if not claimed:
            problems.append(f"[{i}] meaning {f.meaning!r} states no direction for joint {r[1]!r}")
        for phrase in claimed:
            if not says[phrase]:
                problems.append(f"[{i}] meaning says {phrase!r}, but a positive rotation of {r[1]!r} moves a point "
                                f"below it along x by {below:+.3g}, ahead of it along z by {ahead:+.3g}")
    return problems


def bundled_problems(name: str, c: SensorContract, env) -> list[str]:
    """In a known state: each feature's value is what its source gives and what the physics says
    its meaning is; its unit is the physical one; the signs its meaning states hold."""
    obs = set_known_state(name, env)
    problems = feature_problems(c, env.physics, obs)
    p = P(env.physics)
    for i, (unit, phrases, physical) in CLAIMS[name].items():
        f = c.features[i]
        if f.unit != unit:
            problems.append(f"[{i}] unit {f.unit!r}, expected {unit!r}")
        for phrase in phrases:
            if phrase not in f.meaning:
                problems.append(f"[{i}] meaning {f.meaning!r} does not say {phrase!r}")
        expected = float(physical(p))
        if not abs(obs[i] - expected) <= 1e-6 * (1 + abs(expected)):
            problems.append(f"[{i}] observation {obs[i]!r}, the physics says {expected!r}")
    if set(CLAIMS[name]) != set(range(len(c.features))):
        problems.append(f"{len(c.features)} features, {len(CLAIMS[name])} claims")
    problems += joint_sign_problems(c, env)
    return problems + action_problems(c, env.physics) + timing_problems(c, env)


# --- tests ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bundled_envs():
    return {name: load(name) for name in BUNDLED}


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_contract_agrees_with_the_physics(name, bundled_envs):
    c = contract.derive(name)
    assert bundled_problems(name, c, bundled_envs[name]) == []
    assert all(f.unit != UNKNOWN for f in c.features)
    assert c.derived_from == (f"dm_control {importlib.metadata.version('dm_control')} {name}, "
                              f"MuJoCo {mujoco.__version__}")


def test_cartpole_contract_in_numbers():
    c = contract.derive("cartpole_swingup")
    assert [f.unit for f in c.features] == ["m", "1", "1", "m/s", "rad/s"]
    assert [f.source.split(" (")[0] for f in c.features] == [
        "qpos[0]", "xmat[body 'pole_1'][2][2]", "xmat[body 'pole_1'][0][2]", "qvel[0]", "qvel[1]"]
    (a,) = c.actions
    assert (a.unit, a.force_per_unit, a.force_unit) == ("1", 10.0, "N")
    assert "gear 10" in a.drives and "'slider'" in a.drives
    assert (c.control_period_s, c.physics_steps_per_control, c.physics_timestep_s) == (0.01, 1, 0.01)
    assert contract.derive("walker_walk").physics_steps_per_control == 10


def _plant(c: SensorContract, i: int, **change) -> SensorContract:
    features = list(c.features)
    features[i] = dataclasses.replace(features[i], **change)
    return dataclasses.replace(c, features=tuple(features))


def _plant_action(c: SensorContract, **change) -> SensorContract:
    return dataclasses.replace(c, actions=(dataclasses.replace(c.actions[0], **change), *c.actions[1:]))


def test_the_bundled_checks_catch_planted_faults(bundled_envs):
    cp = contract.derive("cartpole_swingup")
    env = bundled_envs["cartpole_swingup"]
    planted = {
        "wrong source index": _plant(cp, 0, source="qpos[1] (hinge joint 'hinge_1')"),
        "wrong sign": _plant(cp, 2, source="-" + cp.features[2].source),
        "cos for sin": _plant(cp, 2, source=cp.features[1].source),
        "wrong unit": _plant(cp, 0, unit="rad"),
        "unit without a source": _plant(cp, 4, source=UNKNOWN),
        "source that does not parse": _plant(cp, 3, source="qvel(0)"),
        "wrong sign convention": _plant(cp, 2, meaning=cp.features[2].meaning.replace("toward +x", "toward -x")),
        "wrong zero point": _plant(cp, 0, meaning=cp.features[0].meaning.replace("rail's centre", "rail's end")),
        "wrong force per unit": _plant_action(cp, force_per_unit=1.0),
        "wrong force unit": _plant_action(cp, force_unit="N*m"),
        "wrong control period": dataclasses.replace(cp, control_period_s=0.02),
        "wrong substeps": dataclasses.replace(cp, physics_steps_per_control=2),
    }
    for what, bad in planted.items():
        assert bundled_problems("cartpole_swingup", bad, env), f"not caught: {what}"
    walker, cheetah = contract.derive("walker_walk"), contract.derive("cheetah_run")
    for name, bad in [("walker_walk", _plant(walker, 14, source="xpos[body 'torso'][0] (x)")),
                      ("walker_walk", _plant(walker, 1, source="-" + walker.features[1].source)),
                      ("walker_walk", _plant(walker, 18, meaning=walker.features[16].meaning)),
                      ("walker_walk", _plant(walker, 18, meaning=cheetah.features[11].meaning)),
                      ("cheetah_run", _plant(cheetah, 1, meaning=walker.features[17].meaning)),
                      ("cheetah_run", _plant(cheetah, 5, meaning=walker.features[18].meaning)),
                      ("cheetah_run", _plant_action(cheetah, force_per_unit=cheetah.actions[0].force_per_unit / 2))]:
        assert bundled_problems(name, bad, bundled_envs[name]), f"not caught in {name}"


@pytest.mark.parametrize("name", list(envs.TASKS))
def test_every_task_contract_reproduces_its_observation_at_a_new_state(name):
    c = contract.derive(name)
    spec = envs.spec(name)
    assert (len(c.features), len(c.actions)) == (spec.obs_dim, spec.act_dim)
    env = load(name)
    for seed in (7, 8):
        obs = random_state(name, env, seed)
        assert feature_problems(c, env.physics, obs) == []
    assert action_problems(c, env.physics) == []
    assert c.physics_steps_per_control * c.physics_timestep_s == pytest.approx(c.control_period_s, rel=1e-12)
    # nothing but the finger's signed distance to its target (a norm) is left unknown
    unknown = [spec.feature_names[i] for i, f in enumerate(c.features) if f.unit == UNKNOWN]
    # and InvertedDoublePendulum's clipped constraint force on the cart, zero unless at the rail's end
    assert unknown == (["dist_to_target[0]"] if name.startswith("finger_turn") else
                       ["observation[8]"] if name == "gym:InvertedDoublePendulum-v5" else [])


def test_gymnasium_contracts_follow_the_observation_code():
    """InvertedPendulum-v5's observation is concatenate([qpos, qvel]) (frame_skip 2 of 0.02 s);
    InvertedDoublePendulum-v5's is qpos[:1], sin(qpos[1:]), cos(qpos[1:]), clip(qvel, -10, 10), ...;
    Hopper-v5 clips every velocity to [-10, 10]."""
    c = contract.derive("gym:InvertedPendulum-v5")
    assert [f.source for f in c.features] == ["qpos[0] (slide joint 'slider')", "qpos[1] (hinge joint 'hinge')",
                                              "qvel[0] (slide joint 'slider')", "qvel[1] (hinge joint 'hinge')"]
    assert [f.unit for f in c.features] == ["m", "rad", "m/s", "rad/s"]
    assert (c.control_period_s, c.physics_steps_per_control, c.physics_timestep_s) == (0.04, 2, 0.02)
    assert c.actions[0].force_per_unit == 100.0 and c.actions[0].force_unit == "N"
    assert c.derived_from.startswith("gymnasium ")
    d = contract.derive("gym:InvertedDoublePendulum-v5")
    assert [f.source.split(" (")[0] for f in d.features[:5]] == ["qpos[0]", "sin(qpos[1])", "sin(qpos[2])",
                                                                  "cos(qpos[1])", "cos(qpos[2])"]
    assert all(f.source.endswith(", clipped to [-10, 10])") for f in d.features[5:8])
    assert contract.circles("gym:InvertedDoublePendulum-v5") == ((1, 3), (2, 4))
    h = contract.derive("gym:Hopper-v5")
    assert all("the task clips it to [-10, 10]" in f.meaning for f in h.features[5:])
    assert not any("clip" in f.meaning for f in h.features[:5])


def test_a_task_that_needs_gl_is_derived_without_a_reset():
    name = next(iter(envs.NEEDS_GL))
    with pytest.raises(BadInput, match="OpenGL"):
        envs.load(name)  # MUJOCO_GL is 'disable' here: a reset would fail
    c = contract.derive(name)
    assert all(f.unit != UNKNOWN for f in c.features)
    assert any(f.source.startswith("where(") for f in c.features)  # the rangefinders


def test_the_every_task_check_catches_planted_faults():
    name = "quadruped_fetch"  # vector sources: differences in the torso frame, a free joint's velocity
    c = contract.derive(name)
    env = load(name)
    obs = random_state(name, env, 7)
    assert feature_problems(c, env.physics, obs) == []
    i = next(i for i, f in enumerate(c.features) if f.source.startswith("(xpos[body 'ball'] - xpos[body 'torso'])"))
    f = c.features[i]
    swapped = "(xpos[body 'torso'] - xpos[body 'ball'])" + f.source[len("(xpos[body 'ball'] - xpos[body 'torso'])"):]
    planted = {
        "other frame axis": _plant(c, i, source=f.source.replace("[:, 0]", "[:, 1]")),
        "swapped difference": _plant(c, i, source=swapped),
        "world frame": _plant(c, i, source=f.source.split(" . ")[0] + "[0]"),
        "wrong unit": _plant(c, i, unit="m/s"),
        "velocity of the wrong body": _plant(c, i + 3, source=c.features[i + 3].source.replace("qvel[22:25]",
                                                                                               "qvel[25:28]")),
        "arcsinh dropped": _plant(c, 56, source=c.features[56].source.replace("arcsinh(", "", 1).replace(")", "", 1)),
        "act's unit": _plant(c, 32, unit="1"),
        "a known unit for an unknown source": _plant(c, 0, source=UNKNOWN),
    }
    for what, bad in planted.items():
        assert feature_problems(bad, env.physics, obs), f"not caught: {what}"
    assert action_problems(_plant_action(c, force_unit="N*m"), env.physics)
    walker = contract.derive("walker_walk")
    wenv = load("walker_walk")
    assert action_problems(_plant_action(walker, force_per_unit=99.0), wenv.physics)


def test_matching_needs_variation_and_agreement_in_every_state():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(4, 5))
    values[:, 0] = 2.5  # a constant candidate
    assert contract._matches(np.full(4, 2.5), values) is None  # a constant matches nothing
    assert contract._matches(values[:, 3].copy(), values) == (3, False)
    assert contract._matches(-values[:, 2], values) == (2, True)
    near = values[:, 4].copy()
    near[2] += 1e-6  # off in one state only
    assert contract._matches(near, values) is None
