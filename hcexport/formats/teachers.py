"""Teachers for `hcexport imitate`: trained policies read without trusting them.

A teacher labels observations (float32 [B, n], hcexport's observation order: sim.envs.flatten)
with its deterministic action. Every teacher answers in the same space, the HC's own: the
*scaled* action s in [-1, 1] (the task's action is low + (s + 1) / 2 * (high - low)), and, where
the teacher's action is tanh of something, that pre-tanh value u (s = tanh(u)), which the student
fits directly (learn/imitate).

    kind       read from                               s                          u (pre-tanh)
    hc         an hcexport checkpoint (checkpoint.load) tanh(theta_k x + b)        theta_k x + b
    onnx       one float input [B|1, n] -> one float   scaled from task units     none
               output [B|1, |A|], in task units
    sb3-sac    a Stable-Baselines3 SAC zip             tanh(mu(latent_pi(x)))     mu(latent_pi(x))
    sb3-td3    a Stable-Baselines3 TD3 zip             tanh(last Linear)          the last Linear
    sb3-ppo    a Stable-Baselines3 PPO zip             clip(action_net(..), low, high), scaled   none
    callable   a Python function obs [n] -> action [|A|] in task units (the Python API)          none

Nothing is unpickled. An SB3 zip is an outer zip of ``data`` (JSON: this reader takes only the
policy class's ``__module__``, ``policy_kwargs``' plain entries and ``use_sde``, never a
``:serialized:`` field), ``policy.pth`` (a torch.save state dict, read by checkpoint.read_state_dict:
the zip and pickle scan, hcexport's weights-only unpickler) and files it ignores. The spaces come
from the task, not from the zip. The MLP is run in numpy, float32, as SB3's ``predict(...,
deterministic=True)`` computes it; tested against SB3 2.9.2 (stable-baselines3==2.9.2, the
``bench`` extra), MlpPolicy with the default FlattenExtractor, any net_arch, ReLU or Tanh.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats import checkpoint

MAX_TEACHER_BYTES = 256 * 1024 * 1024
MAX_JSON_BYTES = 16 * 1024 * 1024
KINDS = ("hc", "onnx", "sb3-sac", "sb3-td3", "sb3-ppo", "callable")

Label = Callable[[np.ndarray], tuple[np.ndarray, "np.ndarray | None"]]


@dataclass(frozen=True)
class Teacher:
    kind: str
    source: str
    """The file (or the callable's name)."""
    sha256: str | None
    """Of the file's bytes; None for a callable."""
    obs_dim: int
    act_dim: int
    _label: Label = field(repr=False)
    info: dict[str, Any] = field(default_factory=dict)
    """Plain data about the teacher (its layers, the SB3 version), recorded in the checkpoint."""

    def label(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The scaled actions s in [-1, 1] (float64 [B, |A|]) at ``obs`` (float32 [B, n]) and the
        pre-tanh values where the teacher has them; a non-finite answer is one line (exit 2)."""
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        s, u = self._label(x)
        s = np.asarray(s, np.float64)
        for what, v in (("action", s), ("pre-tanh action", u)):
            if v is None:
                continue
            if v.shape != (len(x), self.act_dim):
                raise BadInput(f"teacher {self.source!r} gave {what}s of shape {list(v.shape)}, expected "
                               f"[{len(x)}, {self.act_dim}]")
            bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
            if bad.size:
                raise BadInput(f"teacher {self.source!r} gave a non-finite {what} {short_repr(v[bad[0]].tolist())} "
                               f"at observation {short_repr(x[bad[0]].tolist(), 80)}; refused")
        return np.clip(s, -1.0, 1.0), (None if u is None else np.asarray(u, np.float64))


def _to_scaled(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Task units -> [-1, 1] (the inverse of policy.scale_action), clipped: the task clips too."""
    a = np.asarray(a, np.float64)
    return np.clip(2.0 * (a - low) / (high - low) - 1.0, -1.0, 1.0)


def _read(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise BadInput(f"teacher {str(path)!r}: {'no such file' if not path.exists() else 'is not a regular file'}")
    size = path.stat().st_size
    if size > MAX_TEACHER_BYTES or size == 0:
        raise BadInput(f"teacher {str(path)!r} is {size} bytes; a {what} of 1 .. {MAX_TEACHER_BYTES} bytes expected")
    data = path.read_bytes()
    if len(data) != size:
        raise BadInput(f"teacher {str(path)!r} changed while it was read")
    return data


def detect(path: Path) -> str:
    """The teacher kind of a file: an SB3 zip (``data`` and ``policy.pth`` at its top), an
    hcexport checkpoint (a torch.save zip), or ONNX (anything else is tried as ONNX)."""
    head = b""
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(4)
    if head[:2] == b"PK":
        try:
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError) as e:
            raise BadInput(f"teacher {str(path)!r} is a corrupt zip file ({str(e)[:120]})") from None
        return "sb3" if {"data", "policy.pth"} <= names else "hc"
    return "onnx"


def read(path: str | Path, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray) -> Teacher:
    """The teacher in file ``path`` (detect), checked against the task's sizes and bounds."""
    path = Path(path)
    if not path.exists():
        raise BadInput(f"teacher {str(path)!r}: no such file")
    kind = detect(path)
    if kind == "sb3":
        return from_sb3(path, obs_dim, act_dim, low, high)
    if kind == "hc":
        return from_checkpoint(path, obs_dim, act_dim)
    return from_onnx(path, obs_dim, act_dim, low, high)


# -- an hcexport checkpoint -----------------------------------------------------------------


def from_checkpoint(path: Path, obs_dim: int, act_dim: int) -> Teacher:
    """An HC policy as teacher (checkpoint.load and to_policy: no torch): its deployed action."""
    ckpt = checkpoint.load(path)
    pol = checkpoint.to_policy(ckpt)
    if (pol.obs_dim, pol.act_dim) != (obs_dim, act_dim):
        raise BadInput(f"teacher {str(path)!r} reads {pol.obs_dim} features and gives {pol.act_dim} actions; the task "
                       f"has {obs_dim} and {act_dim}")
    if pol.tree is not None:
        raise BadInput(f"teacher {str(path)!r} has a tree gate; give the neural checkpoint it was distilled from")
    layers = [(lay.weight, lay.bias) for lay in pol.gate]

    def label(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = x
        for i, (w, b) in enumerate(layers):
            h = h @ w.T + b
            if i < len(layers) - 1:
                h = np.maximum(h, np.float32(0))
        k = np.argmax(h, axis=1)  # the first maximum, as every backend
        u = pol.coefficients[k] @ x[:, :, None]
        pre = u[:, :, 0] + pol.bias
        return np.tanh(pre.astype(np.float64)), pre.astype(np.float64)

    return Teacher("hc", str(path), ckpt.sha256, obs_dim, act_dim, label,
                   {"num_subpolicies": pol.num_subpolicies, "env": pol.env})


# -- ONNX -------------------------------------------------------------------------------------


def from_onnx(path: Path, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray) -> Teacher:
    """A plain actor as one self-contained ONNX graph: one float32 input [B or 1, n] (or [n]) and
    one float32 output [B or 1, |A|] (or [|A|]) in the task's action units. External data is
    refused (it names files to read: CVE-2022-25882, CVE-2024-27318); the session is built from
    the checked bytes, never from the path."""
    import onnx
    import onnxruntime as ort

    raw = _read(path, "ONNX model")
    name = str(path)
    try:
        model = onnx.load_model_from_string(raw)
    except Exception as e:  # protobuf's DecodeError and friends: any unparsable file
        why = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        raise BadInput(f"teacher {name!r} is not an ONNX model ({why})") from None
    if not model.graph.node:
        raise BadInput(f"teacher {name!r} is not an ONNX model (no graph nodes)")

    def tensors(graph: Any) -> Any:
        yield from graph.initializer
        for node in graph.node:
            for att in node.attribute:
                if att.HasField("t"):
                    yield att.t
                yield from att.tensors
                if att.HasField("g"):
                    yield from tensors(att.g)
                for g in att.graphs:
                    yield from tensors(g)

    for t in tensors(model.graph):
        if t.data_location == onnx.TensorProto.EXTERNAL or len(t.external_data):
            raise BadInput(f"teacher {name!r}: tensor {short_repr(t.name)} lives in external data; refused (save the "
                           f"model self-contained: onnx.save(model, path, save_as_external_data=False))")
    inits = {t.name for t in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in inits]
    outputs = list(model.graph.output)

    def shape_of(v: Any) -> tuple[int, list[int | None]]:
        tt = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim]
        return tt.elem_type, dims

    if len(inputs) != 1 or len(outputs) != 1:
        raise BadInput(f"teacher {name!r} has {len(inputs)} inputs and {len(outputs)} outputs; expected one observation "
                       f"input and one action output")
    for v, what, size in ((inputs[0], "input", obs_dim), (outputs[0], "output", act_dim)):
        elem, dims = shape_of(v)
        if elem != onnx.TensorProto.FLOAT:
            raise BadInput(f"teacher {name!r}: its {what} {short_repr(v.name)} is of ONNX type {elem}, expected float32 (1)")
        ok = (len(dims) == 1 and dims[0] == size) or (len(dims) == 2 and dims[1] == size and dims[0] in (None, 1))
        if not ok:
            shown = ["?" if d is None else d for d in dims]
            raise BadInput(f"teacher {name!r}: its {what} {short_repr(v.name)} has shape {shown}, expected [batch, {size}] "
                           f"(the task's {'observation' if what == 'input' else 'action'} size {size})")
    _, in_dims = shape_of(inputs[0])
    batched = len(in_dims) == 2 and in_dims[0] is None
    flat = len(in_dims) == 1
    try:
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        session = ort.InferenceSession(raw, opts, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise BadInput(f"teacher {name!r}: onnxruntime refuses it ({str(e).splitlines()[0][:160]})") from None
    in_name, out_name = inputs[0].name, outputs[0].name
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)

    def run(x: np.ndarray) -> np.ndarray:
        try:
            if batched:
                return np.asarray(session.run([out_name], {in_name: x})[0]).reshape(len(x), act_dim)
            rows = [np.asarray(session.run([out_name], {in_name: r if flat else r[None]})[0]).reshape(act_dim) for r in x]
            return np.array(rows).reshape(len(x), act_dim)
        except Exception as e:
            raise BadInput(f"teacher {name!r} failed to run in onnxruntime ({str(e).splitlines()[0][:160]})") from None

    def label(x: np.ndarray) -> tuple[np.ndarray, None]:
        a = run(x).astype(np.float64)
        if not np.isfinite(a).all():
            return a, None  # Teacher.label names the state
        return _to_scaled(a, lo, hi), None

    return Teacher("onnx", name, hashlib.sha256(raw).hexdigest(), obs_dim, act_dim, label,
                   {"input": in_name, "output": out_name, "batched": batched})


# -- a Python callable ----------------------------------------------------------------------


def from_callable(fn: Callable[[np.ndarray], Any], obs_dim: int, act_dim: int, low: np.ndarray,
                  high: np.ndarray) -> Teacher:
    """``fn(obs)``: one float32 observation [n] in, the action [|A|] in the task's units out."""
    if not callable(fn):
        raise BadInput(f"teacher {short_repr(fn)} is not callable; expected a function obs -> action")
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    name = getattr(fn, "__qualname__", type(fn).__name__)

    def label(x: np.ndarray) -> tuple[np.ndarray, None]:
        rows = []
        for r in x:
            a = np.asarray(fn(r.copy()), np.float64).reshape(-1)
            if a.shape != (act_dim,):
                raise BadInput(f"teacher {name!r} returned an action of {a.size} elements; the task has {act_dim}")
            rows.append(a)
        a = np.array(rows)
        return (a if not np.isfinite(a).all() else _to_scaled(a, lo, hi)), None

    return Teacher("callable", name, None, obs_dim, act_dim, label, {})


# -- Stable-Baselines3 ----------------------------------------------------------------------

SB3_MODULES = {"stable_baselines3.sac.policies": "sac", "stable_baselines3.td3.policies": "td3",
               "stable_baselines3.common.policies": "ppo"}
"""The policy class's module (data's policy_class.__module__) -> the algorithm: SAC's and TD3's
MlpPolicy, and the ActorCriticPolicy PPO's MlpPolicy is."""
ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"ReLU": lambda h: np.maximum(h, np.float32(0)),
                                                            "Tanh": np.tanh}
DEFAULT_ACTIVATION = {"sac": "ReLU", "td3": "ReLU", "ppo": "Tanh"}
"""SB3's default activation_fn for each MlpPolicy (sac/policies.py, td3/policies.py:
nn.ReLU; common/policies.ActorCriticPolicy: nn.Tanh)."""
HARMLESS_KWARGS = {"net_arch", "activation_fn", "log_std_init", "n_critics", "share_features_extractor", "ortho_init",
                   "optimizer_class", "optimizer_kwargs", "normalize_images", "features_extractor_class",
                   "features_extractor_kwargs", "use_sde", "squash_output", "use_expln", "clip_mean", "full_std"}
"""policy_kwargs this reader understands; any other is refused (it may change the forward)."""
_CLASS_RE = re.compile(r"<class '([A-Za-z0-9_.]+)'>")


def _sb3_fail(path: Path, what: str) -> BadInput:
    return BadInput(f"teacher {str(path)!r} (a Stable-Baselines3 zip): {what}")


def _plain_part(value: Any) -> dict[str, Any]:
    """A data entry's plain part: itself when JSON wrote it as it was, else the first-level
    entries data_to_json wrote beside ``:serialized:`` (which is never read)."""
    if not isinstance(value, dict):
        return {}
    return {k: v for k, v in value.items() if not k.startswith(":")}


def from_sb3(path: Path, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray) -> Teacher:
    """A Stable-Baselines3 SAC, TD3 or PPO MlpPolicy zip (``model.save``), read without unpickling."""
    raw = _read(path, "Stable-Baselines3 zip")
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            infos = {i.filename: i for i in z.infolist()}
            for need in ("data", "policy.pth"):
                if need not in infos:
                    raise _sb3_fail(path, f"has no {need!r} entry")
            total = sum(i.file_size for i in infos.values())
            if total > MAX_TEACHER_BYTES or infos["data"].file_size > MAX_JSON_BYTES:
                raise _sb3_fail(path, f"unpacks to {total} bytes, over the limit (possible zip bomb)")
            data_bytes = z.read("data")
            policy_bytes = z.read("policy.pth")
            version = z.read("_stable_baselines3_version").decode("utf-8", "replace")[:40].strip() \
                if "_stable_baselines3_version" in infos else "unknown"
    except BadInput:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, NotImplementedError, OverflowError, RuntimeError) as e:
        raise _sb3_fail(path, f"is a corrupt zip file ({str(e)[:120]})") from None
    try:
        data = json.loads(data_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise _sb3_fail(path, f"its 'data' entry is not JSON ({str(e)[:100]})") from None
    if not isinstance(data, dict):
        raise _sb3_fail(path, "its 'data' entry is not a JSON object")
    module = _plain_part(data.get("policy_class")).get("__module__")
    algo = SB3_MODULES.get(module) if isinstance(module, str) else None
    if algo is None:
        raise _sb3_fail(path, f"its policy class is from module {short_repr(module)}; this reader takes SAC, TD3 and PPO "
                              f"MlpPolicy ({', '.join(SB3_MODULES)})")
    if data.get("use_sde") is True:
        raise _sb3_fail(path, "was trained with gSDE (use_sde); its deterministic action is not read here")
    kwargs = data.get("policy_kwargs", {})
    kwargs = _plain_part(kwargs) if isinstance(kwargs, dict) else {}
    unknown = sorted(set(kwargs) - HARMLESS_KWARGS)
    if unknown:
        raise _sb3_fail(path, f"policy_kwargs holds {short_repr(unknown)}, which this reader does not know; refused")
    extractor = kwargs.get("features_extractor_class")
    if extractor is not None and "FlattenExtractor" not in str(extractor):
        raise _sb3_fail(path, f"features extractor {short_repr(extractor)}; only the default FlattenExtractor is read")
    if kwargs.get("squash_output") is True or kwargs.get("use_sde") is True:
        raise _sb3_fail(path, "policy_kwargs asks for squash_output or use_sde; not read here")
    activation = DEFAULT_ACTIVATION[algo]
    if "activation_fn" in kwargs:
        m = _CLASS_RE.fullmatch(str(kwargs["activation_fn"]))
        activation = m.group(1).rsplit(".", 1)[-1] if m else str(kwargs["activation_fn"])
        if activation not in ACTIVATIONS:
            raise _sb3_fail(path, f"activation {short_repr(activation)}; this reader runs {', '.join(ACTIVATIONS)}")
    state = _sb3_state_dict(path, policy_bytes)
    layers, out, pre_is_tanh = _sb3_layers(path, algo, state, obs_dim, act_dim)
    act = ACTIVATIONS[activation]
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)

    def label(x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        h = x
        for w, b in layers:
            h = act(h @ w.T + b)
        y = (h @ out[0].T + out[1]).astype(np.float64)
        if not np.isfinite(y).all():
            return y, None
        if pre_is_tanh:  # SAC and TD3 act in [-1, 1]: SB3 unscales tanh(y) onto the task's bounds
            return np.tanh(y), y
        return _to_scaled(np.clip(y, lo, hi), lo, hi), None  # PPO: predict clips the mean to the bounds

    sizes = [int(w.shape[0]) for w, _ in layers]
    return Teacher(f"sb3-{algo}", str(path), hashlib.sha256(raw).hexdigest(), obs_dim, act_dim, label,
                   {"sb3_version": version, "algorithm": algo, "hidden": sizes, "activation": activation})


def _sb3_state_dict(path: Path, policy_bytes: bytes) -> dict[str, np.ndarray]:
    """policy.pth through checkpoint.read_state_dict (the zip and pickle scan, hcexport's
    weights-only unpickler), from a private temporary copy; every tensor float32 and finite."""
    with tempfile.TemporaryDirectory(prefix="hcexport-sb3-") as tmp:
        p = Path(tmp) / "policy.pth"
        p.write_bytes(policy_bytes)
        try:
            tensors, _, _ = checkpoint.read_state_dict(p)
            arrays = {k: t for k, t in tensors.items()}
            out: dict[str, np.ndarray] = {}
            for k, t in arrays.items():
                if t.dtype != "float32":
                    raise _sb3_fail(path, f"policy.pth's {short_repr(k)} is {t.dtype}, expected float32")
                out[k] = np.array(t.values, np.float32)
        except BadCheckpoint as e:
            msg = str(e).replace(f"checkpoint {str(p)!r}: ", "")
            raise _sb3_fail(path, f"policy.pth: {msg}") from None
    for k, v in out.items():
        if not np.isfinite(v).all():
            raise _sb3_fail(path, f"policy.pth's {short_repr(k)} holds a non-finite value; refused")
    return out


def _sb3_layers(path: Path, algo: str, state: dict[str, np.ndarray], obs_dim: int,
                act_dim: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], tuple[np.ndarray, np.ndarray], bool]:
    """The actor's hidden layers, its output layer and whether the action is tanh of it:
    SAC   actor.latent_pi.{0,2,..} (Linear, activation), actor.mu          tanh
    TD3   actor.mu.{0,2,..,2L} (Linear, activation, .., Linear, Tanh)       tanh
    PPO   mlp_extractor.policy_net.{0,2,..}, action_net                     none"""
    if algo == "sac":
        prefix, last = "actor.latent_pi.", "actor.mu"
    elif algo == "td3":
        idx = sorted(int(m.group(1)) for k in state if (m := re.fullmatch(r"actor\.mu\.(\d+)\.weight", k)))
        if not idx:
            raise _sb3_fail(path, "policy.pth has no actor.mu.N.weight (not a TD3 MlpPolicy)")
        prefix, last = "actor.mu.", f"actor.mu.{idx[-1]}"
    else:
        prefix, last = "mlp_extractor.policy_net.", "action_net"
    hidden_idx = sorted(int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"(\d+)\.weight", k)))
    if algo == "td3":
        hidden_idx = hidden_idx[:-1]
    if hidden_idx != list(range(0, 2 * len(hidden_idx), 2)):
        raise _sb3_fail(path, f"policy.pth's {prefix}* layers are {hidden_idx}; expected Linear layers at 0, 2, 4, ...")
    layers = []
    width = obs_dim
    for i in hidden_idx:
        w, b = state.get(f"{prefix}{i}.weight"), state.get(f"{prefix}{i}.bias")
        if w is None or b is None or w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            got = None if w is None else list(w.shape)
            raise _sb3_fail(path, f"policy.pth's {prefix}{i}.weight is {got}, expected [*, {width}] (the task has "
                                  f"{obs_dim} features)")
        layers.append((w, b))
        width = w.shape[0]
    w, b = state.get(f"{last}.weight"), state.get(f"{last}.bias")
    if w is None or b is None or w.shape != (act_dim, width) or b.shape != (act_dim,):
        got = None if w is None else list(w.shape)
        raise _sb3_fail(path, f"policy.pth's {last}.weight is {got}, expected [{act_dim}, {width}] (the task has "
                              f"{act_dim} actions)")
    return layers, (w, b), algo in ("sac", "td3")
