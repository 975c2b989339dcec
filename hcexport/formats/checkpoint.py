"""Versioned, code-free checkpoints of HC actors.

Format ``hcexport-checkpoint/1``: a torch.save (zip) file holding one dict of tensors, numbers,
strings, lists and dicts only:

    format          "hcexport-checkpoint/1"
    hcexport_version
    architecture    Architecture.to_dict(): obs_dim, act_dim, num_subpolicies, gate_hidden, ...
    actor           state dict of HCActor: gate.*, coef_map.*, bias, logstd_net.* (float32)
    task            env, observation_keys, feature_names, action_names, action_low, action_high
    training        config (dict), seed (int), steps (int)
    evaluation      returns (list of float), seeds (list of int)

A checkpoint written by ``hcexport distill`` has two more keys (``save_tree``), both or neither:

    gate            "tree": the deployed gate is a decision tree (hcexport.tree), not the MLP
    tree            nodes (TreeGate.to_dict: feature, threshold (float32 values), left, right,
                    leaf), feature_names (must be the task's), num_subpolicies (must be d_G),
                    distilled_from (sha256 of the checkpoint it came from), distillation (plain
                    data: how it was fitted and what it measured)

Everything else is the source checkpoint's, unchanged: the actor (so the coefficients and bias
are bit for bit the neural policy's, and its gate MLP is kept to measure the tree's fidelity),
the task, training and evaluation. A reader that predates trees refuses such a file ("unexpected
key"), so it can never be mistaken for the neural policy.

The keys, their limits and the checks of what was read are hcexport.formats.schema's.

Loading never runs code, and needs no torch. The file is read once; those bytes are checked as
a torch.save zip and its pickle scanned statically (hcexport.formats.torchzip), then read by
hcexport's own weights-only unpickler (hcexport.formats.unpickler), and only the actor's tensors
are built, after the schema is checked, as the same values torch.load gives, bit for bit
(tests/test_checkpoint_reader.py). The sha256 that becomes the policy's ``source_sha256`` is of
those bytes too.

Every reader is bounded by the file (issue 24; the limits are hcexport.formats.torchzip's): no tensor has more
elements than its storage holds (zero or overlapping strides that would expand one are
refused) and the actor's tensors together are built to at most the file's size; the pickle has
at most MAX_PICKLE_BYTES and MAX_PICKLE_OPS opcodes; integers fit 64 bits; dict keys are strings
or integers; and every top-level value (and read_plain's whole object) expands to at most
MAX_PLAIN_SIZE values and characters, nested at most MAX_NESTING deep, measured by
``plain_nodes``, which visits each object once, before anything (a schema message's repr, the
plain-data check, a manifest's json.dumps) walks it.

Where torch is needed anyway (``build_actor``: the torch backend and ``evaluate``; snapshots;
``with_ranges``) torch.load(..., weights_only=True) also reads the same bytes, with weights_only
passed explicitly, which TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot override; ``build_actor``
requires its tensors to be the ones this reader gave, bit for bit.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hcexport import __version__
from hcexport.errors import BadInput, short_repr
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.formats.schema import ARCH_KEYS as ARCH_KEYS
from hcexport.formats.schema import FORMAT as FORMAT
from hcexport.formats.schema import FORMAT_PREFIX as FORMAT_PREFIX
from hcexport.formats.schema import MAX_DIM as MAX_DIM
from hcexport.formats.schema import MAX_SUBPOLICIES as MAX_SUBPOLICIES
from hcexport.formats.schema import MAX_WIDTH as MAX_WIDTH
from hcexport.formats.schema import RANGES_KEY as RANGES_KEY
from hcexport.formats.schema import SCHEMA_FILE as SCHEMA_FILE
from hcexport.formats.schema import SCHEMA_PAGE as SCHEMA_PAGE
from hcexport.formats.schema import TASK_KEYS as TASK_KEYS
from hcexport.formats.schema import TOP_KEYS as TOP_KEYS
from hcexport.formats.schema import TREE_ENTRY_KEYS as TREE_ENTRY_KEYS
from hcexport.formats.schema import TREE_KEYS as TREE_KEYS
from hcexport.formats.schema import _check_actor as _check_actor
from hcexport.formats.schema import _check_architecture as _check_architecture
from hcexport.formats.schema import _check_plain as _check_plain
from hcexport.formats.schema import _check_task as _check_task
from hcexport.formats.schema import _check_tree as _check_tree
from hcexport.formats.schema import _require_keys as _require_keys
from hcexport.formats.schema import _schema_fail as _schema_fail
from hcexport.formats.schema import expected_actor_shapes as expected_actor_shapes
from hcexport.formats.schema import plain_view as plain_view
from hcexport.formats.schema import schema_path as schema_path
from hcexport.formats.torchzip import (
    MAX_FILE_BYTES,
    MAX_NESTING,
    MAX_PLAIN_SIZE,
    PlainDataProblem,
    _archive,
    _check_bounded,
    _check_container,
    _fail,
    _read_bytes,
    _scan_pickle,
    _torch_load,
    plain_nodes,
)
from hcexport.formats.torchzip import _first_line as _first_line  # where the reader's tests find them
from hcexport.formats.unpickler import _OPCODES as _OPCODES
from hcexport.formats.unpickler import Tensor, _unpickle
from hcexport.policy import VERSION_RE, Architecture, DenseLayer, PiecewiseLinearPolicy, TaskContract
from hcexport.sensors import FeatureRanges
from hcexport.tree import TreeGate

if TYPE_CHECKING:
    from hcexport.model import HCActor

@dataclass(frozen=True)
class Checkpoint:
    path: Path
    sha256: str
    arch: Architecture
    actor: dict[str, np.ndarray]
    """float32, C-contiguous, read-only: the tensors the file holds, bit for bit."""
    task: TaskContract
    training: dict[str, Any]
    evaluation: dict[str, Any]
    hcexport_version: str
    ranges: FeatureRanges | None = None
    """training.observation_ranges, checked; None when the checkpoint has none."""
    tree: TreeGate | None = None
    """The distilled tree gate ("gate": "tree"), checked against the task; None for the MLP."""
    tree_info: dict | None = None
    """The checkpoint's ``tree`` entry less its nodes: distilled_from, distillation."""
    raw: bytes = field(default=b"", repr=False, compare=False)
    """The bytes that were checked and read (torch reads these again in build_actor)."""


def save(
    path: Path,
    actor_state: dict[str, Any],
    arch: Architecture,
    task: TaskContract,
    training: dict[str, Any],
    evaluation: dict[str, Any],
) -> None:
    """Write a checkpoint atomically (temporary file, then rename). ``actor_state``: torch
    tensors (a state dict) or numpy arrays (a loaded Checkpoint's actor)."""
    import torch

    def tensor(v: Any) -> torch.Tensor:
        t = torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v.detach()
        return t.to(torch.float32).cpu().clone()

    payload = {
        "format": FORMAT,
        "hcexport_version": __version__,
        "architecture": arch.to_dict(),
        "actor": {k: tensor(v) for k, v in actor_state.items()},
        "task": task.to_dict(),
        "training": training,
        "evaluation": evaluation,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


# -- loading -----------------------------------------------------------------------------


def read_plain(path: Path, limit: int = MAX_FILE_BYTES) -> tuple[Any, str]:
    """The safe reader alone, for other torch.save files of tensors and plain data (the
    trainer's snapshots, hcexport.formats.snapshot): the file read once, the zip and pickle
    checks, torch.load(weights_only=True) of those bytes (views of the storages: no tensor is
    larger than the file), and the object bounded as load bounds a checkpoint's (at most
    MAX_PLAIN_SIZE values and characters when expanded, nested at most MAX_NESTING deep, no
    cycles: plain_nodes); returns the loaded object and the bytes' sha256. Its errors are
    BadCheckpoint lines that begin "checkpoint PATH:"."""
    raw = _read_bytes(path, limit)
    _scan_pickle(path, _check_container(path, raw, limit))
    data = _torch_load(path, raw)
    try:
        plain_nodes(data, MAX_PLAIN_SIZE, max_depth=MAX_NESTING + 1)
    except PlainDataProblem as e:
        raise _fail(path, f"its object {e}; refused") from None
    return data, hashlib.sha256(raw).hexdigest()


def read_state_dict(path: str | Path, limit: int = MAX_FILE_BYTES) -> tuple[dict[str, Tensor], str, int]:
    """A plain ``torch.save(module.state_dict(), path)`` file, read as a checkpoint is read (the file
    once, the zip and pickle checks, hcexport's weights-only unpickler, which runs BUILD only for the
    state dict's ``_metadata``, the bounds): its tensors by name, described and not yet built
    (``Tensor.values`` builds one), the bytes' sha256, and their length (no tensor is larger than its
    storage, and the caller builds at most that many bytes). For ``hcexport import torch``; every
    problem is one BadCheckpoint line."""
    path = Path(path)
    raw = _read_bytes(path, limit)
    archive = _archive(path, raw, limit)
    _scan_pickle(path, archive.pickle)
    data = _unpickle(path, archive)
    _check_bounded(path, data)
    if isinstance(data, dict) and isinstance(data.get("format"), str) and data["format"].startswith(FORMAT_PREFIX):
        raise _fail(path, "is an hcexport checkpoint already, not a state dict (compile, verify or explain it as it is)")
    if not isinstance(data, dict):
        raise _fail(path, f"holds a {type(data).__name__}, expected a state dict (torch.save(module.state_dict(), "
                          "path): names to tensors)")
    for key, value in data.items():
        if not isinstance(key, str):
            raise _fail(path, f"holds the key {short_repr(key)}; a state dict's keys are parameter names")
        if not isinstance(value, Tensor):
            raise _fail(path, f"holds {short_repr(key, 60)}, a {type(value).__name__}, not a tensor; save the module's "
                              "state_dict() alone (names to tensors)")
    built = sum(t.nbytes for t in data.values())
    if built > len(raw):
        raise _fail(path, f"its tensors would take {built:,} bytes, more than the {len(raw):,}-byte file holds (tensors "
                          "that share one storage); refused")
    return dict(data), hashlib.sha256(raw).hexdigest(), len(raw)


def load(path: str | Path) -> Checkpoint:
    """Read and validate a checkpoint; every problem is one BadCheckpoint line."""
    path = Path(path)
    raw = _read_bytes(path)
    archive = _archive(path, raw)
    _scan_pickle(path, archive.pickle)
    data = _unpickle(path, archive)
    _check_bounded(path, data)
    if not isinstance(data, dict):
        raise _schema_fail(path, f"holds a {type(data).__name__}, expected an hcexport checkpoint dict")
    fmt = data.get("format")
    if fmt is None:
        raise _schema_fail(path, "missing key 'format' (not an hcexport checkpoint)")
    if not isinstance(fmt, str) or not fmt.startswith(FORMAT_PREFIX):
        raise _schema_fail(path, f"format is {fmt!r}, expected {FORMAT!r}")
    if fmt != FORMAT:
        raise _schema_fail(path, f"unknown format version {fmt!r}; this hcexport reads {FORMAT!r}")
    _require_keys(path, data, TOP_KEYS, "top level", optional=TREE_KEYS)
    arch = _check_architecture(path, data["architecture"])
    actor = _check_actor(path, data["actor"], arch, len(raw))
    task = _check_task(path, data["task"], arch)
    for name in ("training", "evaluation"):
        if not isinstance(data[name], dict):
            raise _schema_fail(path, f"{name} must be a dict")
        _check_plain(path, data[name], name)
    version = data["hcexport_version"]
    if not isinstance(version, str) or not VERSION_RE.fullmatch(version):
        raise _schema_fail(path, f"hcexport_version is {short_repr(version)}, expected a version string like {__version__!r}")
    ranges = None
    if RANGES_KEY in data["training"]:
        try:
            ranges = FeatureRanges.read(data["training"][RANGES_KEY], f"training.{RANGES_KEY}", arch.obs_dim)
        except BadInput as e:
            raise _schema_fail(path, str(e)) from None
    tree, tree_info = _check_tree(path, data, task, arch)
    return Checkpoint(
        path=path,
        sha256=hashlib.sha256(raw).hexdigest(),
        arch=arch,
        actor=actor,
        task=task,
        training=data["training"],
        evaluation=data["evaluation"],
        hcexport_version=version,
        ranges=ranges,
        tree=tree,
        tree_info=tree_info,
        raw=raw,
    )


def save_tree(source: str | Path, tree: TreeGate, distillation: dict[str, Any], out: str | Path) -> None:
    """Write ``out``: the neural checkpoint at ``source`` (loaded and checked first) with the
    tree gate ``tree`` ("gate": "tree"); every other key, the actor's tensors included, as it was."""
    ckpt = load(source)
    if ckpt.tree is not None:
        raise BadInput(f"{source} is already a distilled (tree-gated) checkpoint; distil the neural one")
    problem = tree.problems(ckpt.arch.obs_dim, ckpt.arch.num_subpolicies)
    if problem:
        raise BadInput(problem)
    raw = _read_bytes(Path(source))
    payload = _torch_load(Path(source), raw)  # the bytes load() scanned and checked, read again unchanged
    if hashlib.sha256(raw).hexdigest() != ckpt.sha256:
        raise _fail(Path(source), "changed while it was being read")
    payload["gate"] = "tree"
    payload["tree"] = {"nodes": tree.to_dict(), "feature_names": list(ckpt.task.feature_names),
                       "num_subpolicies": ckpt.arch.num_subpolicies, "distilled_from": ckpt.sha256,
                       "distillation": distillation}
    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(out), buf.getvalue())


def with_ranges(path: str | Path, ranges: FeatureRanges, out: str | Path) -> None:
    """Write ``out``: the checkpoint at ``path`` (loaded and checked first) with
    training.observation_ranges set to ``ranges``; every other key as it was. For checkpoints
    written before the trainer recorded ranges (scripts/record_ranges.py)."""
    ckpt = load(path)
    if ranges.size != ckpt.arch.obs_dim:
        raise BadInput(f"the ranges cover {ranges.size} features; {Path(path).name} reads {ckpt.arch.obs_dim}")
    raw = _read_bytes(Path(path))
    payload = _torch_load(Path(path), raw)  # the bytes load() scanned and checked, read again unchanged
    if hashlib.sha256(raw).hexdigest() != ckpt.sha256:
        raise _fail(Path(path), "changed while it was being read")
    payload["training"] = {**payload["training"], RANGES_KEY: ranges.to_dict()}
    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(out), buf.getvalue())


def build_actor(ckpt: Checkpoint) -> HCActor:
    """The trained actor, in eval mode: torch.load(weights_only=True) reads the checkpoint's
    bytes again (torch's own reader, where torch runs anyway), and its tensors must be the ones
    hcexport's reader gave, bit for bit."""
    import torch

    from hcexport.model import HCActor

    data = _torch_load(ckpt.path, ckpt.raw) if ckpt.raw else None
    state = data.get("actor") if isinstance(data, dict) else None
    if not isinstance(state, dict) or set(state) != set(ckpt.actor):
        raise _fail(ckpt.path, "torch.load reads another actor than hcexport's reader (refused)")
    for key, values in ckpt.actor.items():
        t = state[key]
        if not (isinstance(t, torch.Tensor) and t.dtype == torch.float32 and tuple(t.shape) == values.shape
                and t.contiguous().numpy().tobytes() == values.tobytes()):
            raise _fail(ckpt.path, f"torch.load reads actor.{key} differently from hcexport's reader (refused)")
    # Built on the meta device, so no initial weights are drawn (the orthogonal init's QRs cost more
    # than the rest of this function, and would consume torch's global random state), then given
    # storage and every parameter from the checkpoint (load_state_dict is strict: all of them).
    with torch.device("meta"):
        actor = HCActor(ckpt.arch)
    actor = actor.to_empty(device="cpu")
    actor.load_state_dict({k: state[k].contiguous() for k in ckpt.actor})
    actor.eval()
    return actor


def to_policy(ckpt: Checkpoint) -> PiecewiseLinearPolicy:
    """The frozen piecewise-linear description of a loaded checkpoint: the gate's layers as
    they are, the coefficients with the linear map's bias folded in, in float32 as
    HCActor.piecewise_linear computes them (coefficients[k] = W[:, k] + c, one rounding per
    element, so the same bits; tested). No torch: the arrays are the checkpoint's."""
    a = ckpt.actor
    n_layers = len(ckpt.arch.gate_hidden) + 1
    gate = tuple(DenseLayer(a[f"gate.{2 * i}.weight"], a[f"gate.{2 * i}.bias"]) for i in range(n_layers))
    w, c = a["coef_map.weight"], a["coef_map.bias"]  # [|A| n, d_G]: column k is theta_k minus c
    coefficients = (w.T + c).reshape(ckpt.arch.num_subpolicies, ckpt.arch.act_dim, ckpt.arch.obs_dim)
    return PiecewiseLinearPolicy(
        task=ckpt.task,
        gate=gate,
        coefficients=coefficients,
        bias=a["bias"].copy(),
        source_sha256=ckpt.sha256,
        provenance={"training": {k: v for k, v in ckpt.training.items() if k != RANGES_KEY},
                    "evaluation": ckpt.evaluation, "checkpoint_hcexport_version": ckpt.hcexport_version,
                    **({} if ckpt.tree_info is None else {"tree": ckpt.tree_info})},
        ranges=ckpt.ranges,
        tree=ckpt.tree,
    )
