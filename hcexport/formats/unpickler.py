"""hcexport's weights-only unpickler: an interpreter of the pickle opcodes torch's weights-only
unpickler runs (less four torch.save never writes), nothing else, over a zip archive that
hcexport.formats.torchzip has checked and whose pickle it has scanned. Its only globals are
stand-ins for the tensor rebuilds (and OrderedDict); a tensor is described (``Tensor``) from its
storage's zip entry after its dtype, size, offset and strides are checked against the entry, and
its values are built on first use only."""

from __future__ import annotations

import collections
import functools
import math
import pickletools
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadCheckpoint, short_repr
from hcexport.formats import torchzip
from hcexport.formats.torchzip import INT_RANGE, _Archive, _fail, _first_line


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
            if count >= torchzip.MAX_PICKLE_OPS:  # looked up as it runs: one bound with the scan's
                raise _Bound(f"its pickle runs more than {torchzip.MAX_PICKLE_OPS:,} opcodes; refused")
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
