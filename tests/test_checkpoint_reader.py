"""hcexport's weights-only unpickler (formats/checkpoint._unpickle): the same values as torch.load,
bit for bit, on real checkpoints and on torch.save files of every storage type and layout; and a
one-line refusal of everything else (globals and callables off the list, opcodes that build
objects, storages that do not fit their entries), with nothing executed."""

import collections
import io
import pickle
import zipfile

import numpy as np
import pytest
import torch

from hcexport.cli import main
from hcexport.errors import BadCheckpoint
from hcexport.formats import checkpoint, torchzip

from conftest import REPO
from factories import random_checkpoint

BUNDLED = [REPO / "examples" / "cartpole_swingup_hc8.pt", REPO / "examples" / "walker_walk_hc8.pt"]


def read(path):
    """What checkpoint.load reads before its schema checks: the zip, the scan, the unpickler."""
    archive = checkpoint._archive(path, path.read_bytes())
    checkpoint._scan_pickle(path, archive.pickle)
    return checkpoint._unpickle(path, archive)


def same(ours, theirs, where="top"):
    """``ours`` (hcexport's reader) is ``theirs`` (torch.load): the same structure, and every tensor
    the same dtype, shape and bytes."""
    if isinstance(theirs, torch.Tensor):
        assert isinstance(ours, checkpoint.Tensor), where
        assert ours.dtype == str(theirs.dtype).replace("torch.", ""), where
        assert ours.shape == tuple(theirs.shape), where
        t = theirs.detach().contiguous()
        if t.dtype == torch.bfloat16:
            t = t.view(torch.int16)
        assert ours.values.tobytes() == t.numpy().tobytes(), where
        assert ours.values.flags.c_contiguous and not ours.values.flags.writeable, where
    elif isinstance(theirs, dict):
        assert type(ours) is type(theirs) and list(ours) == list(theirs), where
        for k in theirs:
            same(ours[k], theirs[k], f"{where}.{k}")
    elif isinstance(theirs, (list, tuple)):
        assert type(ours) is type(theirs) and len(ours) == len(theirs), where
        for i, (a, b) in enumerate(zip(ours, theirs)):
            same(a, b, f"{where}[{i}]")
    else:
        assert type(ours) is type(theirs) and (ours == theirs or (ours != ours and theirs != theirs)), where


@pytest.mark.parametrize("path", BUNDLED, ids=lambda p: p.name)
def test_the_bundled_checkpoints_read_as_torch_reads_them(path):
    same(read(path), torch.load(path, weights_only=True))
    ckpt = checkpoint.load(path)
    loaded = torch.load(path, weights_only=True)["actor"]
    for key, values in ckpt.actor.items():
        assert values.tobytes() == loaded[key].numpy().tobytes(), key


def test_a_fresh_checkpoint_and_its_actor(tmp_path):
    path = random_checkpoint(tmp_path / "r.pt", seed=11)
    same(read(path), torch.load(path, weights_only=True))
    # build_actor's torch reads the same values, and the policy is the one torch's piecewise form gives
    ckpt = checkpoint.load(path)
    actor = checkpoint.build_actor(ckpt)
    coefficients, bias = actor.piecewise_linear()
    policy = checkpoint.to_policy(ckpt)
    assert policy.coefficients.tobytes() == coefficients.numpy().tobytes()
    assert policy.bias.tobytes() == bias.numpy().tobytes()
    layers = [m for m in actor.gate if isinstance(m, torch.nn.Linear)]
    for got, m in zip(policy.gate, layers):
        assert got.weight.tobytes() == m.weight.detach().numpy().tobytes()
        assert got.bias.tobytes() == m.bias.detach().numpy().tobytes()


def saved(tmp_path, obj, name="x.pt"):
    p = tmp_path / name
    torch.save(obj, p)
    return p


def test_every_storage_type_and_layout(tmp_path):
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 8, generator=g)
    shared = torch.arange(24, dtype=torch.float32)
    obj = {
        "dtypes": {str(dt): (base * 7).to(dt) for dt in (torch.float32, torch.float64, torch.float16, torch.bfloat16,
                                                         torch.int64, torch.int32, torch.int16, torch.int8,
                                                         torch.uint8, torch.bool)},
        "special": torch.tensor([float("nan"), float("inf"), -0.0, 1e-45, -3.4e38]),
        "views": [base[1:, ::2], base.t(), base[2], base[:, 3:4], base.expand(3, 6, 8)[1], base[4:4]],
        "shared": (shared[2:10], shared.view(4, 6)[1:, 2:]),
        "scalar": torch.tensor(2.5), "empty": torch.zeros(0, 3), "ordered": collections.OrderedDict(a=base[0]),
        "parameter": torch.nn.Parameter(base[:2].clone()),
        "plain": [1, -2**63, 2**64 - 1, 2**40, 2.5, True, None, "é"], "nested": {"k": [[[]]], 3: {}},
    }
    path = saved(tmp_path, obj)
    same(read(path), torch.load(path, weights_only=True))


def test_a_deeply_nested_list_reads_without_recursion(tmp_path):
    """100,000 lists deep (torch.save itself cannot write that; the pickle is built by hand)."""
    depth = 100_000
    path = archive(tmp_path, None)
    rewrite(path, b"\x80\x02" + b"]" * depth + b"a" * (depth - 1) + b".")
    got = read(path)
    for _ in range(depth - 1):
        got = got[0]
    assert got == []


# -- what it refuses --------------------------------------------------------------------------

class Storage:
    """A persistent id, as torch.save writes one for each storage."""

    def __init__(self, kind="FloatStorage", key="0", numel=4, location="cpu"):
        self.pid = ("storage", getattr(torch, kind), key, location, numel)


class Rebuild:
    def __init__(self, *args, fn=torch._utils._rebuild_tensor_v2):
        self.args, self.fn = args, fn

    def __reduce__(self):
        return (self.fn, self.args)


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        return obj.pid if isinstance(obj, Storage) else None


def archive(tmp_path, obj, storages=None, extra=(), drop=(), name="bad.pt"):
    """A torch.save-shaped zip holding ``obj`` pickled (protocol 2) and the storages' bytes."""
    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(obj)
    items = [("archive/data.pkl", buf.getvalue()), ("archive/byteorder", b"little"), ("archive/version", b"3\n"),
             *((f"archive/data/{k}", v) for k, v in (storages or {"0": np.arange(4, dtype="<f4").tobytes()}).items())]
    path = tmp_path / name
    with zipfile.ZipFile(path, "w") as z:
        for n, d in [*(i for i in items if i[0] not in drop), *extra]:
            z.writestr(n, d)
    return path


def rewrite(path, data):
    """Replace the archive's data.pkl with ``data``."""
    with zipfile.ZipFile(path) as z:
        raw = {n: z.read(n) for n in z.namelist()}
    with zipfile.ZipFile(path, "w") as z:
        for n, d in raw.items():
            z.writestr(n, data if n == "archive/data.pkl" else d)


def tensor(storage=None, offset=0, size=(4,), stride=(1,), hooks=None):
    return Rebuild(storage or Storage(), offset, size, stride, False,
                   collections.OrderedDict() if hooks is None else hooks)


def test_the_planted_archive_builder_writes_what_torch_reads(tmp_path):
    """The builder below is faithful: its well-formed file reads as torch reads it."""
    path = archive(tmp_path, {"t": tensor(offset=1, size=(3,))})
    same(read(path), torch.load(path, weights_only=True))
    assert read(path)["t"].values.tolist() == [1.0, 2.0, 3.0]


BAD = {
    "offset_beyond_entry": (lambda: {"t": tensor(offset=2, size=(3,))}, {}, r"reaches past its storage of 4 values"),
    "stride_beyond_entry": (lambda: {"t": tensor(size=(2, 2), stride=(3, 1))}, {}, "reaches past its storage"),
    "negative_stride": (lambda: {"t": tensor(size=(2,), stride=(-1,))}, {}, r"stride \(-1,\)"),
    "truncated_storage": (lambda: {"t": tensor()}, {"0": b"\0" * 12},
                          r"holds 12 bytes; its pickle says 4 float32 values \(16 bytes\)"),
    "mismatched_dtype": (lambda: {"t": tensor(Storage("DoubleStorage"))}, {},
                         r"holds 16 bytes; its pickle says 4 float64 values \(32 bytes\)"),
    "one_storage_two_dtypes": (lambda: {"a": tensor(), "b": tensor(Storage("IntStorage"))}, {},
                               "is named as float32 and as int32"),
    "missing_storage": (lambda: {"t": tensor(Storage(key="9"))}, {}, r"names the storage 'archive/data/9'"),
    "bool_bytes": (lambda: {"t": tensor(Storage("BoolStorage"))}, {"0": bytes([0, 1, 2, 1])}, "other than 0 and 1"),
    "hooks": (lambda: {"t": tensor(hooks=collections.OrderedDict(h=1))}, {}, "_rebuild_tensor_v2 with arguments"),
    "reduce_of_a_storage_class": (lambda: {"t": Rebuild(fn=torch.FloatStorage)}, {}, "not callable here"),
    "reduce_of_a_listed_call_with_other_arguments": (lambda: {"t": Rebuild([("a", 1)], fn=collections.OrderedDict)},
                                                     {}, "OrderedDict with arguments"),
    "parameter_of_a_number": (lambda: {"t": Rebuild(1.0, False, collections.OrderedDict(),
                                                    fn=torch._utils._rebuild_parameter)}, {}, "_rebuild_parameter"),
    "pid_not_a_storage": (lambda: {"s": Storage(key=3)}, {}, "persistent id"),
    # N4: more elements than the storage holds (zero or overlapping strides), which torch makes a view of
    "stride_zero_expands": (lambda: {"t": tensor(Storage(numel=1), size=(4,), stride=(0,))}, {"0": b"\0" * 4},
                            r"a tensor of size \[4\] with stride \[0\] would expand its storage of 1 values; refused"),
    "overlapping_strides_expand": (lambda: {"t": tensor(Storage(numel=3), size=(2, 2), stride=(1, 1))},
                                   {"0": b"\0" * 12}, r"size \[2, 2\] with stride \[1, 1\] would expand its storage of 3"),
    "size_past_int64": (lambda: {"t": tensor(size=(0, 2 ** 63), stride=(1, 1))}, {},
                        r"a tensor of size \(0, 9223372036854775808\) and stride \(1, 1\)"),
    "no_array_can_have_that_shape": (lambda: {"t": tensor(size=(0, 2 ** 62, 2 ** 62), stride=(1, 1, 1))}, {},
                                     r"of size \[0, 4611686018427387904, 4611686018427387904\], which no array can have"),
    "tuple_key": (lambda: {("a", 1): 2}, {}, r"a dict key of type tuple \(a checkpoint's keys are strings\)"),
    "integer_past_uint64": (lambda: {"n": 2 ** 64}, {}, r"an integer of 65 bits, outside the 64-bit range"),
    "integer_below_int64": (lambda: {"n": -2 ** 63 - 1}, {}, r"an integer of 64 bits, outside the 64-bit range"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_malformed_tensors_are_refused_in_one_line(tmp_path, name, capsys):
    make, storages, says = BAD[name]
    path = archive(tmp_path, make(), storages or None)
    with pytest.raises(BadCheckpoint, match=says) as e:
        read(path)
    assert "\n" not in str(e.value) and "bad.pt" in str(e.value)
    # through the command line: exit 2, one line, nothing written
    assert main(["compile", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_reduce_of_an_unlisted_callable_runs_nothing(tmp_path, monkeypatch):
    """os.system and eval (GLOBAL), with the static scan switched off: the unpickler's own
    allow-list refuses them, and nothing runs."""
    import os

    canary = tmp_path / "CANARY"
    for fn, arg in ((os.system, f"touch {canary}"), (eval, f"open({str(canary)!r}, 'w')")):
        path = archive(tmp_path, {"t": Rebuild(arg, fn=fn)})
        monkeypatch.setattr(checkpoint, "_scan_pickle", lambda path, data: None)
        with pytest.raises(BadCheckpoint, match=r"hcexport's weights-only unpickler \(Unsupported global: "
                                                r"(posix\.system|__builtin__\.eval)\)"):
            read(path)
        assert not canary.exists()


@pytest.mark.parametrize("op,says", [
    (b"(c" + b"collections\nOrderedDict\n" + b")\x81", "Unsupported operand NEWOBJ"),
    (b"ccollections\nOrderedDict\n)R}b", "Unsupported operand BUILD"),
    (b"\x8f", "Unsupported operand EMPTY_SET"),
    (b"I1\n", "Unsupported operand INT"),
    (b"\x97", "Unsupported operand NEXT_BUFFER"),
])
def test_opcodes_that_build_objects_are_refused(tmp_path, monkeypatch, op, says):
    """Opcodes outside what torch.save writes, even where the static scan would let them by."""
    monkeypatch.setattr(checkpoint, "_scan_pickle", lambda path, data: None)
    path = archive(tmp_path, None)
    rewrite(path, b"\x80\x05" + op + b".")
    with pytest.raises(BadCheckpoint, match=says):
        read(path)


@pytest.mark.parametrize("change,says", [
    ({"drop": ("archive/version",)}, "no version record"),
    ({"extra": (("archive/version", b"99\n"),), "drop": ("archive/version",)}, r"archive version '99'"),
    ({"extra": (("archive/byteorder", b"big"),), "drop": ("archive/byteorder",)}, "b'big'-endian"),
])
def test_archive_records_torch_checks_are_checked(tmp_path, change, says):
    path = archive(tmp_path, {"t": tensor()}, **change)
    with pytest.raises(BadCheckpoint, match=says):
        read(path)


def test_a_bundled_checkpoint_with_a_storage_cut_short(tmp_path, capsys):
    """A real checkpoint whose largest storage lost its last float: refused in one line."""
    src = BUNDLED[0]
    with zipfile.ZipFile(src) as z:
        items = {i.filename: z.read(i) for i in z.infolist()}
    big = max((n for n in items if "/data/" in n), key=lambda n: len(items[n]))
    items[big] = items[big][:-4]
    path = tmp_path / "cut.pt"
    with zipfile.ZipFile(path, "w") as z:
        for n, d in items.items():
            z.writestr(n, d)
    with pytest.raises(BadCheckpoint, match=r"holds 262140 bytes; its pickle says 65536 float32 values"):
        checkpoint.load(path)
    with pytest.raises(RuntimeError):  # torch refuses it too, in its own words
        torch.load(path, weights_only=True)


@pytest.mark.parametrize("record,at,value,says", [
    ("end", 4, b"\x01\x00", "unsupported multidisk archive"),        # this disk's number
    ("end", 8, b"\x01\x00", "unsupported multidisk archive"),        # entries on this disk != entries
    ("central", 34, b"\x02\x00", "unsupported multidisk archive"),   # an entry starts on disk 2
    ("central", 8, b"\x00\x20", "unsupported encryption"),           # the masked-local-directory flag
])
def test_what_torchs_zip_reader_refuses_is_refused(tmp_path, record, at, value, says):
    """Archives Python's zipfile reads but torch's (miniz) refuses: refused here too, in miniz's
    words, although this reader never calls torch."""
    path = random_checkpoint(tmp_path / "good.pt", seed=2)
    with zipfile.ZipFile(path) as z:
        items = [(i.filename, z.read(i)) for i in z.infolist()]
    bad = tmp_path / "bad.pt"
    with zipfile.ZipFile(bad, "w") as z:  # Python's writer: no zip64 records, one end record
        for n, d in items:
            z.writestr(n, d)
    raw = bytearray(bad.read_bytes())
    base = raw.rfind(b"PK\x05\x06") if record == "end" else raw.find(b"PK\x01\x02")
    raw[base + at:base + at + len(value)] = value
    bad.write_bytes(bytes(raw))
    with pytest.raises(RuntimeError):
        torch.load(bad, weights_only=True)
    with pytest.raises(BadCheckpoint, match=f"is a zip file torch's reader refuses \\({says}\\)"):
        checkpoint.load(bad)


# -- the reader's bounds (issue 24) -------------------------------------------------------------

def test_overlapping_strides_within_the_storage_read_as_torch_reads_them(tmp_path):
    """Refused is a tensor with more elements than its storage; overlap alone is read (as torch does)."""
    path = archive(tmp_path, {"t": tensor(size=(2, 2), stride=(1, 1))})
    same(read(path), torch.load(path, weights_only=True))


def test_a_stride_no_element_steps_by_is_read_as_torch_reads_it(tmp_path):
    """The fuzz's seed 8611: a (1, 256) actor weight with stride (2^63 - 1, 1) made numpy's byte
    stride overflow a C long (OverflowError, a traceback from load). A dimension of size 1, or a
    tensor of no elements, never steps by its stride: read as torch reads it."""
    obj = {"row": tensor(size=(1, 4), stride=(2 ** 63 - 1, 1)), "none": tensor(size=(0, 3), stride=(2 ** 62, 1))}
    path = archive(tmp_path, obj)
    same(read(path), torch.load(path, weights_only=True))
    good = random_checkpoint(tmp_path / "good.pt", seed=6)
    d = torch.load(good, weights_only=True)
    bias = d["actor"]["bias"]
    d["actor"]["bias"] = torch.empty(0).set_(bias.untyped_storage(), 0, (1,), (2 ** 62,))
    torch.save(d, tmp_path / "s.pt")
    assert checkpoint.load(tmp_path / "s.pt").actor["bias"].tobytes() == bias.numpy().tobytes()


def _torchs_opcodes():
    """The opcodes torch's weights-only unpickler runs, read from its source (torch/_weights_only_unpickler.py)."""
    import inspect
    import re

    from torch import _weights_only_unpickler as wo

    body = inspect.getsource(wo.Unpickler.load)
    return set(re.findall(r"key\[0\] == (\w+)\[0\]", body)) | set(re.findall(r"(\w+)\[0\][,\]]", body))


def test_the_unpickler_runs_exactly_the_opcodes_torch_runs_less_four():
    """N13: the reader ran LONG4 and MEMOIZE, which torch refuses. Now its set is torch's, less four
    opcodes torch.save never writes for tensors and plain data."""
    theirs = _torchs_opcodes()
    assert {"BINGET", "LONG_BINGET", "BINPUT", "LONG_BINPUT", "GLOBAL", "REDUCE", "LONG1"} <= theirs, theirs
    assert checkpoint._OPCODES == theirs - {"NEWOBJ", "BUILD", "EMPTY_SET", "SHORT_BINSTRING"}


REFUSED_BY_TORCH = {  # one opcode each, that the reader once ran and torch's weights-only unpickler refuses
    "FRAME": b"\x95\x01\x00\x00\x00\x00\x00\x00\x00N", "MEMOIZE": b"N\x94", "LONG4": b"\x8b\x01\x00\x00\x00\x05",
    "SHORT_BINUNICODE": b"\x8c\x01a", "BINUNICODE8": b"\x8d\x01\x00\x00\x00\x00\x00\x00\x00a",
    "SHORT_BINBYTES": b"C\x01a", "BINBYTES": b"B\x01\x00\x00\x00a", "BINBYTES8": b"\x8e\x01\x00\x00\x00\x00\x00\x00\x00a",
    "POP": b"NN0", "POP_MARK": b"N(N1", "DUP": b"]2a", "DICT": b"(d", "LIST": b"(l",
    "STACK_GLOBAL": b"X\x0b\x00\x00\x00collectionsX\x0b\x00\x00\x00OrderedDict\x93)R",
}


@pytest.mark.parametrize("name", sorted(REFUSED_BY_TORCH))
def test_what_torchs_unpickler_refuses_is_refused(tmp_path, monkeypatch, name):
    monkeypatch.setattr(checkpoint, "_scan_pickle", lambda path, data: None)
    path = archive(tmp_path, None)
    rewrite(path, b"\x80\x02" + REFUSED_BY_TORCH[name] + b".")
    with pytest.raises(pickle.UnpicklingError):
        torch.load(path, weights_only=True)
    with pytest.raises(BadCheckpoint, match=rf"weights-only unpickler \(Unsupported operand {name}\)$"):
        read(path)


def test_the_widest_integers_torch_save_writes_for_64_bits_read(tmp_path):
    path = saved(tmp_path, {"n": [2 ** 64 - 1, -2 ** 63, 2 ** 63, 0]})
    same(read(path), torch.load(path, weights_only=True))


def test_only_the_actors_tensors_are_built(tmp_path, monkeypatch):
    """N4 (the laziness half): a tensor outside the actor is described, never built; here it sits in
    training, and the refusal names it without its values ever being made."""
    good = random_checkpoint(tmp_path / "good.pt", seed=3)
    d = torch.load(good, weights_only=True)
    d["training"]["big"] = torch.zeros(1 << 16)
    torch.save(d, tmp_path / "t.pt")
    built = []
    real = checkpoint.Tensor.values.func
    monkeypatch.setattr(checkpoint.Tensor, "values", property(lambda t: (built.append(t.shape), real(t))[1]))
    with pytest.raises(BadCheckpoint, match="training holds a Tensor"):
        checkpoint.load(tmp_path / "t.pt")
    assert (1 << 16,) not in built and set(built) == {tuple(t.shape) for t in d["actor"].values()}


def test_actor_tensors_sharing_one_storage_are_not_built_past_the_file(tmp_path):
    """Each tensor holds at most its storage; the actor's tensors all viewing one storage would
    together be built to twice the file: refused before any is built. torch reads it (as views)."""
    good = random_checkpoint(tmp_path / "good.pt", gate_hidden=(512, 512, 512), seed=4)
    d = torch.load(good, weights_only=True)
    base = torch.zeros(max(t.numel() for t in d["actor"].values()))
    d["actor"] = {k: base[:t.numel()].view(t.shape) for k, t in d["actor"].items()}
    torch.save(d, tmp_path / "shared.pt")
    assert torch.load(tmp_path / "shared.pt", weights_only=True)["actor"]["gate.4.weight"].shape == (512, 512)
    with pytest.raises(BadCheckpoint, match=r"the actor's tensors would take 2,1\d\d,\d\d\d bytes, more than the "
                                            r"1,0\d\d,\d\d\d-byte file holds \(tensors that share one storage\); refused$"):
        checkpoint.load(tmp_path / "shared.pt")


def test_the_pickle_is_bounded_in_bytes_and_opcodes(tmp_path, monkeypatch):
    """The scan (first, for load and read_plain alike) and the unpickler (the scan disabled) both
    stop at MAX_PICKLE_OPS; the scan refuses a pickle over MAX_PICKLE_BYTES before decoding it."""
    path = archive(tmp_path, [None] * 600)  # 600 NONEs, MARK, APPENDS, EMPTY_LIST, PROTO, STOP (+ BINPUT)
    monkeypatch.setattr(torchzip, "MAX_PICKLE_OPS", 500)
    with pytest.raises(BadCheckpoint, match=r"its pickle runs more than 500 opcodes; refused$"):
        read(path)
    with pytest.raises(BadCheckpoint, match=r"its pickle runs more than 500 opcodes; refused$"):
        checkpoint._unpickle(path, checkpoint._archive(path, path.read_bytes()))
    monkeypatch.setattr(torchzip, "MAX_PICKLE_OPS", 700)
    assert read(path) == [None] * 600
    monkeypatch.setattr(torchzip, "MAX_PICKLE_BYTES", 100)
    with pytest.raises(BadCheckpoint, match=r"has a pickle of 6\d\d bytes, over the 100-byte limit"):
        read(path)


def test_plain_nodes_counts_what_a_writer_writes_and_visits_each_object_once():
    """The walk every reader's bound uses: shared values counted each time they are reached,
    strings by their length, cycles and depth refused; a DAG of 2^45 paths is measured at once."""
    doubling = payloads().doubling_lists
    assert checkpoint.plain_nodes(doubling(10)) == 2 ** 11 - 1
    assert checkpoint.plain_nodes({"ab": "xyz", "n": [1, 2.5, None]}) == 1 + 3 + 4 + 2 + 4
    assert checkpoint.plain_nodes(torch.zeros(10 ** 6)) == 1  # anything not a container is one leaf
    assert checkpoint.plain_nodes(doubling(10), budget=2 ** 11 - 1) == 2 ** 11 - 1
    with pytest.raises(checkpoint.PlainDataProblem, match=r"expands to more than 2,046 values and characters"):
        checkpoint.plain_nodes(doubling(10), budget=2 ** 11 - 2)
    with pytest.raises(checkpoint.PlainDataProblem, match=r"expands to more than 8,000,000"):
        checkpoint.plain_nodes(doubling(44))
    loop: list = []
    loop.append([loop])
    with pytest.raises(checkpoint.PlainDataProblem, match="contains itself"):
        checkpoint.plain_nodes({"a": loop})
    # depth: a list first met shallow, then again below 60 levels, is too deep the second time
    inner = [[[[1]]]]  # height 4
    deep: list = [inner]
    for _ in range(60):
        deep = [deep]
    assert checkpoint.plain_nodes([inner, deep[0][0][0][0][0]], max_depth=64)
    with pytest.raises(checkpoint.PlainDataProblem, match="is nested more than 64 deep"):
        checkpoint.plain_nodes([inner, deep], max_depth=64)
    assert checkpoint.plain_nodes([inner, deep], max_depth=66)


def payloads():
    import sys

    sys.path.insert(0, str(REPO / "tests" / "hostile"))
    import payloads as p

    return p


@pytest.mark.parametrize("key", ["format", "hcexport_version", "architecture", "task"])
def test_every_top_level_value_is_bounded_before_it_is_read(tmp_path, key):
    """N5 beyond training: a message that names a bad value (repr), or a walk of the task, would
    expand a shared value too; each top-level value is bounded before the schema looks at it."""
    good = random_checkpoint(tmp_path / "good.pt", seed=5)
    d = torch.load(good, weights_only=True)
    d[key] = payloads().doubling_lists(40) if key in ("format", "hcexport_version") else \
        {**d[key], "extra": payloads().doubling_lists(40)}
    torch.save(d, tmp_path / "dag.pt")
    with pytest.raises(BadCheckpoint, match=rf"': {key} expands to more than 8,000,000 values"):
        checkpoint.load(tmp_path / "dag.pt")


def test_read_plain_bounds_the_object_torch_loads(tmp_path):
    """Snapshots (read_plain): torch.load makes views, so no tensor outgrows the file; the object it
    returns is bounded as a checkpoint's is: expanded size, depth, cycles."""
    deep: list = []
    for _ in range(70):
        deep = [deep]
    for obj, says in [({"x": payloads().doubling_lists(44)}, "its object expands to more than 8,000,000"),
                      ({"x": deep}, "its object is nested more than 65 deep")]:
        with pytest.raises(BadCheckpoint, match=says):
            checkpoint.read_plain(saved(tmp_path, obj))
    assert checkpoint.read_plain(saved(tmp_path, {"x": payloads().doubling_lists(20), "t": torch.zeros(3)}))[0]["x"]


def test_the_checkpoint_fuzz():
    """benchmarks/fuzz_checkpoint.py's mutations of the bundled checkpoint, seeds 0..1499, in this
    process: no exception but BadCheckpoint, no input past its 10 s alarm, nothing hcexport reads
    that torch refuses, and everything both read the same values (load: the actor byte for byte,
    training and evaluation; the reader alone: the whole object). The mutations must reach the
    unpickler: more than a quarter of them are read by both."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("fuzz_checkpoint", REPO / "benchmarks" / "fuzz_checkpoint.py")
    fuzz = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_checkpoint", fuzz)  # (its dataclasses look their module up there)
    spec.loader.exec_module(fuzz)
    c = fuzz.run(range(1500))
    assert c.inputs == 1500
    assert c.tracebacks == [], c.tracebacks[:10]
    assert c.hangs == [], c.hangs[:10]
    assert c.accepted_torch_refused == [], c.accepted_torch_refused[:10]
    assert c.differ == [], c.differ[:10]
    assert c.both_read["load"] > 400 and c.both_read["reader"] > 400, c
    assert set(c.kinds) == set(fuzz.KINDS)
