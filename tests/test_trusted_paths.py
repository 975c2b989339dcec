"""Every path through hcexport.trusted, by its behaviour (issue 26: the mutation run's survivors in
trusted.py were the paths no test took).

* make_backend: each backend of a float and of an int8 artifact is the controller it names, shown
  by its outputs: torch, numpy, onnx and c agree with the numpy reference, c-int8 is numpy-int8
  bit for bit, the "c" of an int8 artifact is the float C of its float arrays bit for bit, and
  pil:BOARD is the host C (float) or c-int8 (int8) bit for bit on an emulated Cortex-M4F; each
  refusal names what was asked for and of what;
* write_c and run_selftest: only the checked headers are written, into a new private folder under
  a work folder made with its parents; the self-test of an int8 artifact is the float C's; a
  header with its shared bias changed fails it, naming the vector; a self-test program that
  prints the wrong thing, exits otherwise or hangs is an error, never a result;
* open_artifact and open_source: the int8 controller comes back with its range guard, a --tanh libm
  artifact with its tanh, the folder as its source; a bad c.name, c.tanh or c.packages, a file
  more or less than hcexport writes, and a changed file are refused, naming them, the C before the
  ONNX and the manifest last, and where the file first differs even when it is only longer;
* from_policy: the in-memory artifact of a policy, by name, tanh, target and int8 controller.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from hcexport import __version__, trusted
from hcexport.backends import QuantNumpyPolicy
from hcexport.commands.compile import calibrate_policy, compile_policy
from hcexport.errors import BadArtifact, BadInput, CompileError
from hcexport.formats import artifact, checkpoint
from hcexport.sensors import FeatureRanges
from hcexport.targets.c import generate as cgen
from hcexport.targets.c_fixed.build import QuantCPolicy

import faults
from conftest import REPO
from factories import random_checkpoint, random_observations

BOARD = "pil:mps2-an386"
TREE = REPO / "examples" / "cartpole_swingup_hc8_tree.pt"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """(checkpoint, float artifact, int8 artifact, --tanh libm artifact, onnx-target artifact)."""
    d = tmp_path_factory.mktemp("paths")
    ckpt = random_checkpoint(d / "m.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=11)
    n = 5
    policy = dataclasses.replace(checkpoint.to_policy(checkpoint.load(ckpt)), ranges=FeatureRanges(
        source="replay", count=10, min=[-2.0] * n, max=[2.0] * n, p0_1=[-1.5] * n, p99_9=[1.5] * n), range_guard=True)
    compile_policy(policy, d / "float")
    compile_policy(policy, d / "int8", quant=calibrate_policy(policy))
    compile_policy(policy, d / "libm", tanh="libm")
    compile_policy(policy, d / "onnx", target="onnx")
    return ckpt, d / "float", d / "int8", d / "libm", d / "onnx"


@pytest.fixture(scope="module")
def obs(made):
    policy = trusted.open_artifact(made[1]).policy
    x = random_observations(policy.obs_dim, 64, seed=3)
    lo, hi = policy.ranges.min, policy.ranges.max
    return np.clip(x, lo, hi).astype(np.float32)


def act(backend, x):
    try:
        a, k = backend.act(x)
        return np.asarray(a, np.float32), np.asarray(k)
    finally:
        getattr(backend, "close", lambda: None)()


def test_every_backend_of_a_float_artifact_is_the_controller_it_names(made, obs, tmp_path):
    ckpt_path, art = made[0], made[1]
    t = trusted.open_artifact(art)
    ref_a, ref_k = act(trusted.make_backend("numpy", t, tmp_path), obs)
    ckpt = checkpoint.load(ckpt_path)
    for name in ("torch", "onnx", "c"):
        a, k = act(trusted.make_backend(name, t, tmp_path / name, ckpt=ckpt), obs)
        assert np.array_equal(k, ref_k) and np.allclose(a, ref_a, atol=1e-5), name
    c_a, c_k = act(trusted.make_backend("c", t, tmp_path / "c2"), obs)
    pil_a, pil_k = act(trusted.make_backend(BOARD, t, tmp_path / "pil"), obs)
    assert np.array_equal(pil_k, c_k) and np.array_equal(pil_a.view(np.uint32), c_a.view(np.uint32))


def test_every_backend_of_an_int8_artifact_is_the_controller_it_names(made, obs, tmp_path):
    _, art_f, art_q = made[:3]
    t = trusted.open_artifact(art_q)
    assert t.quant is not None and t.source == art_q and t.c_name == "hc_policy"
    numpy_int8, c_int8 = trusted.make_backend("numpy-int8", t, tmp_path), trusted.make_backend("c-int8", t, tmp_path / "cq")
    # each is what it says: their bit identity is verify's claim, which two copies of one would make vacuous
    assert isinstance(numpy_int8, QuantNumpyPolicy) and isinstance(c_int8, QuantCPolicy)
    c_logits = np.asarray(c_int8.logits(obs), np.float32)
    q_a, q_k = act(numpy_int8, obs)
    c_a, c_k = act(c_int8, obs)
    assert np.array_equal(c_k, q_k) and np.array_equal(c_a.view(np.uint32), q_a.view(np.uint32))
    # its "c" is the float C of its float arrays: the float artifact's C, bit for bit
    f_a, f_k = act(trusted.make_backend("c", trusted.open_artifact(art_f), tmp_path / "cf"), obs)
    a, k = act(trusted.make_backend("c", t, tmp_path / "c"), obs)
    assert np.array_equal(k, f_k) and np.array_equal(a.view(np.uint32), f_a.view(np.uint32))
    assert not np.array_equal(a.view(np.uint32), c_a.view(np.uint32))  # and not the int8 one
    board = trusted.make_backend(BOARD, t, tmp_path / "pil")
    pil_logits = np.asarray(board.logits(obs), np.float32)  # in the int8 controller's logit units
    pil_a, pil_k = act(board, obs)
    assert np.array_equal(pil_k, c_k) and np.array_equal(pil_a.view(np.uint32), c_a.view(np.uint32))
    assert np.allclose(pil_logits, c_logits, rtol=1e-6, atol=0)  # int32 logits times the scale, on either side


def test_make_backend_refuses_naming_the_backend_and_the_artifact(made, tmp_path):
    art_f, art_q = made[1], made[2]
    t = trusted.open_artifact(art_f)
    with pytest.raises(BadInput, match=re.escape(f"{art_f}: an artifact holds no torch actor")):
        trusted.make_backend("torch", t, tmp_path)
    for name in ("numpy-int8", "c-int8"):
        with pytest.raises(BadInput, match=re.escape(f"backend {name!r} runs the int8 controller; {art_f} is float32")):
            trusted.make_backend(name, t, tmp_path)
    mem = trusted.from_policy(t.policy)
    with pytest.raises(BadInput, match="runs the int8 controller; the policy is float32"):
        trusted.make_backend("c-int8", mem, tmp_path)
    tree = trusted.open_source(TREE)
    with pytest.raises(BadInput, match="^the policy is tree-gated"):
        trusted.make_backend("torch", trusted.from_policy(tree.policy), tmp_path, ckpt=tree.ckpt)
    named = dataclasses.replace(trusted.from_policy(tree.policy), source=TREE)
    with pytest.raises(BadInput, match=re.escape(f"{TREE} is tree-gated")):
        trusted.make_backend("torch", named, tmp_path, ckpt=tree.ckpt)
    with pytest.raises(BadInput, match=re.escape("unknown backend 'nope'; expected one of torch, numpy, onnx, c, "
                                                 "c-int8, numpy-int8 or pil:BOARD")):
        trusted.make_backend("nope", trusted.open_artifact(art_q), tmp_path)


def test_write_c_writes_the_checked_headers_alone_into_a_new_private_folder(made, tmp_path):
    art_f, art_q, art_o = made[1], made[2], made[4]
    t = trusted.open_artifact(art_f)
    work = tmp_path / "a" / "b"  # made with its parents
    c_dir = trusted.write_c(t, work)
    assert c_dir.parent == work and c_dir.stat().st_mode & 0o777 == 0o700
    headers = {n: b for n, b in t.files.items() if n.endswith(".h")}
    assert {p.name: p.read_bytes() for p in c_dir.iterdir()} == headers
    assert trusted.write_c(t, work) != c_dir  # a new folder each time
    # the float C of an int8 artifact: what the float artifact's checked headers are
    q = trusted.write_c(trusted.open_artifact(art_q), tmp_path / "q", float_c=True)
    assert {p.name: p.read_bytes() for p in q.iterdir()} == {n: b for n, b in headers.items()
                                                               if n != "hc_runtime_q.h"}
    o = trusted.open_artifact(art_o)
    with pytest.raises(BadInput, match=re.escape(f"artifact {art_o} holds no C; compile it with --target c")):
        trusted.write_c(o, tmp_path)
    with pytest.raises(BadInput, match="artifact the policy holds no C"):
        trusted.write_c(dataclasses.replace(o, source=None), tmp_path)


def test_the_selftest_runs_and_fails_naming_the_vector(made, tmp_path):
    art_f, art_q = made[1], made[2]
    t = trusted.open_artifact(art_f)
    r = trusted.run_selftest(t, tmp_path / "a" / "b")
    assert r["header"] == "hc_policy_selftest.h" and r["vectors"] > 0 and r["failed"] == 0
    assert r["first_failure"] is None and r["compiler"].split()[0].endswith(("cc", "gcc", "clang"))
    assert trusted.run_selftest(t, tmp_path / "clang", compiler="clang")["compiler"].startswith("clang")
    built = []
    real = trusted.run_compiler

    def spy(cmd):
        built.append(sorted(p.name for p in Path(cmd[cmd.index("-I") + 1]).iterdir()))
        return real(cmd)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trusted, "run_compiler", spy)
        assert trusted.run_selftest(trusted.open_artifact(art_q), tmp_path / "q")["failed"] == 0
    # the int8 artifact's self-test is the float C's, generated from its checked float arrays
    assert "hc_runtime_q.h" not in built[0] and "hc_runtime.h" in built[0], built
    # the shared bias changed in NAME.h: the self-test fails (exit 1), naming a vector
    text = t.files["hc_policy.h"].decode()
    at = text.rindex("const float hc_policy_bias[")  # the hexadecimal definition C reads
    m = re.compile(r"-?0x[0-9a-f.]+p[+-]?\d+f").search(text, at)
    assert m, "no bias literal"
    bad = text[:m.start()] + "-1.5f" + text[m.end():]
    r = trusted.run_selftest(dataclasses.replace(t, files={**t.files, "hc_policy.h": bad.encode()}), tmp_path / "bad")
    assert r["failed"] > 0 and isinstance(r["first_failure"], int) and 0 <= r["first_failure"] < r["vectors"]


@pytest.mark.parametrize("main, says", [
    ('#include <stdio.h>\nint main(void) { printf("hcexport-selftest 32 0\\n"); return 0; }\n', "printed no result"),
    ('#include <stdio.h>\nint main(void) { printf("something 32 0 0\\n"); return 0; }\n', "printed no result"),
    ('#include <stdio.h>\nint main(void) { printf("hcexport-selftest 32 0 0\\n"); return 2; }\n', r"\(exit 2\)"),
    ("#include <unistd.h>\nint main(void) { sleep(4); return 0; }\n", "ran over 1 s"),  # ends, but late
])
def test_a_selftest_that_does_not_say_its_result_is_an_error(made, tmp_path, monkeypatch, main, says):
    t = trusted.open_artifact(made[1])
    real = cgen.render_template
    monkeypatch.setattr(cgen, "render_template",
                        lambda template, **kw: main if template == "selftest_main.c.j2" else real(template, **kw))
    monkeypatch.setattr(trusted, "SELFTEST_TIMEOUT_S", 1)
    with pytest.raises(CompileError, match=says):
        trusted.run_selftest(t, tmp_path)


def test_open_artifact_gives_back_what_it_checked(made, tmp_path):
    art_f, art_q, art_l, art_o = made[1], made[2], made[3], made[4]
    f = trusted.open_artifact(art_f)
    assert f.source == art_f and f.c_name == "hc_policy" and f.quant is None
    assert f.files == {n: (art_f / n).read_bytes() for n in json.loads((art_f / artifact.MANIFEST).read_text())["files"]} \
        | {artifact.MANIFEST: (art_f / artifact.MANIFEST).read_bytes()}
    q = trusted.open_artifact(art_q)
    assert q.quant is not None and q.policy.range_guard  # the float policy's range guard, applied by int8
    assert np.array_equal(q.quant.range_min, q.policy.ranges.min) and np.array_equal(q.quant.range_max, q.policy.ranges.max)
    assert b"<math.h>" in trusted.open_artifact(art_l).files["hc_policy.h"]  # its tanh read from c.tanh
    o = trusted.open_artifact(art_o)
    assert o.c_name is None and artifact.GATE in o.files


def test_open_source_opens_a_folder_as_an_artifact_and_a_file_as_a_checkpoint(made):
    ckpt, art = made[0], made[1]
    s = trusted.open_source(art)
    assert (s.path, s.kind, s.ckpt) == (art, "artifact", None) and s.art.source == art and s.policy is s.art.policy
    c = trusted.open_source(str(ckpt))
    assert (c.path, c.kind, c.art) == (ckpt, "checkpoint", None) and c.ckpt is not None
    assert c.policy.obs_dim == 5


def other_version(art: Path, tmp_path: Path) -> Path:
    out = tmp_path / "old"
    shutil.copytree(art, out)
    m = json.loads((out / artifact.MANIFEST).read_text())
    m["hcexport_version"] = "0.0.1"
    (out / artifact.MANIFEST).write_text(json.dumps(m, indent=2))
    return out


def test_another_versions_artifact_is_read_for_its_arrays_only_when_asked(made, tmp_path):
    old = other_version(made[1], tmp_path)
    with pytest.raises(BadInput, match=f"was written by hcexport 0.0.1; this is hcexport {re.escape(__version__)}"):
        trusted.open_source(old)
    s = trusted.open_source(old, other_versions=True)
    assert s.kind == "artifact" and s.art.files == {} and s.art.c_name is None and s.art.source == old
    assert trusted.open_artifact(old, other_versions=True).source == old


def tampered(art: Path, tmp_path: Path, edit) -> Path:
    out = tmp_path / "t"
    shutil.copytree(art, out)
    m = json.loads((out / artifact.MANIFEST).read_text())
    edit(out, m)
    (out / artifact.MANIFEST).write_text(json.dumps(m, indent=2))
    faults.rehash(out)
    return out


def _set(path: str, value):
    def edit(_, m):
        m["c"][path] = value
    return edit


@pytest.mark.parametrize("edit, says", [
    (_set("name", "bad name!"), r"manifest.json: 'c.name' is 'bad name!', which hcexport never writes"),
    (_set("name", "x" * 39 + "!" + "y" * 20), r"'c.name' is '" + "x" * 39 + "!', which"),
    (_set("tanh", "fast"), r"manifest.json: 'c.tanh' is 'fast'; expected one of \['builtin', 'libm'\]"),
    (_set("tanh", "x" * 30), r"'c.tanh' is '" + "x" * 20 + "';"),
    (_set("packages", "yes"), r"manifest.json: 'c.packages' is 'yes'; expected true or false"),
    (_set("packages", False), r"holds files \[.*\]; hcexport writes \[.*\] for it \(missing \[\], unexpected "
                              r"\['CMakeLists.txt', 'library.json', 'library.properties', 'module.yml'\]\)"),
])
def test_a_bad_c_entry_is_refused_naming_it(made, tmp_path, edit, says):
    art = tampered(made[1], tmp_path, edit)
    with pytest.raises(BadArtifact, match=says) as e:
        trusted.open_artifact(art)
    assert str(art) in str(e.value)


def test_a_file_less_than_hcexport_writes_is_named(made, tmp_path):
    def drop(out, m):
        del m["files"]["library.json"]
        (out / "library.json").unlink()
    with pytest.raises(BadArtifact, match=r"\(missing \['library.json'\], unexpected \[\]\)"):
        trusted.open_artifact(tampered(made[1], tmp_path, drop))


def test_the_c_is_named_before_the_onnx_and_where_it_first_differs(made, tmp_path):
    art = made[1]
    size = (art / "hc_policy.h").stat().st_size

    def both(out, _):
        with open(out / "hc_policy.h", "ab") as f:
            f.write(b"\n")  # only longer: it first differs where the original ends
        with open(out / "library.json", "ab") as f:
            f.write(b"\n")
    with pytest.raises(BadArtifact, match=rf"hc_policy.h: differs .* \(first at line \d+, byte {size}\)"):
        trusted.open_artifact(tampered(art, tmp_path, both))


def test_from_policy_is_the_artifact_in_memory(made, tmp_path):
    t = trusted.open_artifact(made[1])
    q = trusted.open_artifact(made[2])
    p = t.policy
    mem = trusted.from_policy(p)
    assert mem.policy is p and mem.source is None and mem.quant is None and mem.c_name == "hc_policy"
    assert {n: b for n, b in mem.files.items() if n != artifact.MANIFEST} == \
        {n: b for n, b in t.files.items() if n != artifact.MANIFEST}
    named = trusted.from_policy(p, name="my_ctl")
    assert named.c_name == "my_ctl" and "my_ctl.h" in named.files
    assert b"<math.h>" in trusted.from_policy(p, tanh="libm").files["hc_policy.h"]
    assert b"<math.h>" not in mem.files["hc_policy.h"]
    assert trusted.from_policy(p, target="onnx").c_name is None
    mq = trusted.from_policy(q.policy, quant=q.quant)
    assert mq.quant is not None and np.array_equal(mq.quant.range_min, q.policy.ranges.min)
    assert mq.files["hc_policy.h"] == q.files["hc_policy.h"]


def test_an_int8_artifact_without_its_c_is_refused(made, tmp_path):
    def drop_c(out, m):
        del m["c"]
    art = tampered(made[2], tmp_path, drop_c)
    with pytest.raises(BadArtifact, match=re.escape(f"{art / artifact.MANIFEST}: an int8 artifact must name its C ('c')")):
        trusted.open_artifact(art)
