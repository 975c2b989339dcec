"""The firmware contract of a policy's signals, and the range of what it was trained on.

    SensorContract   per observation element: unit, meaning (zero point, sign), source in the
                     physics (qpos/qvel index, xmat entry, sensor); per action: unit, what it
                     drives and the physical force or torque per unit action; the control period
    FeatureRanges    per observation element: min, max and the 0.1 / 99.9 percentiles of the
                     observations it was measured on, and where those came from

The contract is derived from the MuJoCo model and dm_control's task (hcexport.sim.contract);
the ranges are recorded by the trainer from its replay buffer (source ``"replay"``) or measured
from episodes (hcexport.sim.ranges, source ``"episodes:N"``). Both are frozen plain data with
one validating reader each, shared by checkpoints and manifests. A unit that cannot be derived
is ``"unknown"``, never a guess.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from hcexport.errors import BadInput

UNKNOWN = "unknown"
MAX_TEXT = 400
"""Longest unit, meaning, source or description text accepted (characters)."""
RANGE_SOURCE_RE = re.compile(r"replay|episodes:[1-9][0-9]{0,6}")
RANGE_KEYS = ("min", "max", "p0_1", "p99_9")
"""The per-feature statistics of FeatureRanges, in the order they are written."""


def _text(value: Any, where: str) -> str:
    """Contract text is printable ASCII (it goes into C comments and string literals)."""
    if not isinstance(value, str) or not value:
        raise BadInput(f"{where} must be a non-empty string")
    if len(value) > MAX_TEXT:
        raise BadInput(f"{where} is {len(value)} characters long, over the limit of {MAX_TEXT}")
    bad = next((c for c in value if not " " <= c <= "~"), None)
    if bad is not None:
        raise BadInput(f"{where} holds {bad!r}; contract text is printable ASCII")
    return value


def _dict(d: Any, where: str, keys: tuple[str, ...]) -> dict:
    if not isinstance(d, dict):
        raise BadInput(f"{where} is a {type(d).__name__}, expected a dict")
    for k in keys:
        if k not in d:
            raise BadInput(f"missing key {where}.{k}")
    extra = sorted(str(k) for k in d if k not in keys)
    if extra:
        raise BadInput(f"unexpected key {extra[0]!r} in {where}")
    return d


def _number(value: Any, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"{where} is {value!r}, expected a finite number")
    if positive and not value > 0:
        raise BadInput(f"{where} is {value!r}, expected a number > 0")
    return float(value)


@dataclass(frozen=True)
class Feature:
    """One observation element."""

    unit: str
    """SI unit ("m", "rad", "m/s", "rad/s", "1" for a dimensionless value), or "unknown"."""
    meaning: str
    """What it measures, its zero point and sign convention, or "unknown"."""
    source: str
    """Where it comes from in MuJoCo (``qpos[1]``, ``xmat[pole].zz``, ``sensordata[3]``), or "unknown"."""

    FIELDS = ("unit", "meaning", "source")

    def __post_init__(self) -> None:
        for name in self.FIELDS:
            _text(getattr(self, name), name)

    def to_dict(self) -> dict[str, str]:
        return {name: getattr(self, name) for name in self.FIELDS}

    @classmethod
    def read(cls, d: Any, where: str) -> Feature:
        d = _dict(d, where, cls.FIELDS)
        return cls(**{name: _text(d[name], f"{where}.{name}") for name in cls.FIELDS})


@dataclass(frozen=True)
class Actuator:
    """What one action drives."""

    unit: str
    """Unit of the action value itself ("1" for a motor's dimensionless control), or "unknown"."""
    drives: str
    """The actuator, its transmission (joint, tendon) and its gain, in words."""
    force_per_unit: float | None
    """Physical force or torque per unit of action (gain times gear), None when not constant."""
    force_unit: str
    """"N" (a slide joint), "N*m" (a hinge), or "unknown"."""

    FIELDS = ("unit", "drives", "force_per_unit", "force_unit")

    def __post_init__(self) -> None:
        for name in ("unit", "drives", "force_unit"):
            _text(getattr(self, name), name)
        if self.force_per_unit is not None:
            _number(self.force_per_unit, "force_per_unit")

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.FIELDS}

    @classmethod
    def read(cls, d: Any, where: str) -> Actuator:
        d = _dict(d, where, cls.FIELDS)
        gain = d["force_per_unit"]
        return cls(unit=_text(d["unit"], f"{where}.unit"), drives=_text(d["drives"], f"{where}.drives"),
                   force_per_unit=None if gain is None else _number(gain, f"{where}.force_per_unit"),
                   force_unit=_text(d["force_unit"], f"{where}.force_unit"))


@dataclass(frozen=True)
class SensorContract:
    """What every observation element and action is, and the timing of a control step."""

    features: tuple[Feature, ...]
    actions: tuple[Actuator, ...]
    control_period_s: float
    """Seconds between two control steps (one call of NAME_act)."""
    physics_steps_per_control: int
    """Physics steps of ``physics_timestep_s`` per control step (the action is held for them)."""
    physics_timestep_s: float
    derived_from: str
    """What it was derived from ("dm_control 1.0.52 cartpole_swingup, MuJoCo 4.0.1")."""

    KEYS = ("features", "actions", "control_period_s", "physics_steps_per_control", "physics_timestep_s",
            "derived_from")

    def __post_init__(self) -> None:
        object.__setattr__(self, "features", tuple(self.features))
        object.__setattr__(self, "actions", tuple(self.actions))
        _number(self.control_period_s, "control_period_s", positive=True)
        _number(self.physics_timestep_s, "physics_timestep_s", positive=True)
        steps = self.physics_steps_per_control
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 1_000_000:
            raise BadInput(f"physics_steps_per_control is {steps!r}, expected an integer in 1 .. 1000000")
        _text(self.derived_from, "derived_from")

    def to_dict(self) -> dict[str, Any]:
        return {"features": [f.to_dict() for f in self.features], "actions": [a.to_dict() for a in self.actions],
                "control_period_s": self.control_period_s, "physics_steps_per_control": self.physics_steps_per_control,
                "physics_timestep_s": self.physics_timestep_s, "derived_from": self.derived_from}

    @classmethod
    def read(cls, d: Any, where: str, obs_dim: int, act_dim: int) -> SensorContract:
        d = _dict(d, where, cls.KEYS)
        for key, n in (("features", obs_dim), ("actions", act_dim)):
            if not isinstance(d[key], list) or len(d[key]) != n:
                raise BadInput(f"{where}.{key} must be a list of {n} entries")
        features = tuple(Feature.read(x, f"{where}.features[{i}]") for i, x in enumerate(d["features"]))
        actions = tuple(Actuator.read(x, f"{where}.actions[{i}]") for i, x in enumerate(d["actions"]))
        steps = d["physics_steps_per_control"]
        if isinstance(steps, bool) or not isinstance(steps, int):
            raise BadInput(f"{where}.physics_steps_per_control is {steps!r}, expected an integer")
        try:
            return cls(features=features, actions=actions,
                       control_period_s=_number(d["control_period_s"], f"{where}.control_period_s", True),
                       physics_steps_per_control=steps,
                       physics_timestep_s=_number(d["physics_timestep_s"], f"{where}.physics_timestep_s", True),
                       derived_from=_text(d["derived_from"], f"{where}.derived_from"))
        except BadInput as e:
            raise BadInput(f"{where}.{e}") from None


def _frozen32(a: Any) -> np.ndarray:
    v = np.array(a, dtype=np.float32, copy=True)
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False)
class FeatureRanges:
    """min <= p0_1 <= p99_9 <= max per feature, float32 (an observation the controller saw,
    cast to float32, lies inside [min, max]), and where they were measured."""

    source: str
    """"replay" (the trainer's replay buffer) or "episodes:N" (N rollouts of the controller)."""
    count: int
    """How many observations they were measured on."""
    min: np.ndarray
    max: np.ndarray
    p0_1: np.ndarray
    p99_9: np.ndarray
    seed: int | None = None
    """First task seed of the episodes (source "episodes:N"), so they can be measured again."""

    def __post_init__(self) -> None:
        if not isinstance(self.source, str) or not RANGE_SOURCE_RE.fullmatch(self.source):
            raise BadInput(f"range source is {self.source!r}, expected 'replay' or 'episodes:N'")
        if isinstance(self.count, bool) or not isinstance(self.count, int) or self.count < 1:
            raise BadInput(f"range count is {self.count!r}, expected an integer >= 1")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0):
            raise BadInput(f"range seed is {self.seed!r}, expected an integer >= 0")
        arrays: dict[str, np.ndarray] = {}
        for key in RANGE_KEYS:
            raw = np.asarray(getattr(self, key), dtype=np.float64)
            if raw.ndim != 1 or (arrays and raw.shape != arrays["min"].shape):
                raise BadInput(f"range {key} has shape {list(raw.shape)}, expected one value per feature")
            for i, x in enumerate(raw.tolist()):
                with np.errstate(over="ignore"):
                    if not math.isfinite(x) or not np.isfinite(np.float32(x)):
                        raise BadInput(f"range {key}[{i}] is {x!r}, not a finite float32")
            arrays[key] = _frozen32(raw)
            object.__setattr__(self, key, arrays[key])
        lo, p_lo, p_hi, hi = (arrays[k] for k in ("min", "p0_1", "p99_9", "max"))
        for i in range(len(lo)):
            if not lo[i] <= hi[i]:
                raise BadInput(f"range of feature [{i}] has min {float(lo[i])!r} > max {float(hi[i])!r}")
            if not lo[i] <= p_lo[i] <= p_hi[i] <= hi[i]:
                raise BadInput(f"range of feature [{i}] needs min <= p0_1 <= p99_9 <= max; got "
                               f"{float(lo[i])!r}, {float(p_lo[i])!r}, {float(p_hi[i])!r}, {float(hi[i])!r}")

    @property
    def size(self) -> int:
        return int(self.min.shape[0])

    @classmethod
    def measure(cls, observations: np.ndarray, source: str, seed: int | None = None) -> FeatureRanges:
        """The ranges of float64 observations [N, n]: min and max rounded to the nearest float32
        (float32 rounding is monotonic, so every observation cast to float32 lies inside), and
        the percentiles by linear interpolation (numpy's default)."""
        x = np.asarray(observations, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 1:
            raise BadInput(f"observations have shape {list(x.shape)}, expected [N >= 1, n]")
        if not np.isfinite(x).all():
            raise BadInput("observations hold a non-finite value; their range is undefined")
        lo, hi = x.min(axis=0), x.max(axis=0)
        p_lo, p_hi = np.percentile(x, 0.1, axis=0), np.percentile(x, 99.9, axis=0)
        # float32 rounding of each statistic keeps min <= p0_1 <= p99_9 <= max (monotonic)
        return cls(source=source, count=int(x.shape[0]), min=lo, max=hi, p0_1=p_lo, p99_9=p_hi, seed=seed)

    def identical(self, other: FeatureRanges | None) -> bool:
        return (other is not None and (self.source, self.count, self.seed) == (other.source, other.count, other.seed)
                and all(np.array_equal(getattr(self, k).view(np.uint32), getattr(other, k).view(np.uint32))
                        for k in RANGE_KEYS))

    def to_dict(self) -> dict[str, Any]:
        """Plain data; the float32 values as the doubles that hold them exactly."""
        d: dict[str, Any] = {"source": self.source, "count": self.count, "seed": self.seed}
        d.update({k: [float(v) for v in getattr(self, k)] for k in RANGE_KEYS})
        return d

    KEYS = ("source", "count", "seed", *RANGE_KEYS)

    @classmethod
    def read(cls, d: Any, where: str, obs_dim: int, exact_float32: bool = False) -> FeatureRanges:
        d = _dict(d, where, cls.KEYS)
        values: dict[str, Any] = {}
        for key in RANGE_KEYS:
            v = d[key]
            if not isinstance(v, list) or len(v) != obs_dim:
                raise BadInput(f"{where}.{key} must be a list of {obs_dim} numbers")
            for i, x in enumerate(v):
                _number(x, f"{where}.{key}[{i}]")
                if exact_float32:
                    with np.errstate(over="ignore"):
                        if float(np.float32(x)) != x:
                            raise BadInput(f"{where}.{key}[{i}] is {x!r}, which is not a float32 value")
            values[key] = v
        try:
            return cls(source=d["source"], count=d["count"], seed=d["seed"], **values)
        except BadInput as e:
            raise BadInput(f"{where}: {e}") from None
