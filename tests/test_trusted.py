"""hcexport.trusted: an artifact's C and ONNX are never taken from its folder.

Each refusal test comes with a control that builds the tampered file the old way (straight
from the artifact folder) and shows the planted fault is live: the constructor runs, the NaN
guard is gone. So the refusal is what stands between the fault and the process.
"""

from __future__ import annotations

import ctypes
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from hcexport import trusted
from hcexport.commands.compile import compile_file
from hcexport.errors import BadArtifact, BadInput
from hcexport.formats import artifact
from hcexport.targets.c import build as cbuild

import faults
from factories import random_checkpoint


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("t")
    ckpt = random_checkpoint(d / "m.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=5)
    compile_file(ckpt, d / "art", target="c")
    return ckpt, d / "art"


@pytest.fixture
def art(built, tmp_path):
    shutil.copytree(built[1], tmp_path / "art")
    return tmp_path / "art"


def _constructor(art, canary):
    with open(art / "hc_policy.h", "a") as f:
        f.write('\n#include <stdlib.h>\n__attribute__((constructor)) static void hcx_pwn(void) '
                f'{{ system("touch {canary}"); }}\n')
    faults.rehash(art)


def test_a_constructor_in_the_header_would_run_if_loaded(art, tmp_path):
    """Control: the payload is live when the artifact's own header is built and loaded."""
    canary = tmp_path / "CANARY"
    _constructor(art, canary)
    so = cbuild.build_shared_library(art, "hc_policy", tmp_path / "build")
    ctypes.CDLL(str(so))
    assert canary.exists()


def test_a_constructor_in_the_header_is_refused_before_any_build(art, tmp_path):
    canary = tmp_path / "CANARY"
    _constructor(art, canary)
    with pytest.raises(BadArtifact, match=r"hc_policy\.h: differs from what hcexport"):
        trusted.open_artifact(art)
    assert not canary.exists()


def _remove_nan_guard(art):
    p = art / "hc_runtime.h"
    text = p.read_text()
    new = re.sub(r"(hc_any_nonfinite\(size_t n, const float \*HC_RESTRICT x\)\s*\{)", r"\1 (void)n; (void)x; return 0;",
                 text, count=1)
    assert new != text
    p.write_text(new)
    faults.rehash(art)


def test_a_removed_nan_guard_is_live_and_refused(art, tmp_path):
    _remove_nan_guard(art)
    # control: built the old way, a NaN observation gets a sub-policy and a NaN action
    c = cbuild.CPolicy.build(art, "hc_policy", 5, 1, 4, tmp_path / "build")
    action, k = c.act(np.full((1, 5), np.nan, np.float32))
    assert k[0] >= 0 and np.isnan(action).all()
    with pytest.raises(BadArtifact, match=r"hc_runtime\.h: differs"):
        trusted.open_artifact(art)


def test_an_include_of_a_system_file_is_refused_and_never_read(art):
    p = art / "hc_policy.h"
    p.write_text('#include "/etc/passwd"\n' + p.read_text())
    faults.rehash(art)
    with pytest.raises(BadArtifact) as e:
        trusted.open_artifact(art)
    assert "line 1, byte 0" in str(e.value) and "root:" not in str(e.value)


def test_nothing_is_reread_from_the_folder_after_the_check(art, tmp_path):
    """Once checked, the folder can change under hcexport: it runs the bytes it checked."""
    t = trusted.open_artifact(art)
    for name in ("hc_policy.h", "hc_runtime.h", "gate.onnx"):
        (art / name).write_bytes(b"garbage")
    obs = np.random.default_rng(0).standard_normal((64, 5)).astype(np.float32)
    ref_a, ref_k = trusted.make_backend("numpy", t, tmp_path).act(obs)
    for name in ("c", "onnx"):
        a, k = trusted.make_backend(name, t, tmp_path).act(obs)
        assert (k == ref_k).all() and np.abs(a - ref_a).max() < 1e-5


def test_the_c_is_built_in_a_private_folder(art, tmp_path):
    t = trusted.open_artifact(art)
    c_dir = trusted.write_c(t, tmp_path)
    assert (c_dir.stat().st_mode & 0o777) == 0o700
    assert sorted(p.name for p in c_dir.iterdir()) == ["hc_policy.h", "hc_policy_selftest.h", "hc_runtime.h"]


def test_another_version_gets_a_clear_message(art):
    m = json.loads((art / "manifest.json").read_text())
    m["hcexport_version"] = "0.0.9"
    (art / "manifest.json").write_text(json.dumps(m, indent=2))
    faults.rehash(art)
    with pytest.raises(BadInput, match=r"written by hcexport 0\.0\.9; this is hcexport .* recompile it"):
        trusted.open_artifact(art)
    # compile ARTIFACT reads its hash-checked arrays: the way to upgrade
    old = trusted.open_artifact(art, other_versions=True)
    assert old.c_name is None and old.files == {}
    assert artifact.policies_identical(old.policy, artifact.load(art).policy)


def test_the_selftest_runs_as_a_separate_process(art, tmp_path):
    t = trusted.open_artifact(art)
    r = trusted.run_selftest(t, tmp_path)
    assert r == {"header": "hc_policy_selftest.h", "compiler": "cc", "flags": list(trusted.SELFTEST_FLAGS),
                 "vectors": 32, "failed": 0, "first_failure": None}
    exe = next(tmp_path.glob("c-*/hc_policy_selftest"))
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["hcexport-selftest", "32", "0", "-1"]


def test_a_target_onnx_artifact_has_no_c_to_build(built, tmp_path):
    compile_file(built[0], tmp_path / "onnx_only", target="onnx")
    t = trusted.open_artifact(tmp_path / "onnx_only")
    assert t.c_name is None and sorted(t.files) == ["bias.npy", "coefficients.npy", "gate.onnx", "manifest.json"]
    with pytest.raises(BadInput, match="holds no C"):
        trusted.make_backend("c", t, tmp_path)
