"""The checkpoint's schema (format hcexport-checkpoint/1, docs/checkpoint-schema.md; as a JSON
Schema in hcexport/schemas/, ``schema_path``): its keys and limits, and the checks that
hcexport.formats.checkpoint.load makes of what the weights-only unpickler read, each problem one
BadCheckpoint line naming the first bad key and the schema's page."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats.torchzip import MAX_NESTING, MAX_PLAIN_SIZE, PlainDataProblem, _fail, plain_nodes
from hcexport.formats.unpickler import Tensor
from hcexport.policy import Architecture, TaskContract, text_problem
from hcexport.tree import TreeGate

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
