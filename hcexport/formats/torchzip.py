"""The torch.save container, read without torch and never trusted: the file's bytes read once
(``_read_bytes``), checked as a zip (``_archive``: one pickle, at the name torch's reader will use,
no names equal up to case, every CRC, the central directory as torch's miniz reads it), and the
pickle scanned statically (``_scan_pickle``: a model of the unpickler's stack and memo; any global
outside a short allow-list is refused); the bounds every reader keeps (issue 24: MAX_PICKLE_BYTES,
MAX_PICKLE_OPS, INT_RANGE, MAX_PLAIN_SIZE, MAX_NESTING) with ``plain_nodes``, the one bounded walk
of plain data; and ``_torch_load``, torch.load(weights_only=True) of the scanned bytes where torch
runs anyway. hcexport.formats.unpickler reads the scanned pickle; hcexport.formats.checkpoint checks
what it gives against the schema. Every problem is one BadCheckpoint line, "checkpoint PATH: ..."."""

from __future__ import annotations

import io
import pickle
import pickletools
import re
import struct
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hcexport.errors import BadCheckpoint, short_repr

MAX_FILE_BYTES = 256 * 1024 * 1024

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



def _fail(path: Path, what: str) -> BadCheckpoint:
    return BadCheckpoint(f"checkpoint {str(path)!r}: {what}")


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
