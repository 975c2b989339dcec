"""What sim.contract says beyond the matched source: the bundled domains' meanings of their features
(cartpole, walker, cheetah) and every actuator's transmission, gain, bias and dynamics
(``_actuator``: what each action drives, in which unit)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco

from hcexport.sensors import UNKNOWN, Actuator
from hcexport.sim.mjmodel import (
    _JOINT_FORCE_UNIT,
    _JOINT_KIND,
    _JOINT_POS_UNIT,
    _joint_words,
    _name,
    _num,
    _tendon_joints,
    _tendon_unit,
)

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
