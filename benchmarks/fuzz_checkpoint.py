"""Seeded mutation fuzz of the checkpoint reader, against torch.load(weights_only=True).

    .venv/bin/python benchmarks/fuzz_checkpoint.py [--seeds 10000] [--start 0] [--per-input 10]

Each seed mutates the bundled checkpoint examples/cartpole_swingup_hc8.pt one way (``mutate``):
bytes of the pickle, of a storage or of the zip's own records changed; or, aware of the pickle's
opcodes, an integer argument changed (sizes, strides, offsets, memo indexes, lengths), an opcode
duplicated, inserted (any of pickle's opcodes, with an argument), deleted, swapped with the next,
replaced by a read of the memo, or the pickle cut short; or a storage cut or lengthened. The
archive is then written again with every CRC-32 right (except for the mutations of the zip's
records, made in torch.save's own bytes), so that the mutation reaches the unpickler rather
than dying at the CRC check.

Each input is read by hcexport (``checkpoint.load``, and the reader alone: the zip, the scan and
the unpickler, before the schema) and by torch.load(weights_only=True), in this process, under a
per-input alarm. Reported: tracebacks (any exception from hcexport other than BadCheckpoint),
hangs (the alarm), inputs hcexport reads but torch refuses (a defect), inputs torch reads but
hcexport refuses (allowed: hcexport's reader is the stricter), and for every input both read,
whether the values differ (the actor's tensors byte for byte, training and evaluation equal;
for the reader alone, the whole object, as tests/test_checkpoint_reader.py's ``same``). 1,500
seeds run in the suite (tests/test_checkpoint_reader.py::test_the_checkpoint_fuzz), the same
generator in the same process.
"""

from __future__ import annotations

import argparse
import io
import math
import pickletools
import random
import signal
import struct
import sys
import tempfile
import time
import warnings
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
BASE = REPO / "examples" / "cartpole_swingup_hc8.pt"


# -- the mutations ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Base:
    """The checkpoint mutated: its bytes as torch.save wrote them, and its entries in order."""

    raw: bytes
    entries: tuple[tuple[str, bytes], ...]
    pickle_name: str
    ops: tuple[tuple[str, Any, int, int], ...]
    """The pickle's opcodes: name, argument, start, end (byte positions)."""

    @classmethod
    def read(cls, path: Path = BASE) -> Base:
        raw = path.read_bytes()
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            entries = tuple((i.filename, z.read(i)) for i in z.infolist())
        name = next(n for n, _ in entries if n.endswith("/data.pkl"))
        pkl = dict(entries)[name]
        found = list(pickletools.genops(pkl))
        ops = tuple((op.name, arg, pos, found[i + 1][2] if i + 1 < len(found) else len(pkl))
                    for i, (op, arg, pos) in enumerate(found))
        return cls(raw, entries, name, ops)


def rezip(entries: list[tuple[str, bytes]]) -> bytes:
    """The entries as a stored (uncompressed) zip, every CRC-32 computed afresh."""
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
            for name, data in entries:
                z.writestr(name, data)
    return buf.getvalue()


INTERESTING = (0, 1, 2, -1, 7, 127, 128, 255, 256, 65535, 65536, 2 ** 31 - 1, -2 ** 31, 2 ** 32 - 1, 2 ** 63 - 1,
               2 ** 64, -2 ** 63 - 1, 10 ** 30)
INT_OPS = {"BININT1", "BININT2", "BININT", "LONG1", "BINPUT", "LONG_BINPUT", "BINGET", "LONG_BINGET", "PROTO"}
NAMES = (b"torch\nFloatStorage\n", b"torch\nByteStorage\n", b"collections\nOrderedDict\n",
         b"torch._utils\n_rebuild_tensor_v2\n", b"torch._utils\n_rebuild_parameter\n", b"posix\nsystem\n",
         b"builtins\nset\n", b"0\n", b"-1\n", b"1" * 30 + b"\n", b"x\n")


def encode_int(name: str, v: int) -> bytes:
    """``name``'s opcode carrying ``v`` where it can hold it; else, for a memo index or PROTO, the
    value cut to fit, and for a number the narrowest integer opcode that holds it (LONG1 past 32 bits)."""
    one, four = {"BINPUT": b"q", "BINGET": b"h", "PROTO": b"\x80"}, {"LONG_BINPUT": b"r", "LONG_BINGET": b"j"}
    if name in one:
        return one[name] + bytes([v % 256])
    if name in four:
        return four[name] + struct.pack("<I", v % 2 ** 32)
    if name == "BININT1" and 0 <= v < 256:
        return b"K" + bytes([v])
    if name == "BININT2" and 0 <= v < 65536:
        return b"M" + struct.pack("<H", v)
    if -2 ** 31 <= v < 2 ** 31:
        return b"J" + struct.pack("<i", v)
    n = (v.bit_length() + 8) // 8
    return b"\x8a" + bytes([n]) + v.to_bytes(n, "little", signed=True)


def random_op(rng: random.Random) -> bytes:
    """Any of pickle's opcodes, with an argument of the right shape."""
    op = rng.choice(pickletools.opcodes)
    code = op.code.encode("latin-1")
    arg = op.arg
    if arg is None:
        return code
    if arg.n > 0:
        return code + rng.randbytes(arg.n)
    if arg.n == pickletools.UP_TO_NEWLINE:
        return code + rng.choice(NAMES)
    if arg.n == pickletools.TAKEN_FROM_ARGUMENT1:
        k = rng.randrange(0, 40)
        return code + bytes([k]) + rng.randbytes(k)
    if arg.n == pickletools.TAKEN_FROM_ARGUMENT4:
        k = rng.randrange(0, 40)
        return code + struct.pack("<I", k) + rng.randbytes(k)
    if arg.n == pickletools.TAKEN_FROM_ARGUMENT8U:
        k = rng.randrange(0, 40)
        return code + struct.pack("<Q", k) + rng.randbytes(k)
    if arg.n == pickletools.TAKEN_FROM_ARGUMENT4U:
        k = rng.randrange(0, 40)
        return code + struct.pack("<I", k) + rng.randbytes(k)
    return code + rng.randbytes(rng.randrange(0, 9))


KINDS = ("pickle_bytes", "storage_bytes", "zip_bytes", "pickle_int", "pickle_int", "pickle_int", "pickle_duplicate",
         "pickle_insert", "pickle_delete", "pickle_swap", "pickle_memo_read", "pickle_truncate", "storage_length")
"""One seed, one kind (seed % len): integer arguments are the richest vein, so they get three turns."""


def mutate(base: Base, seed: int) -> tuple[str, bytes]:
    """The mutation ``seed`` names: (its kind, the file's bytes). Deterministic in the seed."""
    rng = random.Random(seed)
    kind = KINDS[seed % len(KINDS)]
    entries = [list(e) for e in base.entries]
    index = {n: i for i, (n, _) in enumerate(base.entries)}
    pkl = bytearray(dict(base.entries)[base.pickle_name])
    ops = base.ops
    storages = [n for n, d in base.entries if "/data/" in n and d]
    if kind == "zip_bytes":
        raw = bytearray(base.raw)
        regions = [(len(raw) - 200, len(raw))]  # the zip64 and end records
        cd = raw.find(b"PK\x01\x02")
        regions.append((cd, len(raw) - 22))  # the central directory
        with zipfile.ZipFile(io.BytesIO(base.raw)) as z:
            for info in z.infolist():  # each local header with its name
                regions.append((info.header_offset, info.header_offset + 30 + len(info.filename.encode()) + 4))
        lo, hi = rng.choice(regions)
        for _ in range(rng.randint(1, 4)):
            raw[rng.randrange(max(0, lo), hi)] = rng.randrange(256)
        return kind, bytes(raw)
    if kind == "pickle_bytes":
        for _ in range(rng.randint(1, 4)):
            pkl[rng.randrange(len(pkl))] = rng.randrange(256)
    elif kind == "storage_bytes":
        name = rng.choice(storages)
        data = bytearray(entries[index[name]][1])
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        entries[index[name]][1] = bytes(data)
    elif kind == "storage_length":
        name = rng.choice(storages)
        data = entries[index[name]][1]
        cut = rng.choice([-1, -4, -8, 1, 4, 8, -len(data)])
        entries[index[name]][1] = data[:cut] if cut < 0 else data + rng.randbytes(cut)
    elif kind == "pickle_int":
        candidates = [o for o in ops if o[0] in INT_OPS]
        name, arg, start, end = rng.choice(candidates)
        v = rng.choice([*INTERESTING, arg + 1, arg - 1, arg * 2, arg * 1000, rng.randrange(-2 ** 40, 2 ** 40)])
        pkl[start:end] = encode_int(name, v)
    elif kind in ("pickle_duplicate", "pickle_delete", "pickle_swap", "pickle_memo_read", "pickle_insert",
                  "pickle_truncate"):
        i = rng.randrange(1, len(ops) - 1)  # never PROTO or STOP itself
        _, _, start, end = ops[i]
        if kind == "pickle_duplicate":
            pkl[end:end] = pkl[start:end] * rng.choice([1, 1, 2, 100])
        elif kind == "pickle_delete":
            del pkl[start:end]
        elif kind == "pickle_swap":
            _, _, s2, e2 = ops[i + 1]
            pkl[start:e2] = pkl[end:e2] + pkl[start:end]
        elif kind == "pickle_memo_read":
            puts = [o[1] for o in ops if o[0] in ("BINPUT", "LONG_BINPUT")]
            pkl[start:end] = encode_int("BINGET" if max(puts) < 256 else "LONG_BINGET", rng.choice(puts))
        elif kind == "pickle_insert":
            pkl[start:start] = b"".join(random_op(rng) for _ in range(rng.randint(1, 3)))
        else:
            del pkl[start:]
            if rng.random() < 0.5:
                pkl += b"."
    entries[index[base.pickle_name]][1] = bytes(pkl)
    return kind, rezip([(n, d) for n, d in entries])


# -- reading both ways ----------------------------------------------------------------------------

class Hang(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise Hang()


def equal(a: Any, b: Any) -> bool:
    """Plain data equal, type for type (NaN equal to NaN)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(equal(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


def same_object(ours: Any, theirs: Any) -> bool:
    """The reader's object is torch.load's: the same structure, every tensor the same dtype, shape and bytes
    (a storage or a global the pickle leaves as a value: the reader's stand-in, which the schema refuses,
    against torch's storage of the same bytes or its object)."""
    import torch

    from hcexport.formats import unpickler

    todo = [(ours, theirs)]
    seen = set()  # pairs compared already: a mutation that makes the memo share a list makes a DAG
    while todo:
        a, b = todo.pop()
        if (id(a), id(b)) in seen:
            continue
        seen.add((id(a), id(b)))
        if isinstance(a, unpickler._Storage):  # a storage the pickle names outside a tensor
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TypedStorage is deprecated
                if not (isinstance(b, torch.storage.TypedStorage) and bytes(b.untyped().tolist()) == a.values.tobytes()):
                    return False
        elif isinstance(a, unpickler._Global):  # a global of the list the pickle leaves as a value
            if isinstance(b, (dict, list, tuple, str, int, float, bool, type(None), torch.Tensor)):
                return False
        elif isinstance(b, torch.Tensor):
            t = b.detach().contiguous()
            if t.dtype == torch.bfloat16:
                t = t.view(torch.int16)
            if not (isinstance(a, unpickler.Tensor) and a.dtype == str(b.dtype).replace("torch.", "")
                    and a.shape == tuple(b.shape) and a.values.tobytes() == t.numpy().tobytes()):
                return False
        elif isinstance(b, dict):
            if type(a) is not type(b) or list(a) != list(b):
                return False
            todo.extend((a[k], b[k]) for k in b)
        elif isinstance(b, (list, tuple)):
            if type(a) is not type(b) or len(a) != len(b):
                return False
            todo.extend(zip(a, b))
        elif not equal(a, b):
            return False
    return True


@dataclass
class Counts:
    inputs: int = 0
    kinds: Counter = field(default_factory=Counter)
    tracebacks: list = field(default_factory=list)
    """(seed, kind, exception) for every exception from hcexport other than BadCheckpoint."""
    hangs: list = field(default_factory=list)
    accepted_torch_refused: list = field(default_factory=list)
    """(seed, kind, level): hcexport read what torch refuses (a defect); level "load" or "reader"."""
    refused_torch_accepted: Counter = field(default_factory=Counter)
    """level -> inputs torch reads and hcexport refuses (allowed: hcexport is the stricter)."""
    both_read: Counter = field(default_factory=Counter)
    """level -> inputs both read."""
    differ: list = field(default_factory=list)
    """(seed, kind, level): both read it, and the values differ."""
    both_refused: Counter = field(default_factory=Counter)

    def merge(self, other: Counts) -> None:
        for name in ("inputs", "kinds", "tracebacks", "hangs", "accepted_torch_refused", "refused_torch_accepted",
                     "both_read", "differ", "both_refused"):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def defects(self) -> int:
        return len(self.tracebacks) + len(self.hangs) + len(self.accepted_torch_refused) + len(self.differ)


def _guarded(fn, per_input: int):
    signal.alarm(per_input)
    try:
        return "ok", fn()
    except Hang:
        return "hang", None
    except Exception as e:  # noqa: BLE001 (every exception is an outcome here)
        return "raised", e
    finally:
        signal.alarm(0)


def run(seeds, base: Base | None = None, per_input: int = 10, folder: Path | None = None) -> Counts:
    """Mutate, read both ways, compare; every outcome counted (see the module's docstring)."""
    import torch

    from hcexport.errors import BadCheckpoint
    from hcexport.formats import checkpoint

    base = base or Base.read()
    counts = Counts()
    old = signal.signal(signal.SIGALRM, _alarm)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(folder or tmp) / "fuzz.pt"
        try:
            for seed in seeds:
                kind, data = mutate(base, seed)
                counts.inputs += 1
                counts.kinds[kind] += 1
                path.write_bytes(data)

                def reader(data: bytes = data) -> Any:
                    archive = checkpoint._archive(path, data)
                    checkpoint._scan_pickle(path, archive.pickle)
                    return checkpoint._unpickle(path, archive)

                def theirs_load(data: bytes = data) -> Any:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)

                t_state, theirs = _guarded(theirs_load, per_input)
                for level, fn in (("load", lambda: checkpoint.load(path)), ("reader", reader)):
                    state, ours = _guarded(fn, per_input)
                    if state == "hang":
                        counts.hangs.append((seed, kind, level))
                        continue
                    if state == "raised" and not isinstance(ours, BadCheckpoint):
                        counts.tracebacks.append((seed, kind, level, f"{type(ours).__name__}: {str(ours)[:200]}"))
                        continue
                    if t_state == "hang":
                        continue  # torch's own hang: counted as its refusal below, never hcexport's
                    if state == "ok" and t_state != "ok":
                        counts.accepted_torch_refused.append((seed, kind, level))
                    elif state != "ok" and t_state == "ok":
                        counts.refused_torch_accepted[level] += 1
                    elif state != "ok":
                        counts.both_refused[level] += 1
                    else:
                        counts.both_read[level] += 1
                        if not (same_actor(ours, theirs) if level == "load" else same_object(ours, theirs)):
                            counts.differ.append((seed, kind, level))
        finally:
            signal.signal(signal.SIGALRM, old)
    return counts


def same_actor(ckpt: Any, theirs: Any) -> bool:
    """A loaded Checkpoint is torch.load's object: every actor tensor byte for byte, training and evaluation equal."""
    if not (isinstance(theirs, dict) and isinstance(theirs.get("actor"), dict)):
        return False
    actor = theirs["actor"]
    if set(actor) != set(ckpt.actor):
        return False
    for key, values in ckpt.actor.items():
        t = actor[key].detach().contiguous()
        if str(t.dtype) != "torch.float32" or tuple(t.shape) != values.shape or t.numpy().tobytes() != values.tobytes():
            return False
    return equal(ckpt.training, theirs["training"]) and equal(ckpt.evaluation, theirs["evaluation"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10_000)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--per-input", type=int, default=10, help="seconds before an input counts as a hang")
    ap.add_argument("--memory-gib", type=float, default=6.0, help="address-space cap of this process (0: none)")
    args = ap.parse_args(argv)
    if args.memory_gib:  # a runaway reader (hcexport's or torch's) fails with MemoryError, not the machine
        import resource

        cap = int(args.memory_gib * 1024 ** 3)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    t0 = time.perf_counter()
    c = Counts()
    base = Base.read()
    for chunk in range(args.start, args.start + args.seeds, 1000):
        part = run(range(chunk, min(chunk + 1000, args.start + args.seeds)), base=base, per_input=args.per_input)
        c.merge(part)
        print(f"  ... {c.inputs} inputs, {time.perf_counter() - t0:.0f} s, defects so far {c.defects()}", flush=True)
    wall = time.perf_counter() - t0
    print(f"checkpoint fuzz: {c.inputs} mutations of {BASE.relative_to(REPO)} (seeds {args.start}.."
          f"{args.start + args.seeds - 1}), {wall:.1f} s wall, {1000 * wall / max(c.inputs, 1):.2f} ms each")
    print("  kinds: " + ", ".join(f"{k} {n}" for k, n in sorted(c.kinds.items())))
    for level in ("load", "reader"):
        print(f"  {level:6s}: both read {c.both_read[level]}, both refused {c.both_refused[level]}, "
              f"hcexport refused what torch reads {c.refused_torch_accepted[level]}, "
              f"hcexport read what torch refuses {sum(1 for x in c.accepted_torch_refused if x[2] == level)}, "
              f"values differ {sum(1 for x in c.differ if x[2] == level)}")
    print(f"  tracebacks {len(c.tracebacks)}, hangs {len(c.hangs)}")
    for row in [*c.tracebacks, *c.hangs, *c.accepted_torch_refused, *c.differ][:40]:
        print("   ", row)
    return 1 if c.defects() else 0


if __name__ == "__main__":
    sys.exit(main())
