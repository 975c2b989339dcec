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
a zip (one pickle, at the name torch's reader will use, no names equal up to case, CRCs), the
pickle is scanned statically with a model of the unpickler's stack and memo, and any global
outside a short allow-list is refused. Then hcexport's own weights-only unpickler
(``_unpickle``) reads it: an interpreter of the pickle opcodes torch's weights-only unpickler
runs (less four torch.save never writes), nothing else, whose only globals are stand-ins for the
tensor rebuilds (and OrderedDict); a tensor is described from its storage's zip entry after its
dtype, size, offset and strides are checked against the entry, and only the actor's are built,
after the schema is checked, as the same values torch.load gives, bit for bit
(tests/test_checkpoint_reader.py). The sha256 that becomes the policy's ``source_sha256`` is of
those bytes too.

Every reader is bounded by the file (issue 24; the limits are below): no tensor has more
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

import collections
import functools
import hashlib
import io
import math
import pickle
import pickletools
import re
import struct
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hcexport import __version__
from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.policy import VERSION_RE, Architecture, DenseLayer, PiecewiseLinearPolicy, TaskContract, text_problem
from hcexport.sensors import FeatureRanges
from hcexport.tree import TreeGate

if TYPE_CHECKING:
    from hcexport.model import HCActor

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


@dataclass(frozen=True, eq=False)
class Tensor:
    """A tensor as the file holds it: torch's dtype name ("float32", "float16", "bfloat16",
    "int64", ...), its shape, and where its elements lie in its storage (the zip entry's values,
    read in place). ``values``, a C-contiguous read-only numpy array (for bfloat16, which numpy
    has no type for, the raw 16-bit words), is built on first use only: the reader builds the
    actor's tensors after the schema is checked, and no other tensor ever."""

    dtype: str
    shape: tuple[int, ...]
    storage: np.ndarray = field(repr=False)
    offset: int = 0
    stride: tuple[int, ...] = ()

    @property
    def nbytes(self) -> int:
        """What ``values`` takes: never more than its storage (the reader refuses a tensor with
        more elements than its storage holds)."""
        return math.prod(self.shape) * self.storage.itemsize

    @functools.cached_property
    def values(self) -> np.ndarray:
        st, numel, width = self.storage, math.prod(self.shape), self.storage.itemsize
        # A dimension of size 1 (or a tensor of no elements) never steps by its stride, which may be
        # anything below 2^63 (a (1, 256) weight with stride (2^63 - 1, 1) was the fuzz's seed 8611):
        # numpy is given 0 there, where the byte stride would overflow a C long.
        strides = tuple(s * width if d > 1 and numel else 0 for d, s in zip(self.shape, self.stride))
        view = np.lib.stride_tricks.as_strided(st[self.offset:] if numel else st[:0], shape=self.shape,
                                               strides=strides, writeable=False)
        values = np.ascontiguousarray(view)
        values.flags.writeable = False
        return values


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


def _fail(path: Path, what: str) -> BadCheckpoint:
    return BadCheckpoint(f"checkpoint {str(path)!r}: {what}")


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


MAX_NESTING = 64
"""Deepest nesting of lists and dicts accepted in ``training`` and ``evaluation`` (and below any
top-level key, and in read_plain's object)."""

# -- the reader's bounds (issue 24): every walk, object and byte it makes is bounded by the file --

MAX_PICKLE_BYTES = 32 * 1024 * 1024
"""The largest data.pkl read. The tensors' values live in the storages, not the pickle: the
bundled checkpoints' pickles are 3 kB, one of 100,000 named features with ranges about 6 MB."""
MAX_PICKLE_OPS = 2_000_000
"""The most pickle opcodes scanned or run. Each makes at most one object of about 100 bytes, so
the objects the unpickler makes stay under about 200 MB; the bundled checkpoints run 779 and 1,600."""
MAX_PLAIN_SIZE = 8_000_000
"""The most values and characters a checkpoint (below each top-level key, and all of them
together) or a read_plain object may expand to when every value is counted each time it is reached
(what json.dumps, repr or a naive walk visit; torch.save memoises a shared list once, so 44
doublings of one list are 5 kB in the file and 2^45 values written out). A string counts 1 plus
its length. Walks visit each object once (plain_nodes)."""
INT_RANGE = (-2 ** 63, 2 ** 64)
"""Integers the unpickler accepts: int64 and uint64 values (low <= v < high). torch's weights-only
unpickler reads LONG1 only (up to 2,040 bits, 615 digits); nothing in a checkpoint needs more than
64, and a longer one reaches json and repr, which refuse more than 4,300 digits."""


class PlainDataProblem(Exception):
    """Why plain_nodes refuses a value: one line, a predicate ("is nested more than 64 deep"),
    to be prefixed with what the value is."""


_CONTAINERS = (dict, list, tuple, set, frozenset)
_TEXT = (str, bytes, bytearray)
_END = object()


def plain_nodes(value: Any, budget: int = MAX_PLAIN_SIZE, *, max_depth: int | None = None,
                check: Callable[[Any], str | None] | None = None) -> int:
    """The size ``value`` expands to: its values (dicts with their keys, lists, tuples, sets and
    every leaf), a string or bytes counting 1 plus its length, and a value reached twice counted
    twice, as json.dumps or repr would write it out. Computed visiting each object once (by id),
    without recursion, so the work is bounded by the objects there are, not by the paths to them.

    Raises PlainDataProblem, one line: over ``budget`` ("expands to more than ..."), a value that
    contains itself, a container nested more than ``max_depth`` deep (None: any depth), or
    whatever ``check`` says of a value (called once per distinct value, before its children; it
    returns a problem or None). Anything that is not a container is a leaf: tensors, numbers, None.
    For readers of other files of plain data (snapshots: learn.state) as much as for checkpoints.
    """
    done: dict[int, tuple[int, int]] = {}  # id -> (expanded size, height)
    open_ids: set[int] = set()
    too_large = f"expands to more than {budget:,} values and characters, counting a value each time it is reached"
    too_deep = f"is nested more than {max_depth} deep"

    def enter(v: Any, depth: int) -> tuple[tuple[int, int] | None, list | None]:
        got = done.get(id(v))
        if got is not None:
            return got, None
        if id(v) in open_ids:
            raise PlainDataProblem("holds a value that contains itself (a cycle)")
        if check is not None:
            problem = check(v)
            if problem:
                raise PlainDataProblem(problem)
        if isinstance(v, _CONTAINERS) and len(v):
            if max_depth is not None and depth >= max_depth:
                raise PlainDataProblem(too_deep)
            open_ids.add(id(v))
            items = (x for kv in v.items() for x in kv) if isinstance(v, dict) else iter(v)
            return None, [v, items, 1, 0, depth]  # the object, its children, size so far, height so far, depth
        got = (1 + len(v) if isinstance(v, _TEXT) else 1, 0)
        done[id(v)] = got
        return got, None

    got, frame = enter(value, 0)
    stack = [] if frame is None else [frame]
    size = 0 if got is None else got[0]
    while stack:
        top = stack[-1]
        child = next(top[1], _END)
        if child is _END:
            stack.pop()
            open_ids.discard(id(top[0]))
            got = done[id(top[0])] = (top[2], top[3])
            if not stack:
                size = top[2]
                break
            top = stack[-1]
        else:
            got, frame = enter(child, top[4] + 1)
            if frame is not None:
                stack.append(frame)
                continue
            assert got is not None
            if max_depth is not None and got[1] and top[4] + 1 + got[1] > max_depth:
                raise PlainDataProblem(too_deep)
        top[2] += got[0]
        top[3] = max(top[3], got[1] + 1)
        if top[2] > budget:
            raise PlainDataProblem(too_large)
    if size > budget:
        raise PlainDataProblem(too_large)
    return size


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


@dataclass(frozen=True)
class _Archive:
    pickle: bytes
    """PREFIX/data.pkl, the one pickle."""
    prefix: str
    entries: dict[str, bytes]
    """Every entry's bytes by its name folded to lower case (torch's reader ignores case)."""


def _check_container(path: Path, data: bytes, limit: int = MAX_FILE_BYTES) -> bytes:
    """Zip-level checks; returns the one pickle that torch will read (its bytes)."""
    return _archive(path, data, limit).pickle


def _archive(path: Path, data: bytes, limit: int = MAX_FILE_BYTES) -> _Archive:
    """Zip-level checks, and every entry read (its CRC-32 checked) before any of it is used.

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
            entries: dict[str, bytes] = {}
            for info in infos:  # every entry's CRC-32 and local header, before any of it is used
                try:
                    entries[info.filename.casefold()] = z.read(info)
                except zipfile.BadZipFile:
                    raise _fail(path, f"entry {info.filename[:80]!r} fails its CRC-32 or local-header check (the "
                                      "file is corrupt)") from None
            _central_directory_as_torch_reads_it(path, data, infos)
    except BadCheckpoint:
        raise
    # What zipfile raises on a damaged archive read from memory, each met by a test: BadZipFile (bad
    # magic or offsets), EOFError (a truncated record), ValueError (including UnicodeDecodeError: a
    # name that is not UTF-8), NotImplementedError (a local header asking for an unsupported
    # feature) in tests/test_checkpoint.py's fuzz; OverflowError (a zip64 offset past what Python
    # can seek) in the corpus case checkpoint-file_zip64_offset_overflow.
    except (zipfile.BadZipFile, EOFError, ValueError, NotImplementedError, OverflowError) as e:
        raise _fail(path, f"is a corrupt zip file ({_first_line(e)})") from None
    return _Archive(entries[pickles[0].casefold()], prefix, entries)


def _central_directory_as_torch_reads_it(path: Path, data: bytes, infos: list[zipfile.ZipInfo]) -> None:
    """The end record and central directory checks of torch's zip reader (miniz's
    mz_zip_reader_read_central_dir), which Python's zipfile does not make: every archive torch
    refuses is refused here too, in miniz's words (a multidisk end record is the corpus case
    checkpoint-zip_spans_disks)."""
    def refuse(why: str) -> BadCheckpoint:
        return _fail(path, f"is a zip file torch's reader refuses ({why})")

    corrupt = "invalid header or archive is corrupted"
    eocd = data.rfind(b"PK\x05\x06", max(0, len(data) - 65557))  # miniz takes the last signature
    if eocd < 0 or eocd + 22 > len(data):
        raise refuse(corrupt)
    disk, cdir_disk, on_disk, total, cdir_size, cdir_ofs = struct.unpack_from("<HHHHII", data, eocd + 4)
    locator = eocd - 20
    if locator >= 0 and data[locator:locator + 4] == b"PK\x06\x07":  # zip64: its record overrides
        (z64_ofs,) = struct.unpack_from("<Q", data, locator + 8)
        (disks,) = struct.unpack_from("<I", data, locator + 16)
        if z64_ofs > len(data) - 56 or data[z64_ofs:z64_ofs + 4] != b"PK\x06\x06":
            raise refuse(corrupt)
        if disks != 1:
            raise refuse("unsupported multidisk archive")
        disk, cdir_disk, on_disk, total, cdir_size, cdir_ofs = struct.unpack_from("<IIQQQQ", data, z64_ofs + 16)
    if total != on_disk or ((disk | cdir_disk) != 0 and (disk, cdir_disk) != (1, 1)):
        raise refuse("unsupported multidisk archive")
    if cdir_size < total * 46 or cdir_ofs + cdir_size > len(data) or eocd < cdir_ofs + cdir_size:
        raise refuse(corrupt)
    for info in infos:
        if (info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size) or \
                (info.file_size and not info.compress_size):
            raise refuse(corrupt)
        if info.volume == 0xFFFF or (info.volume != disk and info.volume != 1):
            raise refuse("unsupported multidisk archive")
        if info.header_offset + 30 + info.compress_size > len(data):
            raise refuse(corrupt)
        if info.flag_bits & 0x2000:  # the local directory is masked (encrypted central directory)
            raise refuse("unsupported encryption")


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
    or from the copyreg extension registry (EXT1/2/4). The pickle is at most MAX_PICKLE_BYTES and
    MAX_PICKLE_OPS opcodes long, so the scan's time and memory are bounded before anything is made.
    """
    if len(data) > MAX_PICKLE_BYTES:
        raise _fail(path, f"has a pickle of {len(data):,} bytes, over the {MAX_PICKLE_BYTES:,}-byte limit (tensors are "
                          "kept in storages, not in the pickle); refused")
    try:
        with warnings.catch_warnings():
            # decoding a text-protocol STRING warns of an invalid escape ("\\q"): a refusal here, never a warning
            warnings.simplefilter("error")
            _scan_ops(path, data)
    except BadCheckpoint:
        raise
    except Warning as e:  # (its class's name would read as a warning on stderr)
        raise _fail(path, f"has a corrupt pickle ({_first_line(e)})") from None
    except Exception as e:  # pickletools raises ValueError and others on garbage
        raise _fail(path, f"has a corrupt pickle ({type(e).__name__}: {_first_line(e)})") from None


def _scan_ops(path: Path, data: bytes) -> None:
    """_scan_pickle's walk over the opcodes."""
    stack: list[object] = []
    marks: list[list[object]] = []
    memo: dict[int, object] = {}

    def pop(n: int) -> list[object]:
        if n > len(stack):
            raise _fail(path, "has a malformed pickle (stack underflow); refused")
        taken = stack[len(stack) - n:] if n else []
        del stack[len(stack) - n:]
        return taken

    for count, (op, arg_, _) in enumerate(pickletools.genops(data)):
        name = op.name
        arg: Any = arg_
        if count >= MAX_PICKLE_OPS:
            raise _fail(path, f"its pickle runs more than {MAX_PICKLE_OPS:,} opcodes; refused")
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


def _check_global(path: Path, module: str, name: str) -> None:
    if (module, name) not in _ALLOWED_GLOBALS:
        raise _fail(path, f"pickle references {module[:80]}.{name[:80]}, which is not a tensor or plain data and could run "
                          "code; refused without loading")


# -- hcexport's weights-only unpickler ------------------------------------------------------

_STORAGE_DTYPES = {
    "FloatStorage": ("float32", "<f4"), "DoubleStorage": ("float64", "<f8"), "HalfStorage": ("float16", "<f2"),
    "BFloat16Storage": ("bfloat16", "<u2"), "LongStorage": ("int64", "<i8"), "IntStorage": ("int32", "<i4"),
    "ShortStorage": ("int16", "<i2"), "CharStorage": ("int8", "i1"), "ByteStorage": ("uint8", "u1"),
    "BoolStorage": ("bool", "?"),
}
"""torch's storage classes: the tensor dtype each holds and its little-endian numpy layout."""
MAX_DIMS = 64
MAX_VERSION = 10
"""The newest torch.save archive version torch's reader accepts (caffe2 kMaxSupportedFileFormatVersion)."""


@dataclass(frozen=True)
class _Global:
    """What a GLOBAL of the allow-list stands for here: never the object it names."""

    module: str
    name: str


_GLOBALS = {(m, n): _Global(m, n) for m, n in (
    ("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter"),
    *(("torch", name) for name in _STORAGE_DTYPES))}


@dataclass(frozen=True)
class _Storage:
    """A storage a tensor points into: its zip entry's values, as the dtype its class names."""

    key: str
    dtype: str
    values: np.ndarray


class _Refused(Exception):
    """The unpickler refuses the pickle (its text says why)."""


class _Unreadable(Exception):
    """The pickle is well formed but what it describes cannot be (a storage that does not fit)."""


class _Bound(Exception):
    """The pickle is over one of the reader's bounds (its text is the whole reason, "...; refused")."""


_OPCODES = frozenset({
    "PROTO", "STOP", "NONE", "NEWTRUE", "NEWFALSE", "BININT", "BININT1", "BININT2", "LONG1", "BINFLOAT",
    "BINUNICODE", "MARK", "EMPTY_LIST", "EMPTY_DICT", "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3",
    "SETITEM", "SETITEMS", "APPEND", "APPENDS", "BINPUT", "LONG_BINPUT", "BINGET", "LONG_BINGET", "GLOBAL",
    "BINPERSID", "REDUCE"})
"""The opcodes _Unpickler runs: those torch's weights-only unpickler runs (torch/_weights_only_unpickler.py,
torch 2.13), less four it runs that torch.save never writes for tensors and plain data (NEWOBJ,
BUILD, EMPTY_SET, SHORT_BINSTRING). Every other opcode is refused, as torch refuses it:
FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE, BINUNICODE8, the BINBYTES family, LONG4, POP,
POP_MARK, DUP, DICT, LIST, the text protocol, INST, OBJ, EXT, out-of-band buffers."""
_STATE_DICT_OPCODES = frozenset({"BUILD"})
"""Run in one form only: BUILD as torch.save writes it for a module's ``state_dict()`` (an
OrderedDict whose ``_metadata`` attribute, a dict of plain data, records each submodule's version),
so that ``hcexport import torch`` reads a plain state dict. The state must be exactly
{"_metadata": a dict} and its target an OrderedDict; it is then ignored (no attribute is set: the
state dict is its items). Any other BUILD is refused, as "Unsupported operand BUILD"."""


class _Unpickler:
    """An interpreter of the pickle opcodes torch.save writes (protocol 2): exactly those of
    _OPCODES, over pickletools.genops's decoding. It executes nothing: every value it makes is a
    str, number (integers within INT_RANGE), bool, None, tuple, list, dict, OrderedDict or
    Tensor (a description: no values are built here). A GLOBAL is one of the stand-ins of
    _GLOBALS or refused; REDUCE calls only the three rebuilds below, with their arguments checked;
    BINPERSID only names a storage of the archive. Dict keys are strings or integers (whose hashes
    cannot be made to collide in bulk, as a tuple's can). At most MAX_PICKLE_OPS opcodes run.
    There is no recursion: nesting costs no stack."""

    def __init__(self, archive: _Archive) -> None:
        self.archive = archive
        self.storages: dict[str, _Storage] = {}

    def load(self, data: bytes) -> Any:
        stack: list[Any] = []
        marks: list[list[Any]] = []
        memo: dict[int, Any] = {}

        def pop(n: int) -> list[Any]:
            if n > len(stack):
                raise _Refused("stack underflow")
            taken = stack[len(stack) - n:]
            del stack[len(stack) - n:]
            return taken

        def to_mark() -> list[Any]:
            nonlocal stack
            if not marks:
                raise _Refused("no MARK")
            items, stack = stack, marks.pop()
            return items

        for count, (op, arg_, _) in enumerate(pickletools.genops(data)):
            name = op.name
            arg: Any = arg_
            if name not in _OPCODES and name not in _STATE_DICT_OPCODES:
                raise _Refused(f"Unsupported operand {name}")
            if count >= MAX_PICKLE_OPS:
                raise _Bound(f"its pickle runs more than {MAX_PICKLE_OPS:,} opcodes; refused")
            if name == "PROTO":
                continue
            if name == "STOP":
                if len(stack) != 1 or marks:
                    raise _Refused("STOP with a stack that is not one value")
                return stack[0]
            if name in ("NONE", "NEWTRUE", "NEWFALSE"):
                stack.append({"NONE": None, "NEWTRUE": True, "NEWFALSE": False}[name])
            elif name == "LONG1":
                if not INT_RANGE[0] <= arg < INT_RANGE[1]:
                    raise _Bound(f"its pickle holds an integer of {int(arg).bit_length()} bits, outside the 64-bit "
                                 "range (int64 and uint64) that a checkpoint's numbers use; refused")
                stack.append(arg)
            elif name in ("BININT", "BININT1", "BININT2", "BINFLOAT", "BINUNICODE"):
                stack.append(arg)
            elif name == "MARK":
                marks.append(stack)
                stack = []
            elif name in ("EMPTY_LIST", "EMPTY_DICT", "EMPTY_TUPLE"):
                stack.append({"EMPTY_LIST": [], "EMPTY_DICT": {}, "EMPTY_TUPLE": ()}[name])
            elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
                stack.append(tuple(pop(int(name[-1]))))
            elif name == "TUPLE":
                items = to_mark()  # (before ``stack.append`` is looked up: to_mark rebinds the stack)
                stack.append(tuple(items))
            elif name == "SETITEMS":
                items = to_mark()
                if len(items) % 2:
                    raise _Refused(f"{name} with an odd number of items")
                if not stack:
                    raise _Refused("stack underflow")
                self._set_items(stack[-1], items)
            elif name == "SETITEM":
                key, value = pop(2)
                if not stack:
                    raise _Refused("stack underflow")
                self._set_items(stack[-1], [key, value])
            elif name in ("APPEND", "APPENDS"):
                items = pop(1) if name == "APPEND" else to_mark()
                if not stack or type(stack[-1]) is not list:
                    raise _Refused(f"{name} to something that is not a list")
                stack[-1].extend(items)
            elif name in ("BINPUT", "LONG_BINPUT"):
                if not stack:
                    raise _Refused("memo write on an empty stack")
                memo[int(arg)] = stack[-1]
            elif name in ("BINGET", "LONG_BINGET"):
                if int(arg) not in memo:
                    raise _Refused(f"memo entry {arg} read before it was written")
                stack.append(memo[int(arg)])
            elif name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
                stack.append(self._global(module, attr))
            elif name == "BINPERSID":
                stack.append(self._storage(pop(1)[0]))
            elif name == "REDUCE":
                func, args = pop(2)
                stack.append(self._reduce(func, args))
            elif name == "BUILD":
                (state,) = pop(1)
                if not (stack and type(stack[-1]) is collections.OrderedDict and type(state) is dict
                        and list(state) == ["_metadata"] and type(state["_metadata"]) in (dict, collections.OrderedDict)):
                    raise _Refused("Unsupported operand BUILD (run only as a state_dict() writes it: an OrderedDict's "
                                   "_metadata)")
                # the module versions in _metadata are not needed: ignored, nothing is set
            else:  # (unreachable: _OPCODES names every branch above)
                raise _Refused(f"Unsupported operand {name}")
        raise _Refused("no STOP")

    def _set_items(self, d: Any, items: list[Any]) -> None:
        if type(d) not in (dict, collections.OrderedDict):
            raise _Refused("SETITEM on something that is not a dict")
        for key, value in zip(items[::2], items[1::2]):
            # str hashes are salted per process and int hashes collide only every 2^61 - 1, so no
            # file can make the inserts quadratic (a tuple's hash can be made to collide at will)
            if type(key) is not str and type(key) is not int:
                raise _Refused(f"a dict key of type {type(key).__name__} (a checkpoint's keys are strings)")
            d[key] = value

    def _global(self, module: str, name: str) -> _Global:
        g = _GLOBALS.get((module, name))
        if g is None:
            raise _Refused(f"Unsupported global: {module[:80]}.{name[:80]}")
        return g

    def _storage(self, pid: Any) -> _Storage:
        """('storage', torch.XStorage, key, location, numel): the entry PREFIX/data/KEY as X's dtype."""
        if not (type(pid) is tuple and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _Global)
                and pid[1].module == "torch" and pid[1].name in _STORAGE_DTYPES and type(pid[2]) is str
                and type(pid[3]) is str and type(pid[4]) is int and pid[4] >= 0):
            raise _Refused("a persistent id that is not ('storage', torch.XStorage, key, location, numel)")
        kind, key, numel = pid[1].name, pid[2], pid[4]
        dtype, layout = _STORAGE_DTYPES[kind]
        entry = f"{self.archive.prefix}/data/{key}"
        raw = self.archive.entries.get(entry.casefold())
        if raw is None:
            raise _Unreadable(f"its pickle names the storage {entry!r}, which the archive does not hold")
        width = np.dtype(layout).itemsize
        if len(raw) != numel * width:
            raise _Unreadable(f"storage {entry!r} holds {len(raw)} bytes; its pickle says {numel} {dtype} values "
                              f"({numel * width} bytes)")
        known = self.storages.get(key)
        if known is not None:
            if known.dtype != dtype:
                raise _Unreadable(f"storage {entry!r} is named as {known.dtype} and as {dtype}")
            return known
        values = np.frombuffer(raw, dtype=layout)
        if dtype == "bool" and (values.view(np.uint8) > 1).any():
            raise _Unreadable(f"storage {entry!r} holds bytes other than 0 and 1 for bool values")
        self.storages[key] = st = _Storage(key, dtype, values)
        return st

    def _reduce(self, func: Any, args: Any) -> Any:
        if not isinstance(func, _Global) or type(args) is not tuple:
            raise _Refused(f"REDUCE of {type(func).__name__ if not isinstance(func, _Global) else 'it'}, which is "
                           "not a tensor rebuild")
        if (func.module, func.name) == ("collections", "OrderedDict"):
            if args == ():
                return collections.OrderedDict()
            raise _Refused("OrderedDict with arguments")
        if func.name == "_rebuild_parameter":
            if len(args) == 3 and isinstance(args[0], Tensor) and type(args[1]) is bool and _no_hooks(args[2]):
                return args[0]
            raise _Refused("_rebuild_parameter with arguments other than (tensor, requires_grad, {})")
        if func.name == "_rebuild_tensor_v2":
            return self._tensor(args)
        raise _Refused(f"REDUCE of torch.{func.name}, which is not callable here")

    def _tensor(self, args: tuple) -> Tensor:
        """_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])."""
        if not (len(args) in (6, 7) and isinstance(args[0], _Storage) and type(args[1]) is int
                and type(args[2]) is tuple and type(args[3]) is tuple and type(args[4]) is bool
                and _no_hooks(args[5]) and (len(args) == 6 or args[6] is None)):
            raise _Refused("_rebuild_tensor_v2 with arguments other than (storage, offset, size, stride, "
                           "requires_grad, {})")
        st, offset, size, stride = args[0], args[1], args[2], args[3]
        if not (len(size) == len(stride) <= MAX_DIMS and all(type(v) is int and 0 <= v < 2 ** 63 for v in (*size, *stride))):
            raise _Unreadable(f"a tensor of size {short_repr(size)} and stride {short_repr(stride)}")
        n = len(st.values)
        numel = math.prod(size)
        last = offset + sum((d - 1) * s for d, s in zip(size, stride)) if numel else offset - 1
        if offset < 0 or (numel and last >= n) or offset > n:
            raise _Unreadable(f"a tensor of size {list(size)} at offset {offset} with stride {list(stride)} reaches "
                              f"past its storage of {n} values")
        if numel > n:  # zero or overlapping strides: torch makes a view, a contiguous copy would be larger
            raise _Bound(f"a tensor of size {short_repr(list(size), 80)} with stride {short_repr(list(stride), 80)} "
                         f"would expand its storage of {n} values; refused")
        if math.prod(d for d in size if d) * st.values.itemsize >= 2 ** 63:  # of no elements, but no array can be that shape
            raise _Unreadable(f"a tensor of size {short_repr(list(size), 80)}, which no array can have")
        return Tensor(st.dtype, tuple(size), st.values, offset, tuple(stride))


def _no_hooks(h: Any) -> bool:
    return type(h) in (dict, collections.OrderedDict) and not h


def _unpickle(path: Path, archive: _Archive) -> Any:
    """The checkpoint's object, read by _Unpickler from the checked archive."""
    version = archive.entries.get(f"{archive.prefix}/.data/version".casefold(),
                                  archive.entries.get(f"{archive.prefix}/version".casefold()))
    if version is None:
        raise _fail(path, "could not be read (the archive holds no version record; torch.save writes one)")
    text = version.decode("ascii", "replace").strip()
    if not (text.isdigit() and 1 <= int(text) <= MAX_VERSION):
        raise _fail(path, f"could not be read (archive version {text[:20]!r}; expected 1..{MAX_VERSION})")
    order = archive.entries.get(f"{archive.prefix}/byteorder".casefold(), b"little")
    if order != b"little":
        raise _fail(path, f"could not be read (its storages are {order[:20]!r}-endian; expected little-endian)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # as in _scan_pickle: a warning while decoding is a refusal
            return _Unpickler(archive).load(archive.pickle)
    except _Refused as e:
        raise _fail(path, f"refused by hcexport's weights-only unpickler ({str(e)[:160]})") from None
    except _Unreadable as e:
        raise _fail(path, f"could not be read ({str(e)[:200]})") from None
    except _Bound as e:
        raise _fail(path, str(e)) from None
    except BadCheckpoint:
        raise
    except Exception as e:  # pickletools on garbage (ValueError and others), a key that cannot be hashed
        raise _fail(path, f"has a corrupt pickle ({type(e).__name__}: {_first_line(e)})") from None


_TORCH_REASON = re.compile(r"(Unsupported (?:global|operand|class)[^.\n]*|Trying to [^.\n]*)")


def _torch_load(path: Path, data: bytes) -> Any:
    """torch.load of the bytes that were scanned. torch's own text is not passed on whole: it
    advises re-running with weights_only=False, which a tool for safe loading must never say."""
    import torch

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


def _check_bounded(path: Path, data: Any) -> None:
    """Before anything reads the unpickled object (a schema message's repr of a value, a walk of
    training, json.dumps of a manifest): each top-level value, and all of them together, expand
    to at most MAX_PLAIN_SIZE values and characters, nested at most MAX_NESTING deep."""
    if not isinstance(data, dict):
        return
    total = 0
    for key, value in data.items():
        try:
            total += plain_nodes(value, MAX_PLAIN_SIZE, max_depth=MAX_NESTING)
        except PlainDataProblem as e:
            where = key if isinstance(key, str) and re.fullmatch(r"[a-z_]{1,40}", key) else short_repr(key)
            raise _fail(path, f"{where} {e}; refused") from None
    if total > MAX_PLAIN_SIZE:
        raise _fail(path, f"its values expand to {total:,} values and characters together, more than "
                          f"{MAX_PLAIN_SIZE:,}; refused")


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
