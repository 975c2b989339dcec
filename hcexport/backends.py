"""One Policy interface over torch, a numpy float64 reference, onnxruntime and compiled C (and,
for --precision int8, the numpy integer reference and the fixed-point C).

    act(obs)               -> (action [N, |A|], k [N])   batched; a 1-D observation is a batch of one
    logits(obs)            -> [N, d_G]
    act_subpolicy(k, obs)  -> (action [N, |A|], k [N])   the gate's choice forced to k

Every backend picks the first maximal logit and applies the same action formula,
low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 * (high - low) (hcexport.policy), with
low and high from the checkpoint or manifest. With the range guard on, act answers a finite
observation outside the training ranges with the safe action and ERR_OUT_OF_RANGE
(PiecewiseLinearPolicy.guard), as the compiled C does; torch, the trained actor, has no guard.
Observations are float32 for all of them. The compiled C is hcexport.targets.c.build.CPolicy,
which has the same methods; the one factory that builds any of them from checked files is
hcexport.trusted.make_backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from hcexport import reference
from hcexport.policy import PiecewiseLinearPolicy, as_batch, deployed_action, pre_activation
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy

ERR_BAD_SUBPOLICY = -4


class Policy(Protocol):
    name: str

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def logits(self, obs: np.ndarray) -> np.ndarray: ...

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class NumpyPolicy:
    """The float64 reference (hcexport.reference): float32 weights and inputs, every operation
    in float64."""

    name = "numpy"

    def __init__(self, policy: PiecewiseLinearPolicy) -> None:
        self.policy = policy

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return reference.gate_forward(self.policy, as_batch(obs, self.policy.obs_dim)).logits

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.policy.obs_dim)
        return reference.act_subpolicy(self.policy, k, x), np.broadcast_to(np.asarray(k, np.int64), (len(x),)).copy()

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        actions, k = reference.act(self.policy, obs)
        return self.policy.guard(obs, actions, k)


class TorchPolicy:
    """The trained actor itself, deterministic: what the checkpoint does in PyTorch.

    Every call runs on one intra-op thread. With two, torch splits a batch between threads,
    and the first call in a process sometimes computed tanh on the second half about 1e-4
    off (9.07e-5 at most on 10^4 observations, seen in CI and reproduced here under load;
    never with one thread): the reference must be the same function on every call.
    """

    name = "torch"

    def __init__(self, ckpt) -> None:  # ckpt: hcexport.formats.checkpoint.Checkpoint
        import torch

        from hcexport.formats.checkpoint import build_actor
        from hcexport.model import deployed_action

        self._torch = torch
        self._action = deployed_action
        self.actor = build_actor(ckpt)
        self.obs_dim = ckpt.arch.obs_dim
        self._d_g = ckpt.arch.num_subpolicies
        self._low = torch.from_numpy(np.array(ckpt.task.action_low, np.float32))
        self._high = torch.from_numpy(np.array(ckpt.task.action_high, np.float32))

    def logits(self, obs: np.ndarray) -> np.ndarray:
        before = self._one_thread()
        try:
            with self._torch.inference_mode():  # no autograd bookkeeping: a third off a batch-1 step
                return self.actor.logits(self._torch.from_numpy(as_batch(obs, self.obs_dim))).numpy()
        finally:
            self._restore(before)

    def _one_thread(self) -> int:
        """torch on one intra-op thread; returns the count to give back to ``_restore``."""
        before = self._torch.get_num_threads()
        if before != 1:
            self._torch.set_num_threads(1)
        return before

    def _restore(self, before: int) -> None:
        if before != 1:
            self._torch.set_num_threads(before)

    def _act(self, x: np.ndarray, k: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The actor's deterministic action: the one-hot of the first maximal logit
        (hcexport.model.first_argmax_onehot, whose two steps are spelled out here so that k
        comes without a second argmax), or of the forced ``k``. A batch-1 call is one control
        step, so this is written for the per-op overhead: no imports or generators per call."""
        torch = self._torch
        before = self._one_thread()
        try:
            with torch.inference_mode():
                xt = torch.from_numpy(as_batch(x, self.obs_dim))
                if k is None:
                    kk = torch.argmax(self.actor.logits(xt), dim=-1)
                else:
                    kk = torch.from_numpy(np.broadcast_to(np.asarray(k, np.int64), (len(xt),)).copy())
                onehot = torch.nn.functional.one_hot(kk, self._d_g).to(torch.float32)
                pre = self.actor.pre_activation(xt, onehot)
                return self._action(pre, self._low, self._high).numpy(), kk.numpy()
        finally:
            self._restore(before)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._act(obs, None)

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The trained actor's action with the gate's choice forced to sub-policy k."""
        return self._act(obs, np.asarray(k))


class OnnxPolicy:
    """onnxruntime runs gate.onnx; the chosen sub-policy's coefficients give the action, in
    float32 as a runtime beside the ONNX gate would compute it."""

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
        return self.policy.guard(x, self.act_subpolicy(k, x)[0], k.astype(np.int64))

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.policy.obs_dim)
        kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),)).copy()
        p = self.policy
        action = deployed_action(pre_activation(p.coefficients, p.bias, kk, x), p.action_low, p.action_high)
        return action.astype(np.float32), kk


class QuantNumpyPolicy:
    """The integer controller's numpy reference (hcexport.quant.scheme), which the fixed-point C
    matches bit for bit: ``act`` is NAME_act (float32 edges, integer step); ``logits`` the
    integer logits times the one logit scale; ``act_subpolicy`` NAME_act_subpolicy_q32 on the
    quantised observation, its action converted at the edge (a non-finite row: the safe action
    and ERR_NONFINITE_INPUT; a sub-policy outside [0, d_G): the safe action and -4)."""

    name = "numpy-int8"

    def __init__(self, qp: QuantizedPolicy) -> None:
        self.qp = qp

    def logits_q(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(int32 logits [N, d_G] (zeros for a non-finite row), k or ERR_NONFINITE_INPUT)."""
        x = as_batch(obs, self.qp.obs_dim)
        bad = scheme.nonfinite_rows(x)
        _, logits = scheme.gate_q(self.qp, scheme.quantize_obs(self.qp, x))
        logits = np.where(bad[:, None], 0, logits)
        k = np.where(bad, np.int64(scheme.ERR_NONFINITE_INPUT), scheme.argmax_first(logits))
        return logits.astype(np.int32), k

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return self.logits_q(obs)[0].astype(np.float64) * self.qp.logit_scale

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return scheme.act(self.qp, as_batch(obs, self.qp.obs_dim))

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.qp.obs_dim)
        kk = np.broadcast_to(np.asarray(k, np.int64), (len(x),)).copy()
        bad = scheme.nonfinite_rows(x)
        outside = (kk < 0) | (kk >= self.qp.num_subpolicies)
        action_q = scheme.act_subpolicy_q32(self.qp, np.where(outside, 0, kk), scheme.quantize_obs32(self.qp, x))
        action = scheme.dequantize_action(self.qp, action_q)
        action[bad | outside] = self.qp.safe_action
        code = np.where(bad, np.int64(scheme.ERR_NONFINITE_INPUT), np.where(outside, np.int64(ERR_BAD_SUBPOLICY), kk))
        return action, code
