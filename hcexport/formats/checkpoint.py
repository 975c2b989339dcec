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
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hcexport import __version__
from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats.fsutil import atomic_write_bytes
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
from hcexport.policy import VERSION_RE, Architecture, DenseLayer, PiecewiseLinearPolicy, TaskContract, text_problem
from hcexport.sensors import FeatureRanges
from hcexport.tree import TreeGate

if TYPE_CHECKING:
    from hcexport.model import HCActor

FORMAT = "hcexport-checkpoint/1"
FORMAT_PREFIX = "hcexport-checkpoint/"
MAX_SUBPOLICIES = 4096
MAX_DIM = 100_000
MAX_WIDTH = 16_384
TOP_KEYS = ("format", "hcexport_version", "architecture", "actor", "task", "training", "evaluation")
TREE_KEYS = ("gate", "tree")
"""Optional top-level keys of a distilled checkpoint (both or neither)."""
TREE_ENTRY_KEYS = ("nodes", "feature_names", "num_subpolicies", "distilled_from", "distillation")
TASK_KEYS = ("env", "observation_keys", "feature_names", "action_names", "action_low", "action_high")
ARCH_KEYS = ("obs_dim", "act_dim", "num_subpolicies", "gate_hidden", "logstd_hidden", "log_std_min", "log_std_max",
             "temperature")
"""architecture: every key required, no other."""
SCHEMA_PAGE = "docs/checkpoint-schema.md"
"""Where every key, type, tensor name and shape is documented; each schema error points there."""
SCHEMA_FILE = "checkpoint.schema.json"
"""The same schema as a JSON Schema (draft 2020-12) of the checkpoint's object with each tensor
written as {"dtype", "shape"}: hcexport/schemas/checkpoint.schema.json (``schema_path``)."""
RANGES_KEY = "observation_ranges"
"""training.observation_ranges: the FeatureRanges of the observations trained on (hcexport.sensors).
It sits inside ``training``, which holds any plain data, so a reader that predates it still
loads the checkpoint; this reader checks it whenever it is there."""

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


def expected_actor_shapes(arch: Architecture) -> dict[str, tuple[int, ...]]:
    """The state-dict keys and shapes of HCActor(arch), computed without building it."""
    shapes: dict[str, tuple[int, ...]] = {}

    def add_mlp(prefix: str, sizes: list[int]) -> None:
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            shapes[f"{prefix}.{2 * i}.weight"] = (b, a)
            shapes[f"{prefix}.{2 * i}.bias"] = (b,)

    n, a, d = arch.obs_dim, arch.act_dim, arch.num_subpolicies
    add_mlp("gate", [n, *arch.gate_hidden, d])
    shapes["coef_map.weight"] = (a * n, d)
    shapes["coef_map.bias"] = (a * n,)
    shapes["bias"] = (a,)
    add_mlp("logstd_net", [n, *arch.logstd_hidden, a])
    return shapes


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


def _schema_fail(path: Path, what: str) -> BadCheckpoint:
    """A schema error (a key missing, unexpected, or of the wrong type, shape or value): one line
    that names the first such key and points to the schema's page."""
    return _fail(path, f"{what}; see {SCHEMA_PAGE}")


def schema_path() -> Path:
    """hcexport/schemas/checkpoint.schema.json, the JSON Schema of a checkpoint (docs/checkpoint-schema.md)."""
    return Path(__file__).resolve().parent.parent / "schemas" / SCHEMA_FILE


def plain_view(value: Any) -> Any:
    """A checkpoint's object as the JSON Schema describes it: every tensor (a torch tensor, a
    numpy array or this reader's Tensor) replaced by {"dtype": "float32", "shape": [...]}, tuples
    by lists; everything else as it is."""
    if isinstance(value, dict):
        return {k: plain_view(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_view(v) for v in value]
    if isinstance(value, (Tensor, np.ndarray)) or type(value).__name__ in ("Tensor", "Parameter"):
        dtype = str(value.dtype).removeprefix("torch.")
        return {"dtype": dtype, "shape": [int(d) for d in value.shape]}
    return value


def _check_plain(path: Path, value: Any, where: str) -> None:
    """``training`` and ``evaluation`` hold plain data only: dicts with string keys, lists,
    tuples, strings, numbers, booleans and None, nested at most MAX_NESTING deep, expanding to at
    most MAX_PLAIN_SIZE values and characters. Walked by plain_nodes: each object once, without
    recursion, so a deeply nested or widely shared value is refused rather than hanging or
    crashing a reader."""
    try:
        plain_nodes(value, MAX_PLAIN_SIZE, max_depth=MAX_NESTING, check=_plain_problem)
    except PlainDataProblem as e:
        raise _schema_fail(path, f"{where} {e}") from None


def _plain_problem(v: Any) -> str | None:
    if isinstance(v, dict):
        for k in v:
            if not isinstance(k, str) or text_problem(k):
                return f"has a key {short_repr(k)} that is not text"
    elif isinstance(v, str):
        if text_problem(v):
            return f"holds a string that {text_problem(v)}"
    elif not (v is None or isinstance(v, (bool, int, float, list, tuple))):
        return f"holds a {type(v).__name__}; expected plain data"
    return None


def _require_keys(path: Path, d: Any, keys: tuple[str, ...], where: str, optional: tuple[str, ...] = ()) -> None:
    if not isinstance(d, dict):
        raise _schema_fail(path, f"{where} is a {type(d).__name__}, expected a dict")
    missing = [k for k in keys if k not in d]
    if missing:
        k = missing[0]
        more = f" (and {len(missing) - 1} more: {', '.join(missing[1:])})" if len(missing) > 1 else ""
        raise _schema_fail(path, (f"missing key {where}.{k}" if where != "top level" else f"missing key {k!r}") + more)
    extra = sorted(str(k) for k in d if k not in keys and k not in optional)
    if extra:
        raise _schema_fail(path, f"unexpected key {extra[0]!r} in {where}")


def _positive_int(path: Path, value: Any, name: str, upper: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _schema_fail(path, f"architecture.{name} is {value!r}, expected an integer")
    if value < 1:
        raise _schema_fail(path, f"architecture.{name} is {value}, expected >= 1")
    if value > upper:
        raise _schema_fail(path, f"architecture.{name} is {value}, over the limit of {upper}")
    return value


def _check_architecture(path: Path, d: Any) -> Architecture:
    _require_keys(path, d, ARCH_KEYS, "architecture")
    _positive_int(path, d["obs_dim"], "obs_dim", MAX_DIM)
    _positive_int(path, d["act_dim"], "act_dim", MAX_DIM)
    if isinstance(d["num_subpolicies"], int) and not isinstance(d["num_subpolicies"], bool) and d["num_subpolicies"] < 1:
        raise _schema_fail(path, f"d_G (architecture.num_subpolicies) is {d['num_subpolicies']}, expected >= 1")
    _positive_int(path, d["num_subpolicies"], "num_subpolicies", MAX_SUBPOLICIES)
    for name in ("gate_hidden", "logstd_hidden"):
        if not isinstance(d[name], list):
            raise _schema_fail(path, f"architecture.{name} is {type(d[name]).__name__}, expected a list of widths")
        for w in d[name]:
            _positive_int(path, w, name, MAX_WIDTH)
    for name in ("log_std_min", "log_std_max", "temperature"):
        v = d[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _schema_fail(path, f"architecture.{name} is {v!r}, expected a finite number")
    if d["temperature"] <= 0:
        raise _schema_fail(path, f"architecture.temperature is {d['temperature']}, expected > 0")
    if d["log_std_min"] >= d["log_std_max"]:
        raise _schema_fail(path, "architecture.log_std_min must be below log_std_max")
    return Architecture.from_dict(d)


def _check_actor(path: Path, actor: Any, arch: Architecture, file_bytes: int) -> dict[str, np.ndarray]:
    expected = expected_actor_shapes(arch)
    if not isinstance(actor, dict):
        raise _schema_fail(path, f"actor is a {type(actor).__name__}, expected a dict of tensors")
    missing = [key for key in expected if key not in actor]
    if missing:
        more = f" (and {len(missing) - 1} more: {', '.join(missing[1:4])}{', ...' if len(missing) > 4 else ''})" \
            if len(missing) > 1 else ""
        raise _schema_fail(path, f"missing key actor.{missing[0]}{more}")
    extra = sorted(str(k) for k in actor if k not in expected)
    if extra:
        raise _schema_fail(path, f"unexpected key actor.{extra[0]}")
    for key, shape in expected.items():
        t = actor[key]
        if not isinstance(t, Tensor):
            raise _schema_fail(path, f"actor.{key} is a {type(t).__name__}, expected a tensor")
        if t.dtype != "float32":
            raise _schema_fail(path, f"actor.{key} has dtype {t.dtype}, expected float32")
        if t.shape != shape:
            raise _schema_fail(path, f"actor.{key} has shape {list(t.shape)}, expected {list(shape)} from the architecture")
    # Each tensor holds at most its storage's values (_Unpickler._tensor), so only tensors that share
    # a storage can add up to more than the file: refused before any is built.
    built = sum(actor[key].nbytes for key in expected)
    if built > file_bytes:
        raise _fail(path, f"the actor's tensors would take {built:,} bytes, more than the {file_bytes:,}-byte file "
                          "holds (tensors that share one storage); refused")
    out: dict[str, np.ndarray] = {}
    for key in expected:
        t = actor[key]
        finite = np.isfinite(t.values)
        if not finite.all():
            raise _schema_fail(path, f"actor.{key} holds {int((~finite).sum())} non-finite value(s) (NaN or Inf)")
        out[key] = t.values
    return out


def _check_task(path: Path, d: Any, arch: Architecture) -> TaskContract:
    _require_keys(path, d, TASK_KEYS, "task")
    try:
        return TaskContract.read(d, "task.", arch.obs_dim, arch.act_dim)
    except BadInput as e:
        raise _schema_fail(path, str(e)) from None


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


def _check_tree(path: Path, data: dict, task: TaskContract, arch: Architecture) -> tuple[TreeGate | None, dict | None]:
    """The distilled tree gate of a checkpoint ("gate": "tree"), checked: its nodes (a proper
    tree, finite float32 thresholds), the features it reads (the task's, in order) and the
    sub-policies its leaves choose (< d_G). (None, None) for a neural checkpoint."""
    present = [k for k in TREE_KEYS if k in data]
    if not present:
        return None, None
    if len(present) != len(TREE_KEYS):
        missing = next(k for k in TREE_KEYS if k not in data)
        raise _schema_fail(path, f"has {present[0]!r} without {missing!r}; a distilled checkpoint has both")
    if data["gate"] != "tree":
        raise _schema_fail(path, f"gate is {short_repr(data['gate'])}, expected 'tree' (the only gate kind stored by name)")
    entry = data["tree"]
    _require_keys(path, entry, TREE_ENTRY_KEYS, "tree")
    _check_plain(path, entry, "tree")
    names = entry["feature_names"]
    if not isinstance(names, list) or tuple(names) != task.feature_names:
        shown = names[:6] if isinstance(names, list) else names
        raise _schema_fail(path, f"tree.feature_names are {short_repr(shown, 120)}; the policy reads "
                          f"{short_repr(list(task.feature_names)[:6], 120)}: the tree does not read this policy's features")
    d = entry["num_subpolicies"]
    if d != arch.num_subpolicies or isinstance(d, bool):
        raise _schema_fail(path, f"tree.num_subpolicies is {short_repr(d)}; the policy has {arch.num_subpolicies} sub-policies")
    sha = entry["distilled_from"]
    if not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
        raise _schema_fail(path, f"tree.distilled_from is {short_repr(sha)}, expected a sha256 (64 hex digits)")
    if not isinstance(entry["distillation"], dict):
        raise _schema_fail(path, "tree.distillation must be a dict")
    try:
        tree = TreeGate.read(entry["nodes"], "tree.nodes")
    except BadInput as e:
        raise _schema_fail(path, str(e)) from None
    problem = tree.problems(arch.obs_dim, arch.num_subpolicies)
    if problem:
        raise _schema_fail(path, problem)
    return tree, {"distilled_from": sha, "distillation": entry["distillation"]}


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
