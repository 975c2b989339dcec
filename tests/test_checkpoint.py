"""Checkpoints: round trip, and one precise one-line error (exit 2) per bad checkpoint."""

import os
import subprocess
import sys
import warnings
import zipfile

import numpy as np
import pytest
import torch

from hcexport.cli import main
from hcexport.errors import BadCheckpoint
from hcexport.formats import checkpoint, torchzip

from factories import random_checkpoint


def raw(path):
    return torch.load(path, weights_only=True)


def resave(tmp_path, data, name="bad.pt"):
    p = tmp_path / name
    torch.save(data, p)
    return p


@pytest.fixture
def good(tmp_path):
    return random_checkpoint(tmp_path / "good.pt", obs_dim=5, act_dim=1, num_subpolicies=8)


def test_round_trip(good):
    ckpt = checkpoint.load(good)
    assert ckpt.arch.num_subpolicies == 8 and ckpt.task.env == "cartpole_swingup"
    assert all(t.dtype == np.float32 and t.flags.c_contiguous for t in ckpt.actor.values())
    actor = checkpoint.build_actor(ckpt)
    assert actor.piecewise_linear()[0].shape == (8, 1, 5)
    assert len(ckpt.sha256) == 64


class Evil:
    """A pickle whose __reduce__ would create a file."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_code_carrying_pickle_is_refused_without_running(tmp_path, good):
    marker = tmp_path / "pwned"
    data = raw(good)
    data["training"]["config"] = Evil(marker)
    bad = resave(tmp_path, data)
    with pytest.raises(BadCheckpoint, match="system.*could run code"):
        checkpoint.load(bad)
    assert not marker.exists()


def test_code_carrying_pickle_is_refused_with_force_no_weights_only(tmp_path, good):
    marker = tmp_path / "pwned"
    data = raw(good)
    data["evaluation"] = Evil(marker)
    bad = resave(tmp_path, data)
    env = {**os.environ, "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"}
    r = subprocess.run([sys.executable, "-m", "hcexport", "evaluate", str(bad)], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "refused" in r.stderr
    assert not marker.exists()


def test_weights_only_is_the_second_line_of_defence(tmp_path, good, monkeypatch):
    """Even if the static scan let a global through, hcexport's weights-only unpickler refuses it
    (its allow-list is its own, not the scan's _check_global)."""
    marker = tmp_path / "pwned"
    data = raw(good)
    data["evaluation"] = Evil(marker)
    bad = resave(tmp_path, data)
    monkeypatch.setattr(torchzip, "_check_global", lambda *a: None)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(BadCheckpoint, match="weights-only"):
        checkpoint.load(bad)
    assert not marker.exists()


def mutate(key_path, value=None, delete=False):
    def apply(data):
        d = data
        for k in key_path[:-1]:
            d = d[k]
        if delete:
            del d[key_path[-1]]
        else:
            d[key_path[-1]] = value(d[key_path[-1]]) if callable(value) else value
        return data
    return apply


BAD_SCHEMAS = [
    ("missing_key", mutate(["task"], delete=True), "missing key 'task'"),
    ("missing_nested_key", mutate(["task", "feature_names"], delete=True), "missing key task.feature_names"),
    ("extra_key", lambda d: {**d, "surprise": 1}, "unexpected key 'surprise'"),
    ("unknown_version", mutate(["format"], "hcexport-checkpoint/99"), "unknown format version"),
    ("not_hcexport", mutate(["format"], "something-else"), "expected 'hcexport-checkpoint/1'"),
    ("dg_zero", mutate(["architecture", "num_subpolicies"], 0), r"d_G .* is 0, expected >= 1"),
    ("dg_huge", mutate(["architecture", "num_subpolicies"], 10**7), "over the limit"),
    ("shape_mismatch", mutate(["actor", "gate.0.weight"], lambda t: torch.zeros(3, 3)), r"shape \[3, 3\], expected \[64, 5\]"),
    ("float16", mutate(["actor", "bias"], lambda t: t.half()), "dtype float16, expected float32"),
    ("float64", mutate(["actor", "coef_map.weight"], lambda t: t.double()), "dtype float64, expected float32"),
    ("int", mutate(["actor", "gate.0.bias"], lambda t: t.long()), "dtype int64, expected float32"),
    ("nan", mutate(["actor", "gate.2.weight"], lambda t: t.index_fill(0, torch.tensor([0]), float("nan"))), "non-finite"),
    ("inf", mutate(["actor", "bias"], lambda t: torch.full_like(t, float("inf"))), "non-finite"),
    ("names_length", mutate(["task", "feature_names"], ["a", "b"]), "feature_names has 2 entries, expected 5"),
    ("bounds", mutate(["task", "action_low"], [2.0]), "is not below action_high"),
    ("not_a_dict", lambda d: [1, 2, 3], "holds a list"),
    ("missing_actor_key", mutate(["actor", "coef_map.bias"], delete=True), "missing key actor.coef_map.bias"),
]


@pytest.mark.parametrize("name,fn,message", BAD_SCHEMAS, ids=[b[0] for b in BAD_SCHEMAS])
def test_schema_errors(tmp_path, good, name, fn, message, capsys):
    bad = resave(tmp_path, fn(raw(good)))
    with pytest.raises(BadCheckpoint, match=message):
        checkpoint.load(bad)
    assert main(["evaluate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "bad.pt" in err
    assert err.rstrip().endswith(f"; see {checkpoint.SCHEMA_PAGE}"), err  # every schema error points to the page


def test_every_missing_key_is_counted_in_the_one_line(tmp_path, good):
    data = raw(good)
    for key in ("actor", "task", "training"):
        del data[key]
    with pytest.raises(BadCheckpoint, match=r"missing key 'actor' \(and 2 more: task, training\); see docs/checkpoint-"):
        checkpoint.load(resave(tmp_path, data))


# -- the schema, as a page and as a JSON Schema ------------------------------------------------

BUNDLED = ("cartpole_swingup_hc8.pt", "walker_walk_hc8.pt", "cartpole_swingup_hc8_tree.pt")


def _schema():
    import json

    return json.loads(checkpoint.schema_path().read_text())


def _validator():
    import jsonschema

    schema = _schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("name", BUNDLED)
def test_the_json_schema_accepts_the_bundled_checkpoints(name):
    from hcexport.resources import examples_dir

    view = checkpoint.plain_view(raw(examples_dir() / name))
    errors = sorted(str(e.message) for e in _validator().iter_errors(view))
    assert errors == []
    assert view["actor"]["coef_map.weight"]["shape"] == [checkpoint.load(examples_dir() / name).arch.act_dim
                                                         * checkpoint.load(examples_dir() / name).arch.obs_dim, 8]


@pytest.mark.parametrize("fault", ["missing_task", "extra_key", "float64_tensor", "odd_actor_name", "arch_extra",
                                   "bad_format", "gate_without_tree"])
def test_the_json_schema_refuses_what_the_reader_refuses(fault, tmp_path):
    """Each fault is refused by both, so the schema is no looser than the reader on these."""
    from hcexport.resources import examples_dir

    data = raw(examples_dir() / "cartpole_swingup_hc8.pt")
    if fault == "missing_task":
        del data["task"]
    elif fault == "extra_key":
        data["surprise"] = 1
    elif fault == "float64_tensor":
        data["actor"]["bias"] = data["actor"]["bias"].double()
    elif fault == "odd_actor_name":
        data["actor"]["gate.1.weight"] = torch.zeros(2, 2)
    elif fault == "arch_extra":
        data["architecture"]["depth"] = 3
    elif fault == "bad_format":
        data["format"] = "hcexport-checkpoint/2"
    elif fault == "gate_without_tree":
        data["gate"] = "tree"
    assert list(_validator().iter_errors(checkpoint.plain_view(data)))
    with pytest.raises(BadCheckpoint, match="; see docs/checkpoint-schema.md"):
        checkpoint.load(resave(tmp_path, data))


def test_the_json_schema_requires_the_readers_keys():
    """The JSON Schema's required keys are the reader's constants (a key added to one and not the
    other fails here)."""
    from hcexport.sensors import FeatureRanges

    schema = _schema()
    props = schema["properties"]
    assert schema["required"] == list(checkpoint.TOP_KEYS)
    assert set(props) == {*checkpoint.TOP_KEYS, *checkpoint.TREE_KEYS}
    assert props["architecture"]["required"] == list(checkpoint.ARCH_KEYS)
    assert props["task"]["required"] == list(checkpoint.TASK_KEYS)
    assert props["tree"]["required"] == list(checkpoint.TREE_ENTRY_KEYS)
    assert schema["$defs"]["ranges"]["required"] == list(FeatureRanges.KEYS)
    assert checkpoint.RANGES_KEY in props["training"]["properties"]


def test_the_page_lists_every_key_the_reader_requires():
    from hcexport.policy import Architecture
    from hcexport.sensors import FeatureRanges

    from conftest import REPO

    page = (REPO / checkpoint.SCHEMA_PAGE).read_text(encoding="utf-8")
    keys = [*checkpoint.TOP_KEYS, *checkpoint.TREE_KEYS, *checkpoint.ARCH_KEYS, *checkpoint.TASK_KEYS,
            *checkpoint.TREE_ENTRY_KEYS, f"training.{checkpoint.RANGES_KEY}", *FeatureRanges.KEYS,
            "feature", "threshold", "left", "right", "leaf"]
    # the actor's tensors, with the layer index written as the page writes it ({2i})
    shapes = checkpoint.expected_actor_shapes(Architecture(obs_dim=3, act_dim=2, num_subpolicies=4))
    keys += sorted({__import__("re").sub(r"\.[0-9]+\.", ".{2i}.", k) for k in shapes})
    missing = [k for k in keys if f"`{k}`" not in page]
    assert missing == []
    assert "W[a * n + j, k] + c[a * n + j]" in page  # the coefficient map's layout, written out


def test_the_schema_file_is_package_data():
    """pyproject's package-data pattern for the hcexport package matches the schema's path, so the
    wheel carries it (tests/test_packaging.py builds a wheel)."""
    import fnmatch

    import tomllib

    from conftest import REPO

    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["hcexport"]
    rel = checkpoint.schema_path().relative_to(REPO / "hcexport").as_posix()
    assert any(fnmatch.fnmatch(rel, p) for p in patterns), (rel, patterns)


def test_the_documented_coefficient_layout_is_to_policys(tmp_path):
    """docs/checkpoint-schema.md's formula, element by element, against to_policy and against the torch
    actor's own coef_map(one-hot), on a policy with several actions (the layout matters only there)."""
    ckpt = checkpoint.load(random_checkpoint(tmp_path / "m.pt", obs_dim=4, act_dim=3, num_subpolicies=5, gate_hidden=(8,)))
    W, c = ckpt.actor["coef_map.weight"], ckpt.actor["coef_map.bias"]
    coefficients = checkpoint.to_policy(ckpt).coefficients
    actor = checkpoint.build_actor(ckpt)
    d_g, a_dim, n = coefficients.shape
    assert (d_g, a_dim, n) == (5, 3, 4)
    with torch.no_grad():
        theta = actor.coef_map(torch.eye(d_g)).view(d_g, a_dim, n).numpy()
    for k in range(d_g):
        for a in range(a_dim):
            for j in range(n):
                want = np.float32(W[a * n + j, k] + c[a * n + j])
                assert coefficients[k, a, j] == want == theta[k, a, j], (k, a, j)


def file_cases(tmp_path, good):
    data = good.read_bytes()
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.pt").write_text("hello")
    legacy = tmp_path / "legacy.pt"
    torch.save(raw(good), legacy, _use_new_zipfile_serialization=False)
    script = tmp_path / "script.pt"
    with warnings.catch_warnings():  # torch.jit is deprecated, but such files are still around
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(torch.nn.Linear(2, 2)).save(str(script))
    bomb = tmp_path / "bomb.pt"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("archive/data.pkl", b"\0" * (300 * 1024 * 1024))
    huge = tmp_path / "huge.pt"
    with open(huge, "wb") as f:  # sparse: costs no disk
        f.truncate(checkpoint.MAX_FILE_BYTES + 1)
    return {
        "empty.pt": "empty",
        "truncated.pt": "not a torch.save zip file",
        "text.pt": "not a torch.save zip file",
        "legacy.pt": "legacy",
        "script.pt": "TorchScript",
        "bomb.pt": "unpacks to",
        "huge.pt": "over the",
        "missing.pt": "no such file",
    }


def test_bad_files(tmp_path, good, capsys):
    for name, message in file_cases(tmp_path, good).items():
        with pytest.raises(BadCheckpoint, match=message):
            checkpoint.load(tmp_path / name)
        assert main(["evaluate", str(tmp_path / name)]) == 2, name
        assert len(capsys.readouterr().err.strip().splitlines()) == 1, name


def test_a_folder_is_not_a_checkpoint(tmp_path):
    with pytest.raises(BadCheckpoint, match="is a folder; expected a checkpoint file"):
        checkpoint.load(tmp_path)


def test_save_is_atomic(tmp_path, good, monkeypatch):
    """A failing write leaves the previous file intact and no temporary file behind."""
    before = good.read_bytes()
    ckpt = checkpoint.load(good)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        checkpoint.save(good, ckpt.actor, ckpt.arch, ckpt.task, ckpt.training, ckpt.evaluation)
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.pt"]


# -- the scan's own mutants: with the allow-list disabled, the weights-only unpicklers (hcexport's,
# and torch's where it runs) must still refuse every code-carrying payload, in one line, without
# advising weights_only=False.

def _payloads():
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "hostile"))
    import payloads

    return payloads


@pytest.mark.parametrize("name", ["reduce_protocol2", "reduce_protocol4", "memo_decoy", "short_binstring",
                                  "dup_names", "torch_internal"])
def test_with_the_scan_disabled_the_unpickler_still_refuses_in_one_line(tmp_path, good, monkeypatch, capfd, name):
    payloads = _payloads()
    canary = tmp_path / "CANARY"
    bad = payloads.with_pickle(good, tmp_path / "bad.pt", payloads.PICKLES[name](canary))
    monkeypatch.setattr(checkpoint, "_scan_pickle", lambda path, data: None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["evaluate", str(bad)]) == 2
    err = capfd.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "weights-only unpickler" in err
    assert "weights_only=False" not in err and "Traceback" not in err and not caught
    assert not canary.exists()


@pytest.mark.parametrize("name", ["memo_decoy", "short_binstring", "dup_names"])
def test_the_scan_models_the_stack_and_memo(tmp_path, name):
    """The three bypasses of the audit's D3 each feed STACK_GLOBAL names that a scanner which
    takes the last two strings it saw would read as collections.OrderedDict."""
    payloads = _payloads()
    data = payloads.PICKLES[name](tmp_path / "CANARY")
    with pytest.raises(BadCheckpoint, match=r"posix\.system"):
        checkpoint._scan_pickle(tmp_path / "x.pt", data)


def test_the_scan_accepts_what_torch_save_writes(good):
    """The same scan must pass every real checkpoint (both bundled ones and a fresh one)."""
    root = __import__("pathlib").Path(__file__).resolve().parent.parent / "examples"
    for path in (good, root / "cartpole_swingup_hc8.pt", root / "walker_walk_hc8.pt"):
        with zipfile.ZipFile(path) as z:
            checkpoint._scan_pickle(path, z.read("archive/data.pkl"))
        raw_bytes = path.read_bytes()
        with zipfile.ZipFile(path) as z:
            assert checkpoint._check_container(path, raw_bytes) == z.read("archive/data.pkl")
        assert checkpoint.load(path).sha256 == __import__("hashlib").sha256(raw_bytes).hexdigest()


def test_the_file_is_read_once(good, monkeypatch):
    """Scan, hash and load use the same bytes: the file is opened exactly once."""
    import builtins

    opened = []
    real_open = builtins.open

    def counting_open(file, *a, **k):
        if str(file) == str(good):
            opened.append(file)
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", counting_open)
    checkpoint.load(good)
    assert len(opened) == 1


CODE_CARRYING = ["reduce_protocol2", "reduce_protocol4", "memo_decoy", "short_binstring", "dup_names",
                 "computed_name", "protocol0_eval", "inst_opcode", "obj_opcode", "ext_opcode", "torch_internal"]


@pytest.mark.parametrize("name", CODE_CARRYING)
def test_the_scan_alone_refuses_every_code_carrying_payload(tmp_path, name):
    """Without torch: the static scan raises on its own (whatever its message says)."""
    payloads = _payloads()
    with pytest.raises(BadCheckpoint):
        checkpoint._scan_pickle(tmp_path / "x.pt", payloads.PICKLES[name](tmp_path / "CANARY"))


@pytest.mark.parametrize("name", CODE_CARRYING)
def test_a_code_carrying_pickle_never_reaches_an_unpickler(tmp_path, good, monkeypatch, name):
    """The scan is the first line: neither hcexport's unpickler nor torch.load is even called on a
    refused checkpoint."""
    payloads = _payloads()
    bad = payloads.with_pickle(good, tmp_path / "bad.pt", payloads.PICKLES[name](tmp_path / "CANARY"))
    calls = []
    monkeypatch.setattr(torch, "load", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(checkpoint, "_unpickle", lambda *a, **k: calls.append(a))
    with pytest.raises(BadCheckpoint):
        checkpoint.load(bad)
    assert calls == [] and not (tmp_path / "CANARY").exists()


def test_with_the_scan_disabled_torch_refuses_too(tmp_path, good, monkeypatch):
    """Where torch reads the bytes (snapshots, with_ranges, the torch backend), its own
    weights-only unpickler is a line of its own."""
    payloads = _payloads()
    bad = payloads.with_pickle(good, tmp_path / "bad.pt", payloads.PICKLES["reduce_protocol2"](tmp_path / "CANARY"))
    monkeypatch.setattr(checkpoint, "_scan_pickle", lambda path, data: None)
    with pytest.raises(BadCheckpoint, match="torch's weights-only unpickler"):
        checkpoint.read_plain(bad)
    assert not (tmp_path / "CANARY").exists()


def test_a_damaged_zip_is_always_one_line(good, monkeypatch):
    """Seeded fuzz: 1,500 checkpoints with 1 to 4 random bytes changed in the central directory,
    the end record, the first local header, or anywhere. Every one is refused (or, rarely, passes
    the zip checks) with a BadCheckpoint, never another exception. Of the exception classes that
    _check_container turns into "a corrupt zip file", this run meets four; OverflowError (1 in
    6,000 fuzzed files) is met by the corpus case checkpoint-file_zip64_offset_overflow."""
    import random

    met = set()
    real = torchzip._first_line
    monkeypatch.setattr(torchzip, "_first_line", lambda e, limit=200: (met.add(type(e).__name__), real(e, limit))[1])
    raw = good.read_bytes()
    first_cd = raw.find(b"PK\x01\x02")
    rng = random.Random(0)
    regions = [(first_cd, len(raw) - 22), (len(raw) - 22, len(raw)), (0, 200), (0, len(raw))]
    refused = 0
    for trial in range(1500):
        b = bytearray(raw)
        lo, hi = regions[trial % 4]
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(lo, hi)] = rng.randrange(256)
        try:
            checkpoint._check_container(good, bytes(b))
        except BadCheckpoint as e:
            assert "\n" not in str(e)
            refused += 1
    assert refused > 1000
    assert {"BadZipFile", "EOFError", "UnicodeDecodeError", "NotImplementedError"} <= met, met
