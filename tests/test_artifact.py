"""The frozen artifact: bit-exact round trips, and refusal of every kind of tampering."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import onnx
import pytest
from test_onnx_export import numpy_policy

from hcexport.errors import BadArtifact, BadInput
from hcexport.formats import artifact, checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.formats.fsutil import sha256_file
from hcexport.formats.onnx_gate import gate_model

from factories import random_checkpoint

FLT_MAX = np.finfo(np.float32).max


def build(tmp_path: Path, policy=None, extra: dict[str, bytes] | None = None, c=None) -> Path:
    """Write an artifact the way compile does: arrays, then other (C) files, then the manifest."""
    d = tmp_path / "art"
    d.mkdir()
    policy = policy or numpy_policy()
    files = {**artifact.array_files(policy), **(extra or {})}
    files[artifact.MANIFEST] = artifact.manifest_bytes(policy, files, c=c)
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


def rehash(d: Path, **changes) -> None:
    """Recompute every listed hash (as a careful attacker would) and apply manifest ``changes``."""
    m = json.loads((d / "manifest.json").read_text())
    m["files"] = {name: sha256_file(d / name) for name in m["files"]}
    m.update(changes)
    (d / "manifest.json").write_text(json.dumps(m))


def npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=True)
    return buf.getvalue()


def test_round_trip_to_policy(tmp_path):
    ckpt = random_checkpoint(tmp_path / "c.pt", obs_dim=5, act_dim=1, num_subpolicies=8,
                             gate_hidden=(64, 64), seed=1)
    p = to_policy(checkpoint.load(ckpt))
    d = build(tmp_path, p, {"hc_policy.h": b"/* c */\n"}, c={"name": "hc_policy", "header": "hc_policy.h"})
    loaded = artifact.load(d)
    assert artifact.policies_identical(p, loaded.policy)
    m = loaded.manifest
    assert m["format"] == artifact.FORMAT and m["source_sha256"] == sha256_file(ckpt) == p.source_sha256
    assert set(m["files"]) == {"gate.onnx", "coefficients.npy", "bias.npy", "hc_policy.h"}
    assert m["c"] == {"name": "hc_policy", "header": "hc_policy.h"}
    assert m["gate"]["hidden"] == [64, 64] and m["onnx_opset"] == 17
    assert m["stats"] == {"macs_per_step": p.macs_per_step, "weight_bytes": p.weight_bytes,
                          "scratch_bytes": p.scratch_bytes, "gate_parameters": p.gate_parameter_count}
    assert m["action_formula"] == "low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 * (high - low)"
    assert np.load(d / "coefficients.npy").dtype == np.float32


def test_planted_values_round_trip_bit_for_bit(tmp_path):
    p = numpy_policy(obs_dim=5, act_dim=2, num_subpolicies=3)
    c = np.array(p.coefficients)
    c[0, 0, :4] = [np.float32(1e-45), -0.0, FLT_MAX, -FLT_MAX]
    b = np.array([-0.0, np.float32(1e-45)])
    task = dataclasses.replace(p.task, action_low=np.array([-0.0, np.float32(0.1)]),
                               action_high=np.array([FLT_MAX, np.float32(1 / 3)]))
    p = dataclasses.replace(p, task=task, coefficients=c, bias=b)
    loaded = artifact.load(build(tmp_path, p)).policy
    assert artifact.policies_identical(p, loaded)
    assert np.array_equal(loaded.coefficients.view(np.uint32), c.astype(np.float32).view(np.uint32))
    assert np.signbit(loaded.bias[0]) and np.signbit(loaded.action_low[0])
    # ... and policies_identical does see a -0.0 / 0.0 difference.
    assert not artifact.policies_identical(p, dataclasses.replace(p, bias=np.array([0.0, 1e-45])))


@pytest.mark.parametrize("name", ["coefficients.npy", "bias.npy", "gate.onnx", "x.h"])
def test_tampered_file_is_named(tmp_path, name):
    d = build(tmp_path, extra={"x.h": b"#define X 1\n"})
    data = bytearray((d / name).read_bytes())
    data[-1] ^= 1
    (d / name).write_bytes(bytes(data))
    with pytest.raises(BadArtifact, match=rf"{name}: sha256 is [0-9a-f]{{16}}\.\.\. but manifest"):
        artifact.load(d)


def test_unlisted_missing_and_symlinked_files(tmp_path):
    d = build(tmp_path)
    (d / "extra.c").write_text("int x;\n")
    with pytest.raises(BadArtifact, match="extra.c: is not listed"):
        artifact.load(d)
    (d / "extra.c").unlink()
    (d / "bias.npy").rename(tmp_path / "bias.npy")
    with pytest.raises(BadArtifact, match="bias.npy: missing"):
        artifact.load(d)
    os.symlink(tmp_path / "bias.npy", d / "bias.npy")  # same bytes, same hash: still refused
    with pytest.raises(BadArtifact, match="bias.npy: is a symlink"):
        artifact.load(d)


@pytest.mark.parametrize("bad_name", ["../x.h", "sub/x.h", "..", "manifest.json", ""])
def test_file_names_must_be_plain(tmp_path, bad_name):
    d = build(tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["files"][bad_name] = "0" * 64
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BadArtifact, match="is not a plain file name"):
        artifact.load(d)


@pytest.mark.parametrize("fmt", ["hcexport-artifact/2", "foo", None])
def test_other_formats_refused(tmp_path, fmt):
    d = build(tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    if fmt is None:
        del m["format"]
    else:
        m["format"] = fmt
    (d / "manifest.json").write_text(json.dumps(m))
    # Not an hcexport manifest at all: bad input (exit 2), not a broken artifact.
    with pytest.raises(BadInput, match="manifest.json: .*expected format 'hcexport-artifact/1'"
                       if fmt is None else f"format is '{fmt}'; .* reads 'hcexport-artifact/1'"):
        artifact.load(d)


def test_bad_folder_and_manifest(tmp_path):
    with pytest.raises(BadInput, match="does not exist"):
        artifact.load(tmp_path / "nope")
    (tmp_path / "f").write_text("")
    with pytest.raises(BadInput, match="is not a folder"):
        artifact.load(tmp_path / "f")
    d = build(tmp_path)
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(BadInput, match="manifest.json: is not valid JSON"):
        artifact.load(d)
    (d / "manifest.json").write_text("[1]")
    with pytest.raises(BadInput, match="manifest.json: holds a JSON list; expected an hcexport manifest"):
        artifact.load(d)
    (d / "manifest.json").unlink()
    with pytest.raises(BadInput, match="is not an hcexport artifact .no manifest.json."):
        artifact.load(d)


@pytest.mark.parametrize("changes,match", [
    ({"obs_dim": 6}, "manifest.json says obs_dim 6"),
    ({"act_dim": 3}, "action_names has 2 entries, expected 3"),
    ({"action_low": [0.1, -1.0]}, "0.1, which is not a float32 value"),
    ({"feature_names": ["a"]}, "feature_names has 1 entries, expected 5"),
    ({"source_sha256": "cd" * 32}, "gate.onnx: metadata source_sha256"),
    ({"stats": {"macs_per_step": 1}}, "'stats' is"),
    ({"onnx_opset": 13}, "imports opsets"),
    ({"gate": {"hidden": [99], "activation": "relu", "tie_rule": "x"}}, "'gate' is"),
    ({"extra_key": 1}, r"unknown keys \['extra_key'\]"),
])
def test_inconsistent_manifest_refused(tmp_path, changes, match):
    d = build(tmp_path)
    rehash(d, **changes)
    with pytest.raises(BadArtifact, match=match):
        artifact.load(d)


def test_missing_keys_listed(tmp_path):
    d = build(tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    del m["env"], m["stats"]
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BadArtifact, match=r"missing keys \['env', 'stats'\]"):
        artifact.load(d)


def test_external_data_onnx_refused(tmp_path):
    p = numpy_policy()
    ext = tmp_path / "ext"
    ext.mkdir()
    onnx.save_model(gate_model(p), ext / "gate.onnx", save_as_external_data=True,
                    all_tensors_to_one_file=True, location="gate.onnx.data", size_threshold=0)
    d = build(tmp_path, p)
    for name in ("gate.onnx", "gate.onnx.data"):
        (d / name).write_bytes((ext / name).read_bytes())
    m = json.loads((d / "manifest.json").read_text())
    m["files"]["gate.onnx.data"] = ""
    (d / "manifest.json").write_text(json.dumps(m))
    rehash(d)
    with pytest.raises(BadArtifact, match="gate.onnx: tensor 'gate.0.weight' uses external data"):
        artifact.load(d)


def test_other_onnx_refused(tmp_path):
    d = build(tmp_path)
    (d / "gate.onnx").write_bytes(b"\xff\xff not a protobuf")
    rehash(d)
    with pytest.raises(BadArtifact, match="gate.onnx: is not an ONNX model"):
        artifact.load(d)
    m = gate_model(numpy_policy())
    m.graph.node[-1].attribute[2].i = 1  # select_last_index=1: ties would go the other way
    (d / "gate.onnx").write_bytes(m.SerializeToString())
    rehash(d)
    with pytest.raises(BadArtifact, match="gate.onnx: ArgMax attributes"):
        artifact.load(d)


@pytest.mark.parametrize("name,data,match", [
    ("coefficients.npy", npy(np.array([{"a": 1}], dtype=object)), "is not a plain .npy array"),
    ("coefficients.npy", npy(np.zeros((8, 2, 5), np.float64)), "dtype is float64"),
    ("bias.npy", npy(np.zeros(2, ">f4")), "dtype is >f4"),
    ("bias.npy", npy(np.zeros(3, np.float32)), r"shape is \(3,\); manifest.json says \(2,\)"),
    ("bias.npy", npy(np.array([np.nan, 0], np.float32)), "non-finite"),
    ("bias.npy", b"\x93NUMPY\x01\x00", "is not a plain .npy array"),
])
def test_bad_arrays_refused(tmp_path, name, data, match):
    d = build(tmp_path)
    (d / name).write_bytes(data)
    rehash(d)
    with pytest.raises(BadArtifact, match=match):
        artifact.load(d)


def test_the_manifest_hashes_everything_and_is_deterministic(tmp_path):
    p = numpy_policy()
    d = build(tmp_path, p, {"hc_runtime.h": b"r", "hc_policy.c": b"c"})
    m = json.loads((d / "manifest.json").read_text())
    assert m["files"] == {n: hashlib.sha256((d / n).read_bytes()).hexdigest()
                          for n in ("bias.npy", "coefficients.npy", "gate.onnx", "hc_policy.c", "hc_runtime.h")}
    first = {n: (d / n).read_bytes() for n in m["files"]}
    again = artifact.array_files(p)
    assert all(again[n] == first[n] for n in ("gate.onnx", "coefficients.npy", "bias.npy"))
    with pytest.raises(BadArtifact, match="'sub/x' is not a plain file name"):
        artifact.manifest_bytes(p, {**again, "sub/x": b""})
