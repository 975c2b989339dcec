"""The frozen, typed description of a piecewise-linear HC policy that every exporter reads.

    logits = gate(obs)                 Dense -> ReLU -> ... -> Dense, float32 weights
    k      = first argmax of logits    (ties go to the lowest index)
    pre    = coefficients[k] @ obs + bias                    (``pre_activation``)
    action = low + (tanh(pre) + 1) / 2 * (high - low)        (``deployed_action``)

It is built once, from a checkpoint (hcexport.formats.checkpoint.to_policy) or from an artifact
(hcexport.formats.artifact.load). ONNX, C, the numpy reference and the reports are all made
from it; nothing reaches back into torch afterwards. Arrays are float32 and read-only.

``TaskContract`` is the one description of the task side (task name, observation keys, names,
action bounds) with the one validating reader that checkpoints and artifacts share.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from hcexport.errors import BadInput
from hcexport.sensors import FeatureRanges, SensorContract
from hcexport.tree import TreeGate

ACTION_FORMULA = "low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 * (high - low)"
ERR_OUT_OF_RANGE = -6
"""What NAME_act returns (NAME_ERR_OUT_OF_RANGE), with the safe action, for a finite observation
outside the training ranges when the range guard is on; every backend returns it as k."""
VERSION_RE = re.compile(r"[0-9]+(\.[0-9]+){0,3}([a-z0-9.+-]{0,32})")
"""An hcexport version as checkpoints and manifests record it (``0.1.0``, ``1.2.0rc1``)."""


def text_problem(text: object) -> str | None:
    """Why ``text`` cannot be a name (feature, action, task), or None if it can.

    Names are data: every output escapes them, so any printable or unprintable character is
    kept. What is refused is text that no file can hold: a non-string, or a lone surrogate
    (U+D800..U+DFFF on its own), which has no UTF-8 encoding.
    """
    if not isinstance(text, str):
        return f"is a {type(text).__name__}, expected a string"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as e:
        return f"holds a lone surrogate (U+{ord(text[e.start]):04X} at character {e.start}), which is not Unicode text"
    return None


def bounds_problem(low: object, high: object) -> str | None:
    """Why action bounds (low, high) cannot be deployed, or None if they can.

    Every bound must be a finite float32, and high - low finite and positive in float32: the
    deployed action is low + (tanh(pre) + 1) / 2 * (high - low), computed in float32 on the
    device, so a bound like 1e39 (Inf in float32) or a range like [-3.4e38, 3.4e38] (whose
    width overflows) would give Inf or NaN actions.
    """
    lo64 = np.asarray(low, dtype=np.float64)
    hi64 = np.asarray(high, dtype=np.float64)
    if lo64.ndim != 1 or lo64.shape != hi64.shape:
        return None  # the shape checks name this
    for name, v in (("action_low", lo64), ("action_high", hi64)):
        for i, x in enumerate(v.tolist()):
            if not np.isfinite(x) or abs(x) > float(np.finfo(np.float32).max):
                return f"{name}[{i}] is {x!r}, which is not a finite float32"
    with np.errstate(over="ignore", invalid="ignore"):
        lo, hi = lo64.astype(np.float32), hi64.astype(np.float32)
        width = hi - lo
    for i in range(len(width)):
        if not lo[i] < hi[i]:
            return f"action_low[{i}] ({float(lo[i])!r}) is not below action_high[{i}] ({float(hi[i])!r})"
        if not np.isfinite(width[i]):
            return (f"action_high[{i}] - action_low[{i}] ({float(hi[i])!r} - {float(lo[i])!r}) overflows "
                    "float32; the deployed action needs a finite range")
    return None


def safe_action_problem(safe: object, low: np.ndarray, high: np.ndarray) -> str | None:
    """Why ``safe`` cannot be the safe action, or None: it must give one finite float32 value per
    action, each inside [low, high]."""
    try:
        v = np.asarray(safe, dtype=np.float64)
    except (TypeError, ValueError):
        return f"safe action {safe!r} is not a list of numbers"
    if v.shape != (len(low),):
        return f"safe action has {v.size} values; the policy has {len(low)} actions"
    for i, x in enumerate(v.tolist()):
        with np.errstate(over="ignore"):
            if not np.isfinite(x) or not np.isfinite(np.float32(x)):
                return f"safe action [{i}] is {x!r}, not a finite float32"
        if not float(low[i]) <= float(np.float32(x)) <= float(high[i]):
            return f"safe action [{i}] is {x!r}, outside the action's range [{float(low[i])!r}, {float(high[i])!r}]"
    return None


def _frozen(a: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # an overflow becomes Inf, which the finiteness check names
        a = np.array(a, dtype=np.float32, copy=True, order="C")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class DenseLayer:
    """y = weight @ x + bias; weight is [out, in] (torch's Linear layout)."""

    weight: np.ndarray
    bias: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "weight", _frozen(self.weight))
        object.__setattr__(self, "bias", _frozen(self.bias))
        if self.weight.ndim != 2 or self.bias.shape != (self.weight.shape[0],):
            raise BadInput(f"dense layer shapes {self.weight.shape} and {self.bias.shape} do not fit")

    @property
    def in_dim(self) -> int:
        return int(self.weight.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.weight.shape[0])


@dataclass(frozen=True, eq=False)
class TaskContract:
    """What a policy reads and gives: the task it was trained on, the observation keys in the
    order their arrays are concatenated, a name per feature and per action, and the action
    bounds (float32, finite, with a finite positive range)."""

    env: str
    observation_keys: tuple[str, ...]
    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    """float32 [act_dim]"""
    action_high: np.ndarray
    """float32 [act_dim]"""

    def __post_init__(self) -> None:
        problem = bounds_problem(self.action_low, self.action_high)  # before float32 rounds 1e39 to Inf
        if problem:
            raise BadInput(problem)
        for name in ("observation_keys", "feature_names", "action_names"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("action_low", "action_high"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        for what, texts in (("env", [self.env]), ("observation_keys", self.observation_keys),
                            ("feature_names", self.feature_names), ("action_names", self.action_names)):
            for i, text in enumerate(texts):
                problem = text_problem(text)
                if problem:
                    raise BadInput(f"{what}[{i}] {problem}" if what != "env" else f"env {problem}")
        if not self.env:
            raise BadInput("env is empty")
        for name in ("action_low", "action_high"):
            if getattr(self, name).shape != (self.act_dim,):
                raise BadInput(f"{name} has shape {getattr(self, name).shape}, expected ({self.act_dim},)")

    @property
    def obs_dim(self) -> int:
        return len(self.feature_names)

    @property
    def act_dim(self) -> int:
        return len(self.action_names)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (float32 bounds as the doubles that hold them exactly)."""
        return {"env": self.env, "observation_keys": list(self.observation_keys),
                "feature_names": list(self.feature_names), "action_names": list(self.action_names),
                "action_low": [float(v) for v in self.action_low], "action_high": [float(v) for v in self.action_high]}

    @classmethod
    def read(cls, d: Any, where: str = "", obs_dim: int | None = None, act_dim: int | None = None,
             exact_float32: bool = False) -> TaskContract:
        """The one validating reader, for a checkpoint's ``task`` dict and a manifest alike.

        ``where`` prefixes every key in messages ("task."); ``obs_dim`` and ``act_dim`` are the
        sizes the names must have; ``exact_float32`` refuses bounds that are not float32 values
        (a manifest stores them exactly, so any other number was edited in). Every problem is
        one BadInput line naming the key.
        """
        if not isinstance(d, dict):
            raise BadInput(f"{where.rstrip('.') or 'task'} is a {type(d).__name__}, expected a dict")
        for key in ("env", "observation_keys", "feature_names", "action_names", "action_low", "action_high"):
            if key not in d:
                raise BadInput(f"missing key {where}{key}")
        if not isinstance(d["env"], str) or not d["env"] or text_problem(d["env"]):
            raise BadInput(f"{where}env must be a non-empty string")

        def names(key: str, n: int | None) -> tuple[str, ...]:
            v = d[key]
            if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
                raise BadInput(f"{where}{key} must be a list of strings")
            if n is not None and len(v) != n:
                raise BadInput(f"{where}{key} has {len(v)} entries, expected {n}")
            for i, text in enumerate(v):
                problem = text_problem(text)
                if problem:
                    raise BadInput(f"{where}{key}[{i}] {problem}")
            return tuple(v)

        action_names = names("action_names", act_dim)

        def bounds(key: str) -> list[float]:
            v = d[key]
            if not isinstance(v, list) or len(v) != len(action_names):
                raise BadInput(f"{where}{key} must be a list of {len(action_names)} numbers")
            for x in v:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
                    raise BadInput(f"{where}{key} holds {x!r}, expected finite numbers")
                if exact_float32:
                    with np.errstate(over="ignore"):
                        if float(np.float32(x)) != x:
                            raise BadInput(f"{where}{key} holds {x!r}, which is not a float32 value")
            return [float(x) for x in v]

        low, high = bounds("action_low"), bounds("action_high")
        problem = bounds_problem(low, high)
        if problem:
            raise BadInput(f"{where}{problem}")
        return cls(env=d["env"], observation_keys=names("observation_keys", None),
                   feature_names=names("feature_names", obs_dim), action_names=action_names,
                   action_low=np.asarray(low), action_high=np.asarray(high))


@dataclass(frozen=True)
class Architecture:
    """Shape of an HC actor; stored in every checkpoint. Plain data (hcexport.model builds the
    torch actor from it), so a checkpoint is read and checked without torch."""

    obs_dim: int
    act_dim: int
    num_subpolicies: int
    gate_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the Gumbel MLP. (64, 64) is 20 KiB of float32 for cartpole."""
    logstd_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the log-sigma MLP (training only; never exported)."""
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    temperature: float = 1.0
    """Gumbel-softmax temperature tau, used during the actor update only."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gate_hidden"] = list(self.gate_hidden)
        d["logstd_hidden"] = list(self.logstd_hidden)
        return d

    @staticmethod
    def from_dict(d: dict) -> Architecture:
        return Architecture(
            obs_dim=int(d["obs_dim"]),
            act_dim=int(d["act_dim"]),
            num_subpolicies=int(d["num_subpolicies"]),
            gate_hidden=tuple(int(w) for w in d["gate_hidden"]),
            logstd_hidden=tuple(int(w) for w in d["logstd_hidden"]),
            log_std_min=float(d["log_std_min"]),
            log_std_max=float(d["log_std_max"]),
            temperature=float(d["temperature"]),
        )


@dataclass(frozen=True)
class PiecewiseLinearPolicy:
    task: TaskContract
    gate: tuple[DenseLayer, ...]
    """ReLU between layers, none after the last; the last has num_subpolicies outputs."""
    coefficients: np.ndarray
    """float32 [num_subpolicies, act_dim, obs_dim], the linear map's bias folded in."""
    bias: np.ndarray
    """float32 [act_dim], shared by every sub-policy."""
    source_sha256: str
    """sha256 of the checkpoint file this policy came from."""
    provenance: dict = field(default_factory=dict, compare=False)
    """Informational: training config, evaluation returns (not part of the policy)."""
    chosen_safe_action: np.ndarray | None = field(default=None, compare=False)
    """float32 [act_dim] written on every error, as chosen at compile time (``--safe-action``);
    None for the default, the middle of the range. Read it through ``safe_action``."""
    sensors: SensorContract | None = field(default=None, compare=False)
    """Units, meanings and sources of every feature and action, and the control period
    (hcexport.sensors); None when the task is not one hcexport can derive it for."""
    ranges: FeatureRanges | None = field(default=None, compare=False)
    """The range of the observations it was trained on (or ran in); None when not recorded."""
    range_guard: bool = field(default=False, compare=False)
    """Whether the deployed controller refuses an observation outside ``ranges`` (the safe
    action, error NAME_ERR_OUT_OF_RANGE) rather than extrapolating."""
    tree: TreeGate | None = field(default=None, compare=False)
    """A distilled decision-tree gate (hcexport.tree, ``hcexport distill``): when set, it is what
    chooses k everywhere the policy is deployed, and ``gate`` is the neural gate it was distilled
    from, kept to measure its fidelity. None: ``gate`` chooses."""

    def __post_init__(self) -> None:
        for name in ("coefficients", "bias"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        if self.chosen_safe_action is not None:
            problem = safe_action_problem(self.chosen_safe_action, self.task.action_low, self.task.action_high)
            if problem:
                raise BadInput(problem)
            object.__setattr__(self, "chosen_safe_action", _frozen(self.chosen_safe_action))
        object.__setattr__(self, "gate", tuple(self.gate))
        if self.coefficients.ndim != 3:
            raise BadInput(f"coefficients have shape {self.coefficients.shape}, expected [d_G, act_dim, obs_dim]")
        d, a, n = self.coefficients.shape
        if not self.gate or self.gate[0].in_dim != n or self.gate[-1].out_dim != d:
            raise BadInput("gate input/output sizes do not match the coefficient tensor")
        for prev, nxt in zip(self.gate[:-1], self.gate[1:]):
            if prev.out_dim != nxt.in_dim:
                raise BadInput(f"gate layers of {prev.out_dim} and {nxt.in_dim} units do not chain")
        if self.bias.shape != (a,):
            raise BadInput(f"bias has shape {self.bias.shape}, expected ({a},)")
        if (self.task.obs_dim, self.task.act_dim) != (n, a):
            raise BadInput("feature or action names do not match the dimensions")
        arrays = [self.coefficients, self.bias]
        arrays += [layer.weight for layer in self.gate] + [layer.bias for layer in self.gate]
        if not all(np.isfinite(x).all() for x in arrays):
            raise BadInput("policy holds a non-finite weight (NaN or Inf)")
        if self.sensors is not None and (len(self.sensors.features), len(self.sensors.actions)) != (n, a):
            raise BadInput(f"the sensor contract describes {len(self.sensors.features)} features and "
                           f"{len(self.sensors.actions)} actions; the policy has {n} and {a}")
        if self.ranges is not None and self.ranges.size != n:
            raise BadInput(f"the training ranges cover {self.ranges.size} features; the policy has {n}")
        if not isinstance(self.range_guard, bool):
            raise BadInput(f"range_guard is {self.range_guard!r}, expected True or False")
        if self.range_guard:
            self.need_ranges("the range guard (--range-guard safe)")
        if self.tree is not None:
            if not isinstance(self.tree, TreeGate):
                raise BadInput(f"tree is a {type(self.tree).__name__}, expected a TreeGate")
            problem = self.tree.problems(n, d)
            if problem:
                raise BadInput(problem)

    @property
    def gate_kind(self) -> str:
        """"tree" for a distilled decision-tree gate, "mlp" for the neural one."""
        return "mlp" if self.tree is None else "tree"

    def neural(self) -> PiecewiseLinearPolicy:
        """The same policy gated by its neural gate (the one a tree was distilled from)."""
        return self if self.tree is None else replace(self, tree=None)

    def need_ranges(self, what: str) -> FeatureRanges:
        """The training ranges, or a one-line refusal naming ``what`` needs them."""
        if self.ranges is None:
            raise BadInput(f"{what} needs the training ranges, and this policy has none; compile with "
                           "--ranges-from-episodes N to measure them")
        return self.ranges

    def out_of_range(self, obs: np.ndarray) -> np.ndarray:
        """bool [N]: whether any feature of each float32 observation lies outside [min, max] of
        the training ranges, a NaN included (``not min <= x <= max``, as the C tests it)."""
        r = self.need_ranges("the out-of-range test")
        x = as_batch(obs, self.obs_dim)
        with np.errstate(invalid="ignore"):
            inside = (x >= r.min) & (x <= r.max)
        return np.asarray(~inside.all(axis=1))

    def guard(self, obs: np.ndarray, actions: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions, k) as the deployed controller returns them: with the range guard on, every
        finite observation outside the training ranges gets the safe action and ERR_OUT_OF_RANGE
        (a non-finite one keeps its own error). Unchanged with the guard off."""
        if not self.range_guard:
            return actions, k
        x = as_batch(obs, self.obs_dim)
        refused = self.out_of_range(x) & np.isfinite(x).all(axis=1) & (np.asarray(k) >= 0)
        actions, k = np.array(actions, copy=True), np.array(k, copy=True)
        actions[refused] = self.safe_action
        k[refused] = ERR_OUT_OF_RANGE
        return actions, k

    @property
    def safe_action(self) -> np.ndarray:
        """The action written on any error: the chosen one, else mid-range (low + high) / 2,
        computed in float64 (exact for float32 inputs) and rounded once to float32 (0 for
        dm_control's [-1, 1])."""
        if self.chosen_safe_action is not None:
            return self.chosen_safe_action
        mid = (self.action_low.astype(np.float64) + self.action_high.astype(np.float64)) / 2.0
        return _frozen(mid)

    # the task side, read through
    @property
    def env(self) -> str:
        return self.task.env

    @property
    def observation_keys(self) -> tuple[str, ...]:
        return self.task.observation_keys

    @property
    def feature_names(self) -> tuple[str, ...]:
        return self.task.feature_names

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.task.action_names

    @property
    def action_low(self) -> np.ndarray:
        return self.task.action_low

    @property
    def action_high(self) -> np.ndarray:
        return self.task.action_high

    @property
    def obs_dim(self) -> int:
        return int(self.coefficients.shape[2])

    @property
    def act_dim(self) -> int:
        return int(self.coefficients.shape[1])

    @property
    def num_subpolicies(self) -> int:
        return int(self.coefficients.shape[0])

    @property
    def gate_hidden(self) -> tuple[int, ...]:
        return tuple(layer.out_dim for layer in self.gate[:-1])

    @property
    def gate_macs(self) -> int:
        """Multiply-adds of the deployed gate (a tree compares, it does not multiply: 0)."""
        if self.tree is not None:
            return 0
        return sum(layer.in_dim * layer.out_dim for layer in self.gate)

    @property
    def macs_per_step(self) -> int:
        """Multiply-adds of one step: the gate, then one |A| x n product (one sub-policy)."""
        return self.gate_macs + self.act_dim * self.obs_dim

    @property
    def gate_parameter_count(self) -> int:
        """Constants of the deployed gate: weights and biases, or a tree's thresholds."""
        if self.tree is not None:
            return self.tree.splits
        return sum(layer.weight.size + layer.bias.size for layer in self.gate)

    @property
    def weight_bytes(self) -> int:
        """float32 bytes of every constant the deployed controller holds."""
        ranges = 0 if self.ranges is None else 2 * self.obs_dim  # the features' min and max
        return 4 * (self.gate_parameter_count + self.coefficients.size + self.bias.size + 2 * self.act_dim + ranges)

    @property
    def scratch_bytes(self) -> int:
        """Two ping-pong float32 buffers of the widest gate layer (stack space per call); a tree
        gate's are d_G wide (its one-hot class scores)."""
        if self.tree is not None:
            return 4 * 2 * self.num_subpolicies
        return 4 * 2 * max(layer.out_dim for layer in self.gate)


def as_batch(obs: np.ndarray, obs_dim: int) -> np.ndarray:
    """The one shape check every backend shares: float32 [N, obs_dim], a 1-D observation being
    a batch of one."""
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != obs_dim:
        raise BadInput(f"observations have shape {list(np.shape(obs))}, expected [N, {obs_dim}]")
    return np.ascontiguousarray(x)


def pre_activation(coefficients: np.ndarray, bias: np.ndarray, k: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """coefficients[k[i]] @ obs[i] + bias for every row, in the dtype of the arguments
    (float32 as deployed beside ONNX, float64 for the reference)."""
    return np.einsum("ban,bn->ba", coefficients[np.asarray(k)], obs) + bias


def scale_action(t: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map t in [-1, 1] onto [low, high]: low + (t + 1) / 2 * (high - low), in the dtype of
    the arguments (a sampled action during training, tanh(pre) when deployed)."""
    one = np.asarray(1.0, dtype=np.result_type(t, low, high))
    return low + (t + one) / (one + one) * (high - low)


def deployed_action(pre: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The action of every backend, low + (tanh(pre) + 1) / 2 * (high - low), in the dtype of the
    arguments (the C and torch compute the same formula in float32; hcexport.model has torch's)."""
    return scale_action(np.tanh(pre), low, high)
