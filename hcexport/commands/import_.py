"""``hcexport import``: a checkpoint from a policy trained elsewhere (hcexport.formats.importers).

    import torch STATE_DICT --architecture ARCH.json --env ENV -o MODEL.pt [--map NEW=OLD,...]
    import arrays ARRAYS.npz --env ENV -o MODEL.pt

The task's contract (its observation keys, feature and action names, action bounds) is the
simulator's (hcexport.sim.envs.spec); the importers check the policy against it and write the
checkpoint through checkpoint.save and checkpoint.load.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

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


def _task(spec: envs.TaskSpec) -> TaskContract:
    return TaskContract(env=spec.env, observation_keys=spec.observation_keys, feature_names=spec.feature_names,
                        action_names=spec.action_names, action_low=spec.action_low, action_high=spec.action_high)
