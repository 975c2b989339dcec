"""One Policy interface over torch, a numpy float64 reference, onnxruntime and compiled C.

    act(obs)    -> (action [N, |A|], k [N])   batched; a 1-D observation is a batch of one
    logits(obs) -> [N, d_G]

Every backend picks the first maximal logit and applies the same action formula,
low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 * (high - low), with low and high from the
checkpoint or manifest. Observations are float32 for all of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import action_from_pre, gate_forward

NAMES = ("torch", "numpy", "onnx", "c")


class Policy(Protocol):
    name: str

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def logits(self, obs: np.ndarray) -> np.ndarray: ...

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def as_batch(obs: np.ndarray, obs_dim: int) -> np.ndarray:
    x = np.asarray(obs, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != obs_dim:
        raise BadInput(f"observations have shape {list(np.shape(obs))}, expected [N, {obs_dim}]")
    return np.ascontiguousarray(x)


class NumpyPolicy:
    """The float64 reference: float32 weights and inputs, every operation in float64."""

    name = "numpy"

    def __init__(self, policy: PiecewiseLinearPolicy) -> None:
        self.policy = policy
        self._coef = policy.coefficients.astype(np.float64)
        self._bias = policy.bias.astype(np.float64)
        self._low = policy.action_low.astype(np.float64)
        self._high = policy.action_high.astype(np.float64)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return gate_forward(self.policy, as_batch(obs, self.policy.obs_dim)).logits

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions float64 [N, act_dim] of sub-policy k (one k, or one per row), k [N])."""
        x = as_batch(obs, self.policy.obs_dim).astype(np.float64)
        kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),))
        pre = np.einsum("ban,bn->ba", self._coef[kk], x) + self._bias
        return action_from_pre(pre, self._low, self._high), kk.copy()

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.policy.obs_dim)
        k = np.argmax(self.logits(x), axis=1)
        return self.act_subpolicy(k, x)[0], k


class TorchPolicy:
    """The trained actor itself, deterministic: what the checkpoint does in PyTorch."""

    name = "torch"

    def __init__(self, ckpt) -> None:  # ckpt: hcexport.formats.checkpoint.Checkpoint
        import torch

        from hcexport.formats.checkpoint import build_actor

        self._torch = torch
        self.actor = build_actor(ckpt)
        self.obs_dim = ckpt.arch.obs_dim
        self._low = torch.tensor(ckpt.task.action_low, dtype=torch.float32)
        self._high = torch.tensor(ckpt.task.action_high, dtype=torch.float32)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            return self.actor.logits(self._torch.from_numpy(as_batch(obs, self.obs_dim))).numpy()

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from hcexport.model import deployed_action, first_argmax_onehot

        torch = self._torch
        with torch.no_grad():
            x = torch.from_numpy(as_batch(obs, self.obs_dim))
            onehot = first_argmax_onehot(self.actor.logits(x))
            pre = self.actor.pre_activation(x, onehot)
            return deployed_action(pre, self._low, self._high).numpy(), onehot.argmax(-1).numpy()

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The trained actor's action with the gate's choice forced to sub-policy k."""
        from hcexport.model import deployed_action

        torch = self._torch
        with torch.no_grad():
            x = torch.from_numpy(as_batch(obs, self.obs_dim))
            kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),)).copy()
            onehot = torch.nn.functional.one_hot(torch.from_numpy(kk), self.actor.arch.num_subpolicies)
            pre = self.actor.pre_activation(x, onehot.to(torch.float32))
            return deployed_action(pre, self._low, self._high).numpy(), kk


class OnnxPolicy:
    """onnxruntime runs gate.onnx; the chosen sub-policy's coefficients give the action."""

    name = "onnx"

    def __init__(self, gate_onnx: bytes | Path, policy: PiecewiseLinearPolicy) -> None:
        """``gate_onnx``: the model's bytes (as checked by hcexport.trusted), or a path (tests)."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        model = gate_onnx if isinstance(gate_onnx, bytes) else str(gate_onnx)
        self.session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        self.policy = policy

    def _run(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        logits, k = self.session.run(["logits", "subpolicy"], {"obs": as_batch(obs, self.policy.obs_dim)})
        return logits, k

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return self._run(obs)[0]

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.policy.obs_dim)
        _, k = self._run(x)
        return self.act_subpolicy(k, x)[0], k.astype(np.int64)

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The action of sub-policy k (one k, or one per row), in float32 as deployed beside ONNX."""
        x = as_batch(obs, self.policy.obs_dim)
        kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),))
        p = self.policy
        pre = np.einsum("ban,bn->ba", p.coefficients[kk], x) + p.bias
        action = p.action_low + (np.tanh(pre) + np.float32(1.0)) / np.float32(2.0) * (p.action_high - p.action_low)
        return action.astype(np.float32), kk.copy()


class CBackend:
    """The generated C, built into a shared library and called in batches through ctypes."""

    name = "c"

    def __init__(self, c_dir: Path, c_name: str, policy: PiecewiseLinearPolicy, build_dir: Path) -> None:
        from hcexport.targets.c.build import CPolicy

        self.impl = CPolicy.build(Path(c_dir), c_name, policy.obs_dim, policy.act_dim, policy.num_subpolicies,
                                  Path(build_dir))

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return self.impl.logits(obs)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.impl.act(obs)

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.impl.act_subpolicy(k, obs)
