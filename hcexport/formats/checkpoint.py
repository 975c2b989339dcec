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

Loading never runs code. The file is read once; those bytes are checked as a zip (one pickle,
at the name torch's reader will use, no names equal up to case, CRCs), the pickle is scanned
statically with a model of the unpickler's stack and memo, and any global outside a short
allow-list is refused; then torch.load(..., weights_only=True) runs on the same bytes, with
weights_only passed explicitly, which TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot override. The
sha256 that becomes the policy's ``source_sha256`` is of those bytes too.
"""

from __future__ import annotations

import hashlib
import io
import math
import pickle
import pickletools
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from hcexport import __version__
from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.model import Architecture, HCActor
from hcexport.policy import VERSION_RE, DenseLayer, PiecewiseLinearPolicy, TaskContract, text_problem
from hcexport.sensors import FeatureRanges
from hcexport.tree import TreeGate

FORMAT = "hcexport-checkpoint/1"
FORMAT_PREFIX = "hcexport-checkpoint/"
MAX_FILE_BYTES = 256 * 1024 * 1024
MAX_SUBPOLICIES = 4096
MAX_DIM = 100_000
MAX_WIDTH = 16_384
TOP_KEYS = ("format", "hcexport_version", "architecture", "actor", "task", "training", "evaluation")
TREE_KEYS = ("gate", "tree")
"""Optional top-level keys of a distilled checkpoint (both or neither)."""
TREE_ENTRY_KEYS = ("nodes", "feature_names", "num_subpolicies", "distilled_from", "distillation")
TASK_KEYS = ("env", "observation_keys", "feature_names", "action_names", "action_low", "action_high")
RANGES_KEY = "observation_ranges"
"""training.observation_ranges: the FeatureRanges of the observations trained on (hcexport.sensors).
It sits inside ``training``, which holds any plain data, so a reader that predates it still
loads the checkpoint; this reader checks it whenever it is there."""

# The only globals a tensor-and-dict checkpoint needs in its pickle.
_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch", "FloatStorage"),
    ("torch", "DoubleStorage"),
    ("torch", "HalfStorage"),
    ("torch", "BFloat16Storage"),
    ("torch", "LongStorage"),
    ("torch", "IntStorage"),
    ("torch", "ShortStorage"),
    ("torch", "CharStorage"),
    ("torch", "ByteStorage"),
    ("torch", "BoolStorage"),
}


@dataclass(frozen=True)
class Checkpoint:
    path: Path
    sha256: str
    arch: Architecture
    actor: dict[str, torch.Tensor]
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
    actor_state: dict[str, torch.Tensor],
    arch: Architecture,
    task: TaskContract,
    training: dict[str, Any],
    evaluation: dict[str, Any],
) -> None:
    """Write a checkpoint atomically (temporary file, then rename)."""
    payload = {
        "format": FORMAT,
        "hcexport_version": __version__,
        "architecture": arch.to_dict(),
        "actor": {k: v.detach().to(torch.float32).cpu().clone() for k, v in actor_state.items()},
        "task": task.to_dict(),
        "training": training,
        "evaluation": evaluation,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


# -- loading -----------------------------------------------------------------------------


def _fail(path: Path, what: str) -> BadCheckpoint:
    return BadCheckpoint(f"checkpoint {str(path)!r}: {what}")


MAX_NESTING = 64
"""Deepest nesting of lists and dicts accepted in ``training`` and ``evaluation``."""


def _read_bytes(path: Path, limit: int = MAX_FILE_BYTES) -> bytes:
    """The file's bytes, read once: they are scanned, hashed and loaded, so nothing that
    changes the file afterwards can slip between the checks and the load."""
    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        raise _fail(path, "is a folder; expected a checkpoint file (.pt)")
    if not path.is_file():
        raise _fail(path, "is not a regular file")
    size = path.stat().st_size
    if size > limit:
        raise _fail(path, f"is {size} bytes, over the {limit}-byte limit")
    with open(path, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise _fail(path, f"is over the {limit}-byte limit")
    if not data:
        raise _fail(path, "is empty (0 bytes)")
    return data


def _check_container(path: Path, data: bytes, limit: int = MAX_FILE_BYTES) -> bytes:
    """Zip-level checks; returns the one pickle that torch will read (its bytes).

    torch's zip reader (miniz) looks names up without regard to case and takes the archive
    prefix from the first entry, so the scanned pickle must be the one entry whose name is
    PREFIX/data.pkl in any case, no two names may fold to the same text, and no other pickle
    may be present.
    """
    buf = io.BytesIO(data)
    try:
        is_zip = zipfile.is_zipfile(buf)  # itself raises BadZipFile on some end records (multi-disk)
    except zipfile.BadZipFile as e:
        raise _fail(path, f"is a corrupt zip file ({_first_line(e)})") from None
    if not is_zip:
        if data[:1] == b"\x80":
            raise _fail(path, "is a legacy (non-zip) torch file or a raw pickle; re-save it with torch.save")
        raise _fail(path, "is not a torch.save zip file (truncated or not a checkpoint)")
    try:
        with zipfile.ZipFile(buf) as z:
            infos = z.infolist()
            names = [i.filename for i in infos]
            if not names:
                raise _fail(path, "is an empty zip file")
            folded: dict[str, str] = {}
            for n in names:
                if n.casefold() in folded:
                    raise _fail(path, f"holds entries {folded[n.casefold()]!r} and {n!r}, which the torch reader "
                                      "cannot tell apart (names equal up to case); refused")
                folded[n.casefold()] = n
            if any(n.endswith("constants.pkl") or "/code/" in n for n in names):
                raise _fail(path, "is a TorchScript archive, not an hcexport checkpoint")
            total = sum(i.file_size for i in infos)
            if total > limit:
                raise _fail(path, f"unpacks to {total} bytes, over the {limit}-byte limit")
            if any(i.compress_type != zipfile.ZIP_STORED for i in infos):
                raise _fail(path, "has compressed entries (torch.save never compresses; possible zip bomb)")
            # bit 0 encrypted, bit 5 patched data, bit 6 strong encryption: torch.save sets none
            odd = next((i.filename for i in infos if i.flag_bits & 0x61), None)
            if odd is not None:
                raise _fail(path, f"entry {odd[:80]!r} is encrypted or patched; torch.save writes neither")
            prefix = names[0].split("/", 1)[0]
            if any(not n.startswith(prefix + "/") for n in names):
                raise _fail(path, f"holds entries outside its archive folder {prefix!r}; torch.save writes one folder")
            pickles = [n for n in names if n.casefold().endswith(".pkl")]
            target = f"{prefix}/data.pkl"
            if pickles != [n for n in names if n.casefold() == target.casefold()] or len(pickles) != 1:
                raise _fail(path, f"holds the pickle entries {pickles[:4]}; expected exactly one, {target!r}")
            bad = z.testzip()  # every entry's CRC-32 and local header, before any of it is used
            if bad is not None:
                raise _fail(path, f"entry {bad[:80]!r} fails its CRC-32 or local-header check (the file is corrupt)")
            pickle_bytes = z.read(pickles[0])
    except BadCheckpoint:
        raise
    # What zipfile raises on a damaged archive read from memory, each met by a test: BadZipFile (bad
    # magic or offsets), EOFError (a truncated record), ValueError (including UnicodeDecodeError: a
    # name that is not UTF-8), NotImplementedError (a local header asking for an unsupported
    # feature) in tests/test_checkpoint.py's fuzz; OverflowError (a zip64 offset past what Python
    # can seek) in the corpus case checkpoint-file_zip64_offset_overflow.
    except (zipfile.BadZipFile, EOFError, ValueError, NotImplementedError, OverflowError) as e:
        raise _fail(path, f"is a corrupt zip file ({_first_line(e)})") from None
    return pickle_bytes


def _first_line(e: BaseException, limit: int = 200) -> str:
    text = str(e).strip()
    return (text.splitlines()[0] if text else type(e).__name__)[:limit]


class _Opaque:
    """A value the scan does not know (a computed object): never accepted as a global's name."""


_OPAQUE = _Opaque()
_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8", "STRING", "BINSTRING",
               "SHORT_BINSTRING"}
_CODE_OPS = {"INST": "INST", "OBJ": "OBJ", "EXT1": "EXT1", "EXT2": "EXT2", "EXT4": "EXT4"}


def _scan_pickle(path: Path, data: bytes) -> None:
    """Refuse any global outside the allow-list, without executing the pickle.

    The pickle machine's stack and memo are modelled from pickletools' opcode table, so the
    module and name that STACK_GLOBAL consumes are the ones the unpickler would use, wherever
    they came from (any string opcode, the memo, DUP). A name the scan cannot know (one that
    was computed) is refused, as are the opcodes that build objects from names (INST, OBJ)
    or from the copyreg extension registry (EXT1/2/4).
    """
    stack: list[object] = []
    marks: list[list[object]] = []
    memo: dict[int, object] = {}

    def pop(n: int) -> list[object]:
        if n > len(stack):
            raise _fail(path, "has a malformed pickle (stack underflow); refused")
        taken = stack[len(stack) - n:] if n else []
        del stack[len(stack) - n:]
        return taken

    try:
        for op, arg_, _ in pickletools.genops(data):
            name = op.name
            arg: Any = arg_
            if name in _CODE_OPS:
                raise _fail(path, f"pickle uses the {name} opcode, which can run code; refused")
            if name in _STRING_OPS:
                stack.append(arg if isinstance(arg, str) else bytes(arg).decode("latin-1"))
            elif name == "MARK":
                marks.append(stack)
                stack = []
            elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
                if not stack:
                    raise _fail(path, "has a malformed pickle (memo write on an empty stack); refused")
                memo[len(memo) if name == "MEMOIZE" else int(arg)] = stack[-1]
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                if int(arg) not in memo:
                    raise _fail(path, f"has a malformed pickle (memo entry {arg} read before it was written); refused")
                stack.append(memo[int(arg)])
            elif name == "DUP":
                stack.append(pop(1)[0])
                stack.append(stack[-1])
            elif name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
                _check_global(path, module, attr)
                stack.append(_OPAQUE)
            elif name == "STACK_GLOBAL":
                module_obj, attr_obj = pop(2)
                if not (isinstance(module_obj, str) and isinstance(attr_obj, str)):
                    raise _fail(path, "pickle builds a global from a computed name, which could run code; refused")
                _check_global(path, module_obj, attr_obj)
                stack.append(_OPAQUE)
            elif pickletools.markobject in op.stack_before:
                if not marks:
                    raise _fail(path, f"has a malformed pickle ({name} without MARK); refused")
                stack = marks.pop()
                pop(op.stack_before.index(pickletools.markobject))
                stack.extend([_OPAQUE] * len(op.stack_after))
            else:
                pop(len(op.stack_before))
                stack.extend([_OPAQUE] * len(op.stack_after))
    except BadCheckpoint:
        raise
    except Exception as e:  # pickletools raises ValueError and others on garbage
        raise _fail(path, f"has a corrupt pickle ({type(e).__name__}: {_first_line(e)})") from None


def _check_global(path: Path, module: str, name: str) -> None:
    if (module, name) not in _ALLOWED_GLOBALS:
        raise _fail(path, f"pickle references {module[:80]}.{name[:80]}, which is not a tensor or plain data and could run "
                          "code; refused without loading")


_TORCH_REASON = re.compile(r"(Unsupported (?:global|operand|class)[^.\n]*|Trying to [^.\n]*)")


def _torch_load(path: Path, data: bytes) -> Any:
    """torch.load of the bytes that were scanned. torch's own text is not passed on whole: it
    advises re-running with weights_only=False, which a tool for safe loading must never say."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # one line on stderr: the refusal, if any, is ours
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = _TORCH_REASON.search(str(e))
        reason = found.group(1).strip() if found else "it holds something other than tensors and plain data"
        raise _fail(path, f"refused by torch's weights-only unpickler ({reason[:160]})") from None
    except RecursionError:
        raise _fail(path, "is nested too deeply to load") from None
    except Exception as e:  # truncated zips, bad storages
        first = _first_line(e).split(". ")[0]  # torch's first sentence; the rest is advice
        if "weights_only" in first:
            first = "unreadable content"
        raise _fail(path, f"could not be read ({type(e).__name__}: {first})") from None


def _check_plain(path: Path, value: Any, where: str) -> None:
    """``training`` and ``evaluation`` hold plain data only: dicts with string keys, lists,
    tuples, strings, numbers, booleans and None, nested at most MAX_NESTING deep. Walked
    without recursion, so a deeply nested value is refused rather than crashing a reader."""
    todo: list[tuple[Any, int]] = [(value, 0)]
    while todo:
        v, depth = todo.pop()
        if depth > MAX_NESTING:
            raise _fail(path, f"{where} is nested more than {MAX_NESTING} deep")
        if isinstance(v, dict):
            for k, x in v.items():
                if not isinstance(k, str) or text_problem(k):
                    raise _fail(path, f"{where} has a key {short_repr(k)} that is not text")
                todo.append((x, depth + 1))
        elif isinstance(v, (list, tuple)):
            todo.extend((x, depth + 1) for x in v)
        elif isinstance(v, str):
            if text_problem(v):
                raise _fail(path, f"{where} holds a string that {text_problem(v)}")
        elif not (v is None or isinstance(v, (bool, int, float))):
            raise _fail(path, f"{where} holds a {type(v).__name__}; expected plain data")


def _require_keys(path: Path, d: Any, keys: tuple[str, ...], where: str, optional: tuple[str, ...] = ()) -> None:
    if not isinstance(d, dict):
        raise _fail(path, f"{where} is a {type(d).__name__}, expected a dict")
    for k in keys:
        if k not in d:
            raise _fail(path, f"missing key {where}.{k}" if where != "top level" else f"missing key {k!r}")
    extra = sorted(str(k) for k in d if k not in keys and k not in optional)
    if extra:
        raise _fail(path, f"unexpected key {extra[0]!r} in {where}")


def _positive_int(path: Path, value: Any, name: str, upper: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, f"architecture.{name} is {value!r}, expected an integer")
    if value < 1:
        raise _fail(path, f"architecture.{name} is {value}, expected >= 1")
    if value > upper:
        raise _fail(path, f"architecture.{name} is {value}, over the limit of {upper}")
    return value


def _check_architecture(path: Path, d: Any) -> Architecture:
    keys = ("obs_dim", "act_dim", "num_subpolicies", "gate_hidden", "logstd_hidden",
            "log_std_min", "log_std_max", "temperature")
    _require_keys(path, d, keys, "architecture")
    _positive_int(path, d["obs_dim"], "obs_dim", MAX_DIM)
    _positive_int(path, d["act_dim"], "act_dim", MAX_DIM)
    if isinstance(d["num_subpolicies"], int) and not isinstance(d["num_subpolicies"], bool) and d["num_subpolicies"] < 1:
        raise _fail(path, f"d_G (architecture.num_subpolicies) is {d['num_subpolicies']}, expected >= 1")
    _positive_int(path, d["num_subpolicies"], "num_subpolicies", MAX_SUBPOLICIES)
    for name in ("gate_hidden", "logstd_hidden"):
        if not isinstance(d[name], list):
            raise _fail(path, f"architecture.{name} is {type(d[name]).__name__}, expected a list of widths")
        for w in d[name]:
            _positive_int(path, w, name, MAX_WIDTH)
    for name in ("log_std_min", "log_std_max", "temperature"):
        v = d[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _fail(path, f"architecture.{name} is {v!r}, expected a finite number")
    if d["temperature"] <= 0:
        raise _fail(path, f"architecture.temperature is {d['temperature']}, expected > 0")
    if d["log_std_min"] >= d["log_std_max"]:
        raise _fail(path, "architecture.log_std_min must be below log_std_max")
    return Architecture.from_dict(d)


def _check_actor(path: Path, actor: Any, arch: Architecture) -> dict[str, torch.Tensor]:
    expected = expected_actor_shapes(arch)
    if not isinstance(actor, dict):
        raise _fail(path, f"actor is a {type(actor).__name__}, expected a dict of tensors")
    for key in expected:
        if key not in actor:
            raise _fail(path, f"missing key actor.{key}")
    extra = sorted(str(k) for k in actor if k not in expected)
    if extra:
        raise _fail(path, f"unexpected key actor.{extra[0]}")
    out: dict[str, torch.Tensor] = {}
    for key, shape in expected.items():
        t = actor[key]
        if not isinstance(t, torch.Tensor):
            raise _fail(path, f"actor.{key} is a {type(t).__name__}, expected a tensor")
        if t.dtype != torch.float32:
            raise _fail(path, f"actor.{key} has dtype {str(t.dtype).replace('torch.', '')}, expected float32")
        if tuple(t.shape) != shape:
            raise _fail(path, f"actor.{key} has shape {list(t.shape)}, expected {list(shape)} from the architecture")
        if not torch.isfinite(t).all():
            bad = int((~torch.isfinite(t)).sum())
            raise _fail(path, f"actor.{key} holds {bad} non-finite value(s) (NaN or Inf)")
        out[key] = t.contiguous()
    return out


def _check_task(path: Path, d: Any, arch: Architecture) -> TaskContract:
    _require_keys(path, d, TASK_KEYS, "task")
    try:
        return TaskContract.read(d, "task.", arch.obs_dim, arch.act_dim)
    except BadInput as e:
        raise _fail(path, str(e)) from None


def read_plain(path: Path, limit: int = MAX_FILE_BYTES) -> tuple[Any, str]:
    """The safe reader alone, for other torch.save files of tensors and plain data (the
    trainer's snapshots, hcexport.formats.snapshot): the file read once, the zip and pickle
    checks, torch.load(weights_only=True) of those bytes; returns the loaded object and the
    bytes' sha256. Its errors are BadCheckpoint lines that begin "checkpoint PATH:"."""
    raw = _read_bytes(path, limit)
    _scan_pickle(path, _check_container(path, raw, limit))
    return _torch_load(path, raw), hashlib.sha256(raw).hexdigest()


def load(path: str | Path) -> Checkpoint:
    """Read and validate a checkpoint; every problem is one BadCheckpoint line."""
    path = Path(path)
    raw = _read_bytes(path)
    _scan_pickle(path, _check_container(path, raw))
    data = _torch_load(path, raw)
    if not isinstance(data, dict):
        raise _fail(path, f"holds a {type(data).__name__}, expected an hcexport checkpoint dict")
    fmt = data.get("format")
    if fmt is None:
        raise _fail(path, "missing key 'format' (not an hcexport checkpoint)")
    if not isinstance(fmt, str) or not fmt.startswith(FORMAT_PREFIX):
        raise _fail(path, f"format is {fmt!r}, expected {FORMAT!r}")
    if fmt != FORMAT:
        raise _fail(path, f"unknown format version {fmt!r}; this hcexport reads {FORMAT!r}")
    _require_keys(path, data, TOP_KEYS, "top level", optional=TREE_KEYS)
    arch = _check_architecture(path, data["architecture"])
    actor = _check_actor(path, data["actor"], arch)
    task = _check_task(path, data["task"], arch)
    for name in ("training", "evaluation"):
        if not isinstance(data[name], dict):
            raise _fail(path, f"{name} must be a dict")
        _check_plain(path, data[name], name)
    version = data["hcexport_version"]
    if not isinstance(version, str) or not VERSION_RE.fullmatch(version):
        raise _fail(path, f"hcexport_version is {short_repr(version)}, expected a version string like {__version__!r}")
    ranges = None
    if RANGES_KEY in data["training"]:
        try:
            ranges = FeatureRanges.read(data["training"][RANGES_KEY], f"training.{RANGES_KEY}", arch.obs_dim)
        except BadInput as e:
            raise _fail(path, str(e)) from None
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
        raise _fail(path, f"has {present[0]!r} without {missing!r}; a distilled checkpoint has both")
    if data["gate"] != "tree":
        raise _fail(path, f"gate is {short_repr(data['gate'])}, expected 'tree' (the only gate kind stored by name)")
    entry = data["tree"]
    _require_keys(path, entry, TREE_ENTRY_KEYS, "tree")
    _check_plain(path, entry, "tree")
    names = entry["feature_names"]
    if not isinstance(names, list) or tuple(names) != task.feature_names:
        shown = names[:6] if isinstance(names, list) else names
        raise _fail(path, f"tree.feature_names are {short_repr(shown, 120)}; the policy reads "
                          f"{short_repr(list(task.feature_names)[:6], 120)}: the tree does not read this policy's features")
    d = entry["num_subpolicies"]
    if d != arch.num_subpolicies or isinstance(d, bool):
        raise _fail(path, f"tree.num_subpolicies is {short_repr(d)}; the policy has {arch.num_subpolicies} sub-policies")
    sha = entry["distilled_from"]
    if not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
        raise _fail(path, f"tree.distilled_from is {short_repr(sha)}, expected a sha256 (64 hex digits)")
    if not isinstance(entry["distillation"], dict):
        raise _fail(path, "tree.distillation must be a dict")
    try:
        tree = TreeGate.read(entry["nodes"], "tree.nodes")
    except BadInput as e:
        raise _fail(path, str(e)) from None
    problem = tree.problems(arch.obs_dim, arch.num_subpolicies)
    if problem:
        raise _fail(path, problem)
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
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(out), buf.getvalue())


def build_actor(ckpt: Checkpoint) -> HCActor:
    """The trained actor, in eval mode."""
    actor = HCActor(ckpt.arch)
    actor.load_state_dict(ckpt.actor)
    actor.eval()
    return actor


def to_policy(ckpt: Checkpoint) -> PiecewiseLinearPolicy:
    """The frozen piecewise-linear description of a loaded checkpoint: the gate's layers as
    they are, the coefficients with the linear map's bias folded in (HCActor.piecewise_linear).
    After this nothing reaches back into torch."""
    actor = build_actor(ckpt)
    coefficients, bias = actor.piecewise_linear()
    layers = [m for m in actor.gate if isinstance(m, torch.nn.Linear)]
    gate = tuple(DenseLayer(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in layers)
    return PiecewiseLinearPolicy(
        task=ckpt.task,
        gate=gate,
        coefficients=coefficients.numpy(),
        bias=bias.numpy(),
        source_sha256=ckpt.sha256,
        provenance={"training": {k: v for k, v in ckpt.training.items() if k != RANGES_KEY},
                    "evaluation": ckpt.evaluation, "checkpoint_hcexport_version": ckpt.hcexport_version,
                    **({} if ckpt.tree_info is None else {"tree": ckpt.tree_info})},
        ranges=ckpt.ranges,
        tree=ckpt.tree,
    )
