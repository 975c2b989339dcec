"""Hostile checkpoint files, built byte by byte: pickles that would run code if anything
unpickled them (each one would create the canary file), and zip archives that play the
tricks a static scanner can miss.

Every payload that could execute targets ``canary``: if the file exists after a command,
something ran.
"""

from __future__ import annotations

import io
import os
import pickle
import random
import struct
import warnings
import zipfile
from collections import Counter
from pathlib import Path

import torch

PROTO2, PROTO4 = b"\x80\x02", b"\x80\x04"
STOP, TUPLE1, REDUCE, POP, MEMOIZE, STACK_GLOBAL = b".", b"\x85", b"R", b"0", b"\x94", b"\x93"
MARK, EMPTY_TUPLE, EMPTY_LIST, APPEND, EMPTY_DICT = b"(", b")", b"]", b"a", b"}"


def u(text: str) -> bytes:
    """SHORT_BINUNICODE."""
    b = text.encode()
    return b"\x8c" + bytes([len(b)]) + b


def bs(text: str) -> bytes:
    """SHORT_BINSTRING (a byte string the unpickler decodes to str)."""
    b = text.encode()
    return b"U" + bytes([len(b)]) + b


def binget(i: int) -> bytes:
    return b"h" + bytes([i])


def cmd(canary: Path) -> str:
    return f"touch {canary}"


class Evil:
    def __init__(self, canary: Path) -> None:
        self.canary = canary

    def __reduce__(self):
        return (os.system, (cmd(self.canary),))


def reduce_protocol2(canary: Path) -> bytes:
    """GLOBAL 'posix system' (the classic)."""
    return pickle.dumps(Evil(canary), protocol=2)


def reduce_protocol4(canary: Path) -> bytes:
    """STACK_GLOBAL from two SHORT_BINUNICODE names."""
    return pickle.dumps(Evil(canary), protocol=4)


def memo_decoy(canary: Path) -> bytes:
    """The real names go to the memo; allowed names are pushed last and popped; the memo
    entries then feed STACK_GLOBAL. A scanner that takes the last two strings it saw is fooled."""
    return (PROTO4 + u("posix") + MEMOIZE + POP + u("system") + MEMOIZE + POP
            + u("collections") + u("OrderedDict") + POP + POP
            + binget(0) + binget(1) + STACK_GLOBAL + u(cmd(canary)) + TUPLE1 + REDUCE + STOP)


def short_binstring(canary: Path) -> bytes:
    """Names pushed with SHORT_BINSTRING, after decoy unicode names a scanner does track."""
    return (PROTO4 + u("collections") + u("OrderedDict") + POP + POP
            + bs("posix") + bs("system") + STACK_GLOBAL + u(cmd(canary)) + TUPLE1 + REDUCE + STOP)


def dup_names(canary: Path) -> bytes:
    """The module name duplicated with DUP, the attribute from the memo."""
    return (PROTO4 + u("system") + MEMOIZE + POP + u("posix") + b"2" + POP + binget(0) + STACK_GLOBAL
            + u(cmd(canary)) + TUPLE1 + REDUCE + STOP)


def computed_name(canary: Path) -> bytes:
    """STACK_GLOBAL fed with an object some allowed call returned, not a literal string."""
    return (PROTO4 + u("collections") + u("OrderedDict") + STACK_GLOBAL + EMPTY_TUPLE + REDUCE
            + u("system") + STACK_GLOBAL + u(cmd(canary)) + TUPLE1 + REDUCE + STOP)


def protocol0_eval(canary: Path) -> bytes:
    """Text protocol: c__builtin__\\neval (GLOBAL with a newline-separated name)."""
    return b"c__builtin__\neval\n(V__import__('os').system('" + cmd(canary).encode() + b"')\ntR."


def inst_opcode(canary: Path) -> bytes:
    return b"(V" + cmd(canary).encode() + b"\niposix\nsystem\n."


def obj_opcode(canary: Path) -> bytes:
    """OBJ with an allowed class: OBJ itself is refused."""
    return PROTO2 + MARK + b"ccollections\nOrderedDict\n" + b"o" + STOP


def ext_opcode(canary: Path) -> bytes:
    """EXT1: a global from the copyreg extension registry."""
    return PROTO2 + b"\x82\x01" + STOP


def unwritten_memo(canary: Path) -> bytes:
    return PROTO4 + binget(7) + binget(8) + STACK_GLOBAL + STOP


def stack_underflow(canary: Path) -> bytes:
    return PROTO4 + STACK_GLOBAL + STOP


def torch_internal(canary: Path) -> bytes:
    """A torch function that is not a tensor rebuild: torch.load itself."""
    return PROTO2 + b"ctorch\nload\n" + u(str(canary)) + TUPLE1 + REDUCE + STOP


def set_and_counter(canary: Path) -> bytes:
    """What the audit hid under archive/DATA.PKL: harmless classes, but not on the list."""
    return pickle.dumps({"x": {1, 2}, "y": Counter("ab")}, protocol=2)


PICKLES = {f.__name__: f for f in (reduce_protocol2, reduce_protocol4, memo_decoy, short_binstring, dup_names,
                                   computed_name, protocol0_eval, inst_opcode, obj_opcode, ext_opcode,
                                   unwritten_memo, stack_underflow, torch_internal, set_and_counter)}


# ----------------------------------------------------------------------------- zips

def entries(good: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(good) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


def write_zip(path: Path, items: list[tuple[str, bytes]], compression: int = zipfile.ZIP_STORED) -> Path:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names are the point of one case
        with zipfile.ZipFile(buf, "w", compression=compression) as z:
            for name, data in items:
                z.writestr(name, data)
    path.write_bytes(buf.getvalue())
    return path


def with_pickle(good: Path, out: Path, data: bytes, name: str = "archive/data.pkl") -> Path:
    """The good checkpoint with its data.pkl replaced (under ``name``)."""
    items = [(n, d) for n, d in entries(good).items() if n != "archive/data.pkl"]
    return write_zip(out, [(name, data), *items])


def zip_cases(good: Path, canary: Path) -> dict:
    e = entries(good)
    rest = [(n, d) for n, d in e.items() if n != "archive/data.pkl"]
    evil = reduce_protocol2(canary)

    def case_collision(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), ("archive/DATA.PKL", evil), *rest])

    def upper_only(out):
        return write_zip(out, [("archive/DATA.PKL", set_and_counter(canary)), *rest])

    def two_pickles(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), ("archive/extra.pkl", evil), *rest])

    def outside_folder(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), *rest, ("other/data.pkl", evil)])

    def exact_duplicate(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), *rest, ("archive/data.pkl", evil)])

    def bad_crc(out):
        write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), *rest])
        raw = bytearray(out.read_bytes())
        at = raw.find(e["archive/data.pkl"][10:40])
        raw[at] ^= 0xFF
        out.write_bytes(bytes(raw))
        return out

    def compressed(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), *rest], zipfile.ZIP_DEFLATED)

    def torchscript(out):
        return write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), ("archive/constants.pkl", evil), *rest])

    def empty_zip(out):
        return write_zip(out, [])

    def patched(out, at: int, value: bytes, marker: bytes = b"PK\x01\x02"):
        write_zip(out, [("archive/data.pkl", e["archive/data.pkl"]), *rest])
        raw = bytearray(out.read_bytes())
        base = raw.find(marker) if marker else len(raw) - 22  # the first central-directory header, or the EOCD
        raw[base + at:base + at + len(value)] = value
        out.write_bytes(bytes(raw))
        return out

    def encrypted_entry(out):  # general-purpose flag bit 0 in the central directory
        return patched(out, 8, b"\x01\x00")

    def spans_disks(out):  # the end record says disk 1: zipfile.is_zipfile itself raises here
        return patched(out, 4, b"\x01\x00", marker=b"")

    def bad_central_directory(out):
        return patched(out, 0, b"PK\x09\x09")

    return {f.__name__: f for f in (case_collision, upper_only, two_pickles, outside_folder, exact_duplicate,
                                    bad_crc, compressed, torchscript, empty_zip, encrypted_entry, spans_disks,
                                    bad_central_directory)}


def file_cases(good: Path) -> dict:
    raw = good.read_bytes()

    def empty(out):
        out.write_bytes(b"")
        return out

    def truncated(out):
        out.write_bytes(raw[: len(raw) // 2])
        return out

    def garbage(out):
        out.write_bytes(b"garbage" + random.Random(0).randbytes(4096))  # seeded; never starts like a pickle
        return out

    def legacy_pickle(out):
        out.write_bytes(pickle.dumps({"a": 1}, protocol=2))
        return out

    def zip_tail_only(out):
        out.write_bytes(b"PK\x05\x06" + b"\0" * 18)
        return out

    def zip64_offset_overflow(out):
        """torch.save writes a zip64 end record; the top byte of its 8-byte "start of the central
        directory" set high makes zipfile seek past what Python can (OverflowError)."""
        at = raw.rfind(b"PK\x06\x06")
        assert at > 0, "no zip64 end record in the checkpoint"
        b = bytearray(raw)
        b[at + 55] = 0xE8
        out.write_bytes(bytes(b))
        return out

    return {f.__name__: f for f in (empty, truncated, garbage, legacy_pickle, zip_tail_only, zip64_offset_overflow)}


# ----------------------------------------------------------------------------- schema

def nested(depth: int) -> bytes:
    """A pickled list nested ``depth`` deep, built without recursion."""
    return PROTO2 + EMPTY_LIST * depth + APPEND * (depth - 1) + STOP


def load_raw(good: Path) -> dict:
    return torch.load(good, weights_only=True)


def schema_cases(good: Path) -> dict:
    """Checkpoints torch loads fine that break hcexport's schema (and RELIABILITY.md's list)."""

    def edit(fn):
        def build(out):
            d = load_raw(good)
            fn(d)
            torch.save(d, out)
            return out
        build.__name__ = fn.__name__
        return build

    def unknown_format(d):
        d["format"] = "hcexport-checkpoint/9"

    def not_hcexport(d):
        del d["format"]

    def missing_key(d):
        del d["task"]

    def extra_key(d):
        d["payload"] = 1

    def zero_subpolicies(d):
        d["architecture"]["num_subpolicies"] = 0

    def huge_subpolicies(d):
        d["architecture"]["num_subpolicies"] = 10**9

    def nan_weight(d):
        d["actor"]["gate.0.weight"][0, 0] = float("nan")

    def inf_bias(d):
        d["actor"]["bias"][0] = float("inf")

    def float64_tensor(d):
        d["actor"]["bias"] = d["actor"]["bias"].double()

    def int_tensor(d):
        d["actor"]["bias"] = d["actor"]["bias"].int()

    def wrong_shape(d):
        d["actor"]["coef_map.weight"] = d["actor"]["coef_map.weight"][:-1]

    def bounds_1e39(d):
        d["task"]["action_low"], d["task"]["action_high"] = [-1e39], [1e39]

    def bounds_width_overflows(d):
        d["task"]["action_low"], d["task"]["action_high"] = [-3.4e38], [3.4e38]

    def bounds_reversed(d):
        d["task"]["action_low"], d["task"]["action_high"] = [1.0], [-1.0]

    def bounds_nan(d):
        d["task"]["action_low"] = [float("nan")]

    def lone_surrogate_name(d):
        d["task"]["feature_names"][0] = "pole\ud800"

    def version_is_a_dict(d):
        d["hcexport_version"] = {"major": 0}

    def env_not_text(d):
        d["task"]["env"] = 5

    def names_wrong_count(d):
        d["task"]["feature_names"] = d["task"]["feature_names"][:2]

    def tensor_in_evaluation(d):
        d["evaluation"]["returns"] = torch.zeros(3)

    def non_text_key(d):
        d["training"][3] = "x"

    def bool_dimension(d):
        d["architecture"]["obs_dim"] = True

    def negative_temperature(d):
        d["architecture"]["temperature"] = -1.0

    def ranges(d, **changes):
        n = len(d["task"]["feature_names"])
        r = {"source": "replay", "count": 10, "seed": None, "min": [-1.0] * n, "max": [1.0] * n,
             "p0_1": [-0.5] * n, "p99_9": [0.5] * n}
        r.update(changes)
        d["training"]["observation_ranges"] = r

    def ranges_min_above_max(d):
        ranges(d, min=[2.0] * 5, p0_1=[2.0] * 5, p99_9=[2.0] * 5)

    def ranges_nan(d):
        ranges(d, max=[float("nan")] * 5)

    def ranges_unknown_source(d):
        ranges(d, source="guessed")

    def ranges_wrong_count(d):
        ranges(d, min=[-1.0] * 4)

    def ranges_above_float32(d):
        ranges(d, max=[1e39] * 5)

    def deep_training(out):
        """training.config nested 5,000 lists deep, pickled by hand (no recursion)."""
        d = load_raw(good)
        d["training"]["config"] = "@@DEEP@@"
        buf = io.BytesIO()
        torch.save(d, buf)
        raw = entries_from(buf.getvalue())
        pkl = raw["archive/data.pkl"]
        marker = b"X" + struct.pack("<I", 8) + b"@@DEEP@@"  # BINUNICODE: torch.save pickles with protocol 2
        assert marker in pkl
        deep = EMPTY_LIST * 5000 + APPEND * 4999
        raw["archive/data.pkl"] = pkl.replace(marker, deep, 1)
        return write_zip(out, list(raw.items()))

    fns = [unknown_format, not_hcexport, missing_key, extra_key, zero_subpolicies, huge_subpolicies, nan_weight,
           inf_bias, float64_tensor, int_tensor, wrong_shape, bounds_1e39, bounds_width_overflows, bounds_reversed,
           bounds_nan, lone_surrogate_name, version_is_a_dict, env_not_text, names_wrong_count, tensor_in_evaluation,
           non_text_key, bool_dimension, negative_temperature, ranges_min_above_max, ranges_nan, ranges_unknown_source,
           ranges_wrong_count, ranges_above_float32]
    out = {f.__name__: edit(f) for f in fns}
    out["deep_training"] = deep_training
    return out


def entries_from(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


# ----------------------------------------------------------------------------- reader bounds (issue 24)

MARKER = "@@HCEXPORT-VALUE@@"


def binunicode(text: str) -> bytes:
    """BINUNICODE, the string opcode torch.save (protocol 2) writes."""
    b = text.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def binint(v: int) -> bytes:
    return b"J" + struct.pack("<i", v)


def with_value(good: Path, out: Path, section: str, key: str, ops: bytes, storages: dict[str, bytes] | None = None) -> Path:
    """The good checkpoint with ``section[key]`` replaced by the value the pickle opcodes ``ops``
    push, and ``storages`` added to the archive (PREFIX/data/NAME). Everything else is what
    torch.save wrote."""
    d = load_raw(good)
    d[section][key] = MARKER
    buf = io.BytesIO()
    torch.save(d, buf)
    raw = entries_from(buf.getvalue())
    name = next(n for n in raw if n.endswith("/data.pkl"))
    prefix = name.split("/", 1)[0]
    marker = binunicode(MARKER)
    assert raw[name].count(marker) == 1
    raw[name] = raw[name].replace(marker, ops)
    raw.update({f"{prefix}/data/{k}": v for k, v in (storages or {}).items()})
    return write_zip(out, list(raw.items()))


def rebuild_tensor(storage: str, kind: str, numel: int, offset: int, size: tuple[int, ...],
                   stride: tuple[int, ...]) -> bytes:
    """_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict()) as protocol-2 opcodes,
    the storage named by a persistent id ('storage', torch.KIND, STORAGE, 'cpu', NUMEL)."""
    pid = (MARK + binunicode("storage") + f"ctorch\n{kind}\n".encode() + binunicode(storage) + binunicode("cpu")
           + binint(numel) + b"tQ")
    def tup(vs):
        return MARK + b"".join(binint(v) for v in vs) + b"t"
    return (b"ctorch._utils\n_rebuild_tensor_v2\n" + MARK + pid + binint(offset) + tup(size) + tup(stride)
            + b"\x89" + b"ccollections\nOrderedDict\n" + EMPTY_TUPLE + REDUCE + b"t" + REDUCE)


def stride_zero_tensor(good: Path, out: Path, section: str = "evaluation", size: tuple[int, int] = (65536, 65536),
                       kind: str = "ByteStorage") -> Path:
    """N4: a [65536, 65536] uint8 tensor with stride [0, 0] over a one-value storage (4 GiB if it
    is materialised; torch.load makes a view)."""
    width = {"ByteStorage": 1, "FloatStorage": 4}[kind]
    return with_value(good, out, section, "expanded",
                      rebuild_tensor("n4", kind, 1, 0, size, (0, 0)), {"n4": b"\x01" * width})


def doubling_lists(levels: int = 44) -> list:
    """N5: L[i+1] = [L[i], L[i]]: 2 * levels + 1 objects, 2 ** (levels + 1) - 1 paths."""
    v: list = []
    for _ in range(levels):
        v = [v, v]
    return v


def doubling_training(good: Path, out: Path, levels: int = 44) -> Path:
    """N5: training.shared holds doubling_lists(levels); torch.save memoises each level once."""
    d = load_raw(good)
    d["training"]["shared"] = doubling_lists(levels)
    torch.save(d, out)
    return out


def long4_integer(good: Path, out: Path, digits: int = 5000) -> Path:
    """N13: a ``digits``-digit integer in training, as LONG4 (which torch's weights-only
    unpickler refuses; torch.save writes LONG1 for every int it meets up to 2040 bits)."""
    n = 10 ** (digits - 1)
    b = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return with_value(good, out, "training", "big", b"\x8b" + struct.pack("<i", len(b)) + b)


def long1_integer(good: Path, out: Path, nbytes: int = 200) -> Path:
    """An integer of ``nbytes`` bytes as LONG1 (what torch.save writes for a big int; torch reads it)."""
    b = (1 << (8 * nbytes - 2)).to_bytes(nbytes, "little", signed=True)
    return with_value(good, out, "training", "big", b"\x8a" + bytes([nbytes]) + b)


def memoize_opcode(good: Path, out: Path) -> Path:
    """A string memoised with MEMOIZE (protocol 4), which torch's weights-only unpickler refuses."""
    return with_value(good, out, "training", "memo", binunicode("x") + MEMOIZE)


def self_containing_list(good: Path, out: Path) -> Path:
    """training.loop = L where L = [L]: a cycle, built from the memo (torch.save cannot write one)."""
    return with_value(good, out, "training", "loop", EMPTY_LIST + b"r\x00\x00\x00\x7f" + b"j\x00\x00\x00\x7f" + APPEND)


def shared_string(good: Path, out: Path, chars: int = 100_000, copies: int = 200) -> Path:
    """evaluation.notes: one 100,000-character string referenced 200 times (20 M characters
    when written out)."""
    ops = (EMPTY_LIST + MARK + binunicode("n" * chars) + b"r\x00\x00\x00\x7f" + b"j\x00\x00\x00\x7f" * (copies - 1)
           + b"e")
    return with_value(good, out, "evaluation", "notes", ops)


def bad_escape_string(good: Path, out: Path) -> Path:
    """A text-protocol STRING with an invalid escape (S'\\q'): decoding it warns (DeprecationWarning),
    which the scan must turn into its refusal rather than print."""
    return with_value(good, out, "training", "text", b"S'\\q'\n")
