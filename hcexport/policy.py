"""The frozen, typed description of a piecewise-linear HC policy that every exporter reads.

    logits = gate(obs)                 Dense -> ReLU -> ... -> Dense, float32 weights
    k      = first argmax of logits    (ties go to the lowest index)
    pre    = coefficients[k] @ obs + bias
    action = low + (tanh(pre) + 1) / 2 * (high - low)

It is built once, from a checkpoint (``from_checkpoint``) or from an artifact
(hcexport.formats.artifact.load). ONNX, C, the numpy reference and the reports are all made from it;
nothing reaches back into torch afterwards. Arrays are float32 and read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hcexport.errors import BadInput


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


@dataclass(frozen=True)
class PiecewiseLinearPolicy:
    env: str
    observation_keys: tuple[str, ...]
    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    """float32 [act_dim]"""
    action_high: np.ndarray
    """float32 [act_dim]"""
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

    def __post_init__(self) -> None:
        problem = bounds_problem(self.action_low, self.action_high)  # before float32 rounds 1e39 to Inf
        if problem:
            raise BadInput(problem)
        for name in ("action_low", "action_high", "coefficients", "bias"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "gate", tuple(self.gate))
        d, a, n = self.coefficients.shape
        if not self.gate or self.gate[0].in_dim != n or self.gate[-1].out_dim != d:
            raise BadInput("gate input/output sizes do not match the coefficient tensor")
        for prev, nxt in zip(self.gate[:-1], self.gate[1:]):
            if prev.out_dim != nxt.in_dim:
                raise BadInput(f"gate layers of {prev.out_dim} and {nxt.in_dim} units do not chain")
        for name, size in (("bias", a), ("action_low", a), ("action_high", a)):
            if getattr(self, name).shape != (size,):
                raise BadInput(f"{name} has shape {getattr(self, name).shape}, expected ({size},)")
        if len(self.feature_names) != n or len(self.action_names) != a:
            raise BadInput("feature or action names do not match the dimensions")
        for what, texts in (("env", [self.env]), ("observation_keys", self.observation_keys),
                            ("feature_names", self.feature_names), ("action_names", self.action_names)):
            for i, text in enumerate(texts):
                problem = text_problem(text)
                if problem:
                    raise BadInput(f"{what}[{i}] {problem}" if what != "env" else f"env {problem}")
        arrays = [self.coefficients, self.bias, self.action_low, self.action_high]
        arrays += [layer.weight for layer in self.gate] + [layer.bias for layer in self.gate]
        if not all(np.isfinite(x).all() for x in arrays):
            raise BadInput("policy holds a non-finite weight (NaN or Inf)")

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
        return sum(layer.in_dim * layer.out_dim for layer in self.gate)

    @property
    def macs_per_step(self) -> int:
        """Multiply-adds of one step: the gate, then one |A| x n product (one sub-policy)."""
        return self.gate_macs + self.act_dim * self.obs_dim

    @property
    def gate_parameter_count(self) -> int:
        return sum(layer.weight.size + layer.bias.size for layer in self.gate)

    @property
    def weight_bytes(self) -> int:
        """float32 bytes of every constant the deployed controller holds."""
        return 4 * (self.gate_parameter_count + self.coefficients.size + self.bias.size + 2 * self.act_dim)

    @property
    def scratch_bytes(self) -> int:
        """Two ping-pong float32 buffers of the widest gate layer (stack space per call)."""
        return 4 * 2 * max(layer.out_dim for layer in self.gate)


def from_checkpoint(ckpt) -> PiecewiseLinearPolicy:  # ckpt: hcexport.formats.checkpoint.Checkpoint
    """Read the piecewise-linear form out of a loaded checkpoint (the only torch contact)."""
    from hcexport.formats.checkpoint import build_actor

    actor = build_actor(ckpt)
    coefficients, bias = actor.piecewise_linear()
    layers = [m for m in actor.gate if hasattr(m, "weight")]
    gate = tuple(DenseLayer(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in layers)
    task = ckpt.task
    return PiecewiseLinearPolicy(
        env=task.env,
        observation_keys=task.observation_keys,
        feature_names=task.feature_names,
        action_names=task.action_names,
        action_low=np.asarray(task.action_low, np.float32),
        action_high=np.asarray(task.action_high, np.float32),
        gate=gate,
        coefficients=coefficients.numpy(),
        bias=bias.numpy(),
        source_sha256=ckpt.sha256,
        provenance={"training": ckpt.training, "evaluation": ckpt.evaluation,
                    "checkpoint_hcexport_version": ckpt.hcexport_version},
    )
