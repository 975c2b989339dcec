"""``hcexport import``: a checkpoint from a policy trained elsewhere (hcexport.formats.importers).

    import torch STATE_DICT --architecture ARCH.json --env ENV -o MODEL.pt [--map NEW=OLD,...]
    import arrays ARRAYS.npz --env ENV -o MODEL.pt
    from_torch(module, env, out)  from_arrays(arrays, env, out)     the same from Python

The task's contract (its observation keys, feature and action names, action bounds) is the
simulator's (hcexport.sim.envs.spec); the importers check the policy against it and write the
checkpoint through checkpoint.save and checkpoint.load.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadInput
from hcexport.formats import checkpoint, importers
from hcexport.policy import TaskContract
from hcexport.sim import envs


def _summary(ckpt: checkpoint.Checkpoint, out: Path) -> dict[str, Any]:
    arch = ckpt.arch
    return {"output": str(out), "env": ckpt.task.env, "obs_dim": arch.obs_dim, "act_dim": arch.act_dim,
            "num_subpolicies": arch.num_subpolicies, "gate_hidden": list(arch.gate_hidden),
            "sha256": ckpt.sha256, "imported": ckpt.training["imported"]}


def run_torch(state_dict: str | Path, architecture: str | Path, env: str, out: str | Path, mapping: str | None = None,
              force: bool = False) -> dict[str, Any]:
    """A PyTorch HC actor's state dict -> checkpoint ``out``."""
    spec = envs.spec(env)
    arch_given = importers.read_architecture(architecture)
    tensors, info = importers.read_state_dict(state_dict, importers.parse_map(mapping))
    arch = importers.architecture(arch_given, spec, tensors)
    where = f"state dict {str(state_dict)!r}"
    ckpt = importers.from_state_dict(tensors, arch, _task(spec), out, {"from": "torch", **info}, force, where)
    return _summary(ckpt, Path(out))


def run_arrays(arrays_path: str | Path, env: str, out: str | Path, force: bool = False) -> dict[str, Any]:
    """An .npz of the policy's arrays -> checkpoint ``out``."""
    spec = envs.spec(env)
    arrays, info = importers.read_arrays(arrays_path)
    ckpt = importers.from_arrays(arrays, _task(spec), out, {"from": "arrays", **info}, force,
                                 f"arrays {str(arrays_path)!r}")
    return _summary(ckpt, Path(out))


def from_torch(module: Any, env: str, out: str | Path, architecture: dict[str, Any] | None = None,
               mapping: dict[str, str] | None = None, force: bool = False) -> checkpoint.Checkpoint:
    """The Python form of ``import torch``: a torch.nn.Module (or its state_dict()) of an HC actor ->
    checkpoint ``out``, loaded. ``architecture`` as --architecture's JSON (default: num_subpolicies
    and gate_hidden read off the gate's weights); ``mapping`` as --map."""
    state = module.state_dict() if hasattr(module, "state_dict") else dict(module)
    tensors = {}
    for name, t in state.items():
        a = t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)
        tensors[name] = np.ascontiguousarray(a)
    mapping = dict(mapping or {})
    for new, old in mapping.items():
        if old not in tensors:
            raise BadInput(f"mapping {new}={old}: the module holds no tensor {old!r}")
    renamed = {({old: new for new, old in mapping.items()}).get(k, k): v for k, v in tensors.items()}
    spec = envs.spec(env)
    given = architecture if architecture is not None else importers.infer_architecture(renamed)
    arch = importers.architecture(given, spec, renamed, where="architecture")
    info = {"from": "torch", "source": type(module).__name__, "source_sha256": _sha256_of(renamed), "map": mapping}
    return importers.from_state_dict(renamed, arch, _task(spec), out, info, force, "the module")


def from_arrays(arrays: dict[str, Any], env: str, out: str | Path, force: bool = False) -> checkpoint.Checkpoint:
    """The Python form of ``import arrays``: a dict of the .npz's arrays -> checkpoint ``out``, loaded."""
    info = {"from": "arrays", "source": "arrays", "source_sha256": _sha256_of(arrays)}
    return importers.from_arrays({k: np.asarray(v) for k, v in arrays.items()}, _task(envs.spec(env)), out, info,
                                 force, "the arrays")


def _sha256_of(arrays: dict[str, Any]) -> str:
    """sha256 over the names, dtypes, shapes and bytes of arrays in name order (an in-memory source)."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{list(a.shape)}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _task(spec: envs.TaskSpec) -> TaskContract:
    return TaskContract(env=spec.env, observation_keys=spec.observation_keys, feature_names=spec.feature_names,
                        action_names=spec.action_names, action_low=spec.action_low, action_high=spec.action_high)
