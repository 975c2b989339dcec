"""`hcexport import torch` and `hcexport import arrays` (issue 29): every bad input is one line,
exit 2, and no checkpoint is left (the output is ``e.out``, which the harness requires absent).

The good inputs are the corpus's good checkpoint (cartpole_swingup, 5 features, 1 action, d_G 4,
gate [8]) as a plain state dict and as arrays; each case changes one thing.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np
import payloads
import torch
from cases import ENV, Case, Env

from hcexport.formats import checkpoint, importers


def _state(e: Env) -> collections.OrderedDict:
    ckpt = checkpoint.load(e.good_ckpt)
    return collections.OrderedDict((k, torch.from_numpy(np.array(v))) for k, v in ckpt.actor.items())


def _arch(e: Env, **change) -> Path:
    ckpt = checkpoint.load(e.good_ckpt)
    d = {k: v for k, v in ckpt.arch.to_dict().items() if k not in ("obs_dim", "act_dim")}
    d.update(change)
    p = e.tmp / "arch.json"
    p.write_text(json.dumps(d))
    return p


def _torch(change=None, arch=None, extra: tuple[str, ...] = (), env: str = ENV):
    """A case building the state dict (changed by ``change``) and its argv."""
    def build(e: Env) -> list[str]:
        state = _state(e)
        if change is not None:
            change(state, e)
        torch.save(state, e.tmp / "sd.pt")
        return ["import", "torch", str(e.tmp / "sd.pt"), "--architecture", str(_arch(e, **(arch or {}))), "--env", env,
                "-o", str(e.out), *extra]
    return build


def _arrays(change=None, env: str = ENV, raw: bytes | None = None):
    def build(e: Env) -> list[str]:
        path = e.tmp / "arrays.npz"
        if raw is not None:
            path.write_bytes(raw)
        else:
            arrays = importers.arrays_of(checkpoint.to_policy(checkpoint.load(e.good_ckpt)))
            if change is not None:
                change(arrays, e)
            np.savez(path, **arrays)
        return ["import", "arrays", str(path), "--env", env, "-o", str(e.out)]
    return build


def _set(key, value):
    def change(d, e):
        if value is None:
            del d[key]
        else:
            d[key] = value(d[key]) if callable(value) else value
    return change


def _nan(key):
    def change(d, e):
        v = np.array(d[key]) if isinstance(d[key], np.ndarray) else d[key].clone()
        v.reshape(-1)[0] = float("nan")
        d[key] = v
    return change


def _object_array(d, e):
    d["bias"] = np.array([payloads.Evil(e.canary)], dtype=object)


def _huge_header(e: Env) -> bytes:
    """An .npz whose one member's header claims 10^12 float32 values in 80 bytes."""
    import io
    import zipfile

    header = b"{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000,), }"
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    member = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + b"\0" * 80
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("coefficients.npy", member)
    return buf.getvalue()


def _huge(e: Env) -> list[str]:
    (e.tmp / "arrays.npz").write_bytes(_huge_header(e))
    return ["import", "arrays", str(e.tmp / "arrays.npz"), "--env", ENV, "-o", str(e.out)]


def _evil_state_dict(e: Env) -> list[str]:
    """A state dict whose pickle would run a command."""
    state = _state(e)
    state["bias"] = payloads.Evil(e.canary)  # type: ignore[assignment]
    torch.save(state, e.tmp / "sd.pt")
    return ["import", "torch", str(e.tmp / "sd.pt"), "--architecture", str(_arch(e)), "--env", ENV, "-o", str(e.out)]


def _a_list(e: Env) -> list[str]:
    torch.save([torch.zeros(1)], e.tmp / "sd.pt")
    return ["import", "torch", str(e.tmp / "sd.pt"), "--architecture", str(_arch(e)), "--env", ENV, "-o", str(e.out)]


def _existing(e: Env) -> list[str]:
    argv = _torch()(e)
    e.out.write_bytes(b"keep me")
    return argv


def cases() -> list[Case]:
    see = r"; see docs/checkpoint-schema\.md$"
    rows = [
        # import torch
        ("torch-missing-tensor", _torch(_set("coef_map.bias", None)), r"missing tensor coef_map\.bias;" + ".*" + see),
        ("torch-wrong-shape", _torch(_set("gate.0.weight", torch.zeros(8, 4))),
         r"gate\.0\.weight has shape \[8, 4\], expected \[8, 5\] from the architecture"),
        ("torch-nan", _torch(_nan("gate.2.weight")), r"gate\.2\.weight holds 1 non-finite value\(s\) \(NaN or Inf\), the "
                                                      r"first at \[0, 0\]" + see),
        ("torch-float64", _torch(_set("bias", lambda t: t.double())), r"tensor 'bias' has dtype float64; an HC actor's "
                                                                      r"tensors are float32"),
        ("torch-extra-tensor", _torch(_set("temperature", torch.ones(1))),
         r"holds tensor 'temperature', which is none of an HC actor's"),
        ("torch-map-names-nothing", _torch(extra=("--map", "gate.0.weight=net.0.weight")),
         r"--map gate\.0\.weight=net\.0\.weight: state dict .* holds no tensor 'net\.0\.weight' \(it holds bias, "),
        ("torch-map-onto-unknown", _torch(extra=("--map", "gate.9.weight=gate.0.weight")),
         r"--map gate\.9\.weight=gate\.0\.weight: 'gate\.9\.weight' is none of an HC actor's tensors"),
        ("torch-map-malformed", _torch(extra=("--map", "gate.0.weight")), r"--map item 'gate\.0\.weight': expected NEW=OLD"),
        ("torch-arch-other-dg", _torch(arch={"num_subpolicies": 5}),
         r"gate\.2\.weight has shape \[4, 8\], expected \[5, 8\] from the architecture"),
        ("torch-arch-obs-dim", _torch(arch={"obs_dim": 7}), r"--architecture: obs_dim is 7; task cartpole_swingup has 5"),
        ("torch-arch-extra-key", _torch(arch={"layers": 3}), r"unexpected key 'layers'; the keys are obs_dim, "),
        ("torch-arch-dg-zero", _torch(arch={"num_subpolicies": 0}), r"d_G \(architecture\.num_subpolicies\) is 0, "
                                                                    r"expected >= 1"),
        ("torch-other-task", _torch(env="walker_walk"), r"gate\.0\.weight has shape \[8, 5\], expected \[8, 24\]"),
        ("torch-unknown-task", _torch(env="gym:Nope-v0"), r"unknown task 'gym:Nope-v0'"),
        ("torch-code-in-pickle", _evil_state_dict, r"pickle references posix\.system, which is not a tensor or plain data"),
        ("torch-a-checkpoint", lambda e: ["import", "torch", str(e.ckpt()), "--architecture", str(_arch(e)), "--env", ENV,
                                          "-o", str(e.out)], r"is an hcexport checkpoint already, not a state dict"),
        ("torch-not-a-dict", _a_list, r"holds a list, expected a state dict"),
        ("torch-output-exists", _existing, r"output .* exists; pass --force to replace it"),
        # import arrays
        ("arrays-missing-coefficients", _arrays(_set("coefficients", None)), r"missing array 'coefficients'" + see),
        ("arrays-coefficients-2d", _arrays(_set("coefficients", lambda a: a[0])),
         r"coefficients has shape \[1, 5\], expected \[d_G, \|A\|, n\]" + see),
        ("arrays-coefficients-other-task", _arrays(_set("coefficients", lambda a: np.zeros((4, 1, 6), np.float32))),
         r"coefficients has shape \[4, 1, 6\]: 6 features and 1 actions; task cartpole_swingup has 5 and 1" + see),
        ("arrays-gate-wrong-shape", _arrays(_set("gate.2.weight", lambda a: a[:, :3])),
         r"gate\.2\.weight has shape \[4, 3\], expected \[4, 8\]"),
        ("arrays-gate-gap", _arrays(lambda d, e: d.update({"gate.6.weight": d["gate.2.weight"],
                                                          "gate.6.bias": d["gate.2.bias"]})),
         r"holds gate layers \[0, 2, 6\]; expected gate\.0, gate\.2, gate\.4"),
        ("arrays-gate-bias-missing", _arrays(_set("gate.2.bias", None)),
         r"missing array 'gate\.2\.bias' \(each gate layer" + ".*" + see),
        ("arrays-nan-coefficient", _arrays(_nan("coefficients")), r"coefficients holds 1 non-finite value"),
        ("arrays-inf-bias", _arrays(_set("bias", np.array([np.inf], np.float32))), r"bias holds 1 non-finite value"),
        ("arrays-float64-gate", _arrays(_set("gate.0.weight", lambda a: a.astype(np.float64))),
         r"gate\.0\.weight has dtype float64, expected float32"),
        ("arrays-names-not-the-tasks", _arrays(_set("feature_names", lambda a: np.array(["x", *a[1:]]))),
         r"feature_names\[0\] is 'x'; task cartpole_swingup reads 'cart_position' there"),
        ("arrays-names-reordered", _arrays(_set("feature_names", lambda a: a[::-1].copy())),
         r"feature_names\[0\] is 'pole_angular_velocity'; task cartpole_swingup reads 'cart_position'"),
        ("arrays-action-names", _arrays(_set("action_names", np.array(["push"]))),
         r"action_names are \['push'\]; task cartpole_swingup has \['slide'\]"),
        ("arrays-bounds-outside-task", _arrays(_set("action_high", np.array([2.0], np.float32))),
         r"action bounds \[-1\.0, 2\.0\] of action 0 \(slide\) are not inside task cartpole_swingup's \[-1\.0, 1\.0\]"),
        ("arrays-extra", _arrays(_set("logstd", np.zeros(3, np.float32))), r"holds 'logstd', which is none of"),
        ("arrays-object-array", _arrays(_object_array), r"array 'bias' holds Python objects"),
        ("arrays-huge-header", _huge, r"array 'coefficients' claims shape \[1000000000000\], more than its [0-9]+ bytes hold"),
        ("arrays-not-npz", _arrays(raw=b"not a zip at all"), r"is not a readable \.npz of arrays \(BadZipFile"),
        ("arrays-unknown-task", _arrays(env="cartpole_swingupp"), r"unknown task 'cartpole_swingupp'; did you mean "
                                                                 r"cartpole_swingup"),
    ]
    return [Case(f"import-{name}", build, 2, says, keeps=("out",) if name == "torch-output-exists" else ())
            for name, build, says in rows]
