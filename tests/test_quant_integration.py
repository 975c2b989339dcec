"""compile --precision int8 end to end: the artifact (quant.json and the fixed-point NAME.h), its
byte-for-byte regeneration, the numpy-int8 and c-int8 backends, and verify on them."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import html
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hcexport import trusted
from hcexport.cli import main
from hcexport.errors import BadArtifact
from hcexport.formats import artifact
from hcexport.targets.render import render_files

from conftest import REPO

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"


@pytest.fixture(scope="module")
def int8_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("int8") / "art"
    assert main(["compile", str(MODEL), "--target", "c", "--precision", "int8", "-o", str(out)]) == 0
    return out


def _rehash(d: Path) -> None:
    """Make the manifest list the files' present hashes (a consistent forgery)."""
    m = json.loads((d / artifact.MANIFEST).read_text())
    m["files"] = {n: hashlib.sha256((d / n).read_bytes()).hexdigest() for n in m["files"]}
    (d / artifact.MANIFEST).write_text(json.dumps(m, indent=2) + "\n")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_compile_int8_writes_an_artifact_that_regenerates(int8_dir, capsys):
    t = trusted.open_artifact(int8_dir)  # every file regenerated and compared byte for byte
    assert t.quant is not None and t.c_name == "hc_policy"
    assert sorted(t.files) == ["CMakeLists.txt", "bias.npy", "coefficients.npy", "gate.onnx", "hc_policy.h",
                               "hc_policy_selftest.h", "hc_runtime_q.h", "library.json", "library.properties",
                               "manifest.json", "module.yml", "quant.json"]
    m = json.loads(t.files[artifact.MANIFEST])
    assert m["precision"] == "int8" and m["quant"]["calibration"]["episode_seeds"] == [1000, 1001, 1002, 1003, 1004]
    header = t.files["hc_policy.h"].decode()
    assert '#define HC_POLICY_PRECISION "int8"' in header
    assert "agreement_visited: " in header and "measured_by: hcexport compile cartpole_swingup_hc8.pt" in header
    visited = m["quant"]["calibration"]["agreement_visited"]
    assert float(visited.split("%")[0]) >= 99.5, visited
    # the witnesses of hcexport prove: one per reachable sub-policy, each kept by the int8 gate
    assert m["quant"]["calibration"]["agreement_witnesses"].startswith("100.00% same k as float of 7 ")
    for name in ("visited", "random", "boundary", "witnesses"):
        rec = m["quant"]["calibration"][f"agreement_{name}"]
        flips, explained = (int(x) for x in
                            (rec.split("flips ")[1].split(",")[0], rec.split("explained by the bound ")[1].split(";")[0]))
        assert flips == explained, rec


def test_the_readme_program_builds_and_runs_unchanged_against_the_int8_header(int8_dir, tmp_path):
    """The README's program and build line (as tests/test_readme.py extracts them), written against
    the float header, against `compile --precision int8`'s folder: it builds with every warning an
    error, its start-up CRC and self-test (the integer bits) pass, and it drives the int8 step."""
    import re
    import subprocess

    from conftest import WARNINGS

    text = (REPO / "README.md").read_text(encoding="utf-8")
    program = [b for b in re.findall(r"```c\n(.*?)```", text, flags=re.DOTALL) if "int main" in b]
    build = [b.strip() for b in re.findall(r"```sh\n(.*?)```", text, flags=re.DOTALL) if "main.c" in b]
    assert len(program) == 1 and len(build) == 1
    shutil.copytree(int8_dir, tmp_path / "out" / "cartpole")
    (tmp_path / "main.c").write_text(program[0])
    strict = build[0].replace("cc ", f"cc {' '.join(WARNINGS)} ", 1)
    r = subprocess.run(["sh", "-c", strict], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (strict, r.stdout, r.stderr)
    assert re.fullmatch(r"sub-policy [0-7], action\[0\] = -?\d+\.\d+\n", r.stdout), r.stdout
    header = (tmp_path / "out" / "cartpole" / "hc_policy.h").read_text()
    assert '#define HC_POLICY_PRECISION "int8"' in header and "#define HC_POLICY_CONTROL_PERIOD_S 0.01f" in header
    assert '#define HC_POLICY_TASK "cartpole_swingup"' in header and "#define HC_POLICY_FEATURE_CART_POSITION 0" in header


def test_c_int8_and_numpy_int8_are_bit_identical(int8_dir, tmp_path):
    t = trusted.open_artifact(int8_dir)
    c = trusted.make_backend("c-int8", t, tmp_path)
    n = trusted.make_backend("numpy-int8", t, tmp_path)
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((5000, 5)) * 4).astype(np.float32)
    x[0, 1], x[1, 3], x[2, 0] = np.nan, np.inf, 1e30
    for (a1, k1), (a2, k2) in [(c.act(x), n.act(x))] + [(c.act_subpolicy(j, x), n.act_subpolicy(j, x))
                                                      for j in (-1, 0, 3, 7, 8)]:
        assert np.array_equal(k1, k2) and np.array_equal(a1.view(np.uint32), a2.view(np.uint32))
    assert all(np.array_equal(p, q) for p, q in zip(c.logits_q(x), n.logits_q(x)))
    assert c.act(x)[1][0] == -1 and c.act_subpolicy(8, x[3:4])[1][0] == -4


def test_int8_backends_refuse_a_float_artifact(tmp_path, capsys):
    out = tmp_path / "f32"
    assert main(["compile", str(MODEL), "-o", str(out)]) == 0
    with pytest.raises(Exception, match="is float32: compile it with --precision int8"):
        trusted.make_backend("c-int8", trusted.open_artifact(out), tmp_path)


def test_a_changed_quant_file_is_refused(int8_dir, tmp_path):
    d = _copy(int8_dir, tmp_path / "a")
    q = json.loads((d / artifact.QUANT).read_text())
    q["layers"][0]["weight"][0][0] = q["layers"][0]["weight"][0][0] + (1 if q["layers"][0]["weight"][0][0] < 127 else -1)
    (d / artifact.QUANT).write_text(json.dumps(q, separators=(",", ":")) + "\n")
    _rehash(d)
    with pytest.raises(BadArtifact, match="differs from what hcexport"):
        trusted.open_artifact(d)  # the header generated from it is not the one shipped
    assert main(["verify", "--env", "cartpole_swingup", "--artifact", str(d), "--episodes", "1",
                 "--max-steps", "5", "--backends", "torch,c-int8,numpy-int8", "--quiet"]) == 1


@pytest.mark.parametrize("change, message", [
    (lambda q: q["layers"][0]["weight"][0].__setitem__(0, 300), "outside int8"),
    (lambda q: q["layers"][1].__setitem__("bias", q["layers"][1]["bias"][:-1]), "bias has shape"),
    (lambda q: q.__setitem__("tanh", [0] * 513), "rise by 0..512|tanh table"),
    (lambda q: q.__setitem__("pre_frac", 3), "fraction bits"),
    (lambda q: q["action_mid"].__setitem__(0, 0.1), "not a float32"),
    (lambda q: q.__setitem__("extra", 1), "exactly"),
])
def test_bad_quant_values_are_refused(int8_dir, tmp_path, change, message):
    d = _copy(int8_dir, tmp_path / "a")
    q = json.loads((d / artifact.QUANT).read_text())
    change(q)
    (d / artifact.QUANT).write_text(json.dumps(q) + "\n")
    _rehash(d)
    with pytest.raises(BadArtifact, match=message):
        artifact.load(d)


def test_bad_precision_in_the_manifest_is_refused(int8_dir, tmp_path):
    d = _copy(int8_dir, tmp_path / "a")
    m = json.loads((d / artifact.MANIFEST).read_text())
    m["precision"] = "int4"
    (d / artifact.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(BadArtifact, match="'precision' is 'int4'"):
        artifact.load(d)
    m["precision"] = "float32"
    (d / artifact.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(BadArtifact, match="holds no 'quant'"):
        artifact.load(d)


@pytest.mark.parametrize("precision", ["int16", "int4", "float16"])
def test_other_precisions_are_refused_in_one_line(tmp_path, capsys, precision):
    assert main(["compile", str(MODEL), "--precision", precision, "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not offered; expected one of float32, int8" in err[0]
    assert not (tmp_path / "o").exists()


def test_int8_without_ranges_is_refused(tmp_path, capsys):
    from factories import random_checkpoint
    assert main(["compile", str(random_checkpoint(tmp_path / "m.pt")), "--precision", "int8",
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs the training ranges" in err[0]


def test_render_files_is_the_one_definition(int8_dir):
    t = trusted.open_artifact(int8_dir)
    assert render_files(t.policy, "c", "hc_policy", quant=t.quant) == t.files


VERIFY = ["verify", "--env", "cartpole_swingup", "--episodes", "1", "--max-steps", "200",
          "--backends", "torch,c-int8,numpy-int8", "--quiet"]


def test_verify_int8_passes_with_identical_bits(int8_dir, tmp_path):
    out = tmp_path / "v.json"
    assert main([*VERIFY, "--artifact", str(int8_dir), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["passed"] and r["artifact_check"]["precision"] == "int8"
    # the recalibration that gave the artifact's integer tensors again (a difference exits 1)
    from hcexport.commands.compile import CALIBRATION_SEEDS

    assert r["artifact_check"]["recalibration"]["episode_seeds"] == list(CALIBRATION_SEEDS)
    bi = r["backends"]["c-int8"]["bit_identity"]
    assert bi["passed"] and bi["identical"] == bi["steps"] > 0
    assert set(bi["by_phase"]) == {"open_loop", "closed_loop", "probes", "forced"}
    assert bi["by_phase"]["open_loop"] == {"identical": 200, "steps": 200}
    for name in ("c-int8", "numpy-int8"):
        b = r["backends"][name]
        assert b["flips_unexplained"] == 0 and b["quant"]["bound_violations"] == 0
        assert b["probe"]["flips_unexplained"] == 0 and b["forced"]["action_mismatches"] == 0


def test_verify_int8_catches_a_consistent_forgery_by_calibrating_again(int8_dir, tmp_path, capsys):
    """Weights changed, quant.json, NAME.h and the manifest all regenerated from them: only
    calibrating again from the checkpoint can tell."""
    t = trusted.open_artifact(int8_dir)
    layer = t.quant.layers[1]
    w = layer.weight.copy()
    w[0, 0] = w[0, 0] + (1 if w[0, 0] < 127 else -1)
    forged = dataclasses.replace(t.quant, layers=(t.quant.layers[0], dataclasses.replace(layer, weight=w),
                                                  *t.quant.layers[2:]))
    d = tmp_path / "forged"
    d.mkdir()
    for name, data in render_files(t.policy, "c", "hc_policy", quant=forged).items():
        (d / name).write_bytes(data)
    trusted.open_artifact(d)  # regenerates: consistent
    capsys.readouterr()
    assert main([*VERIFY, "--artifact", str(d)]) == 1
    err = capsys.readouterr()
    assert "gate layer 1 weight differs (first at [0, 0]" in err.out + err.err


def test_verify_int8_fails_when_numpy_int8_and_the_c_disagree(int8_dir, monkeypatch, capsys):
    from hcexport.backends import QuantNumpyPolicy
    from hcexport.quant import scheme

    def planted(self, obs):  # one weight of layer 0 off by one, in the numpy-int8 backend only (not in
        qp = self.qp         # the self-test's expected bits, which trusted regenerates first)
        layer = qp.layers[0]
        w = layer.weight.copy()
        w[3, 1] = w[3, 1] + (1 if w[3, 1] < 127 else -1)
        return scheme.act(dataclasses.replace(qp, layers=(dataclasses.replace(layer, weight=w), *qp.layers[1:])), obs)

    monkeypatch.setattr(QuantNumpyPolicy, "act", planted)
    assert main([*VERIFY, "--artifact", str(int8_dir)]) == 1
    out = capsys.readouterr()
    assert "c-int8 is not bit-identical to numpy-int8" in out.out + out.err


def _firmware_run(art: Path, board: str, out: Path, capsys) -> dict:
    capsys.readouterr()
    assert main(["firmware", str(art), "--board", board, "-o", str(out), "--run", "--json", str(out) + ".json"]) == 0
    captured = capsys.readouterr()
    assert "warning" not in (captured.out + captured.err).lower(), captured.out + captured.err
    return json.loads(Path(str(out) + ".json").read_text())


@pytest.mark.parametrize("board", ["microbit", "mps2-an386"])
def test_firmware_runs_an_int8_artifact(int8_dir, tmp_path, capsys, board):
    r = _firmware_run(int8_dir, board, tmp_path / "fw", capsys)
    assert r["pass"] and r["precision"] == "int8" and r["crc32"]["match"]
    assert r["selftest"] == {"failed": 0, "vectors": 32, "first_failure": None}  # the int8 self-test's vectors
    assert (tmp_path / "fw" / "hc_runtime_q.h").read_bytes() == (int8_dir / "hc_runtime_q.h").read_bytes()
    assert (tmp_path / "fw" / "hc_policy_selftest.h").read_bytes() == (int8_dir / "hc_policy_selftest.h").read_bytes()
    assert 0 < r["stack_bytes"] < 4096
    q, f = r["steps"]["act_q"], r["steps"]["in_range"]
    assert q["n"] == f["n"] == 1000 and 0 < q["median"] < f["median"] and r["flash"]["controller"] > 0
    device = (tmp_path / "fw" / "hc_policy_device.h").read_text()
    assert f"#define HC_POLICY_DEVICE_STEP_Q_INSNS_MEDIAN {q['median']}\n" in device
    assert "HC_POLICY_DEVICE_STEP_INSNS_MEDIAN" in device and "#define HC_POLICY_DEVICE_SELFTEST_FAILED 0\n" in device
    readme = (tmp_path / "fw" / "README.md").read_text()
    assert "| self-test | 0 of 32 vectors failed: pass |" in readme and "act_q" in readme
    assert "(the `--precision int8` header's: the integer bits of every vector)" in readme
    if board == "microbit":  # the int8 step on the M0: steady, and under a tenth of the float32 step
        assert q["max"] - q["min"] <= 0.02 * q["median"], q
        f32 = tmp_path / "f32"
        assert main(["compile", str(MODEL), "-o", str(f32)]) == 0
        r32 = _firmware_run(f32, board, tmp_path / "fw32", capsys)
        assert r32["pass"] and "precision" not in r32
        assert q["median"] < 0.1 * r32["steps"]["in_range"]["median"], (q, r32["steps"]["in_range"])


def test_header_states_the_return_it_keeps_and_verify_shows_the_float_c_beside_it(int8_dir, tmp_path):
    """The header's closed-loop figure is measured (its per-seed int8 returns are the ones the
    fixed-point C gets when verify lets it drive), and verify runs the float C of the artifact's
    checked arrays beside the int8 one, with its self-test."""
    t = trusted.open_artifact(int8_dir)
    cal = json.loads(t.files[artifact.MANIFEST])["quant"]["calibration"]
    header = t.files["hc_policy.h"].decode()
    assert f"return_kept: {cal['return_kept']}" in header and f"return_per_seed: {cal['return_per_seed']}" in header
    assert "task seeds 0-9" in cal["return_kept"]
    assert float(cal["return_kept"].split("%")[0]) >= 99.0, cal["return_kept"]  # issue 12: cartpole keeps 99 %
    pairs = [p.split("/") for p in cal["return_per_seed"].split()[1:]]
    assert len(pairs) == 10
    out = tmp_path / "v.json"
    assert main(["verify", "--env", "cartpole_swingup", "--episodes", "2", "--artifact", str(int8_dir),
                 "--backends", "torch,c,c-int8,numpy-int8", "--quiet", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert [f"{v:.2f}" for v in r["backends"]["c-int8"]["returns"]] == [q for q, _ in pairs[:2]]
    assert all(abs(float(f) - v) <= 1 for (_, f), v in zip(pairs, r["reference_returns"]))
    c, c8 = r["backends"]["c"], r["backends"]["c-int8"]
    assert r["passed"] and c["passed"] and c8["bit_identity"]["passed"]
    assert r["selftest"]["vectors"] > 0 and r["selftest"]["failed"] == 0
    # the float C acts like float torch (float32 rounding), the fixed-point C within its bounds
    assert c["max_abs_action_diff"] <= 1e-5 < c8["max_abs_action_diff"]


# -- explain: the deployed int8 controller beside the float one ------------------------------

def _int8_explanation_faults(out: Path, t) -> list[str]:
    """What is wrong with an explanation of the int8 artifact ``t`` in ``out``: its episodes
    were not driven by the integer controller (every step's k and action bits must be numpy-int8's
    on the recorded observation), its usage does not recount from them, or its integer table is
    not the artifact's integers or misstates the real value each stands for."""
    from hcexport.backends import QuantNumpyPolicy
    qp, p = t.quant, t.policy
    faults = []
    use = json.loads((out / "usage.json").read_text())
    q = use["quant"]
    ep = np.load(out / "episodes.npz")
    ref = QuantNumpyPolicy(qp)
    ks = []
    for e in range(len(use["returns"])):
        obs, k, act = ep[f"obs_{e}"], ep[f"k_{e}"], ep[f"actions_{e}"]
        a_ref, k_ref = ref.act(obs)
        if not np.array_equal(k, k_ref):
            faults.append(f"episode {e}: k differs from numpy-int8 at {int(np.flatnonzero(k != k_ref)[0])} steps in")
        if not np.array_equal(act.astype(np.float32).view(np.uint32), a_ref.view(np.uint32)):
            faults.append(f"episode {e}: action bits differ from numpy-int8")
        ks.append(k)
    if np.bincount(np.concatenate(ks), minlength=qp.num_subpolicies).tolist() != use["steps_per_subpolicy"]:
        faults.append("usage does not recount from the episodes")
    if q["coefficients_q"] != qp.coefficients.tolist() or q["bias_q"] != qp.bias.tolist():
        faults.append("the integer table is not the artifact's")
    exps = np.asarray(q["coefficient_unit_exponent"])
    if not np.array_equal(exps, qp.obs_shift.astype(np.int64) + 16 - qp.pre_frac):
        faults.append("the unit exponents are not f_i + 16 - P")
    real = np.asarray(q["coefficients_real"])
    if not np.array_equal(real, qp.coefficients.astype(np.float64) * np.ldexp(1.0, exps)):
        faults.append("a real value is not integer * 2^e")
    # each integer is the float32 coefficient rounded to its unit: within half of it
    if (np.abs(real - p.coefficients.astype(np.float64)) > np.ldexp(0.5, exps)).any():
        faults.append("a real value is not the float32 coefficient to half a unit")
    with open(out / "coefficients_q.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))[1:]
    n = qp.obs_dim
    for r, row in enumerate(rows):
        kk, a, i = r // ((n + 1) * qp.act_dim), (r // (n + 1)) % qp.act_dim, r % (n + 1)
        integer, e, value = int(row[3]), int(row[4]), float(row[5])
        want = int(qp.bias[a]) if i == n else int(qp.coefficients[kk, a, i])
        if integer != want or value != (float(np.ldexp(float(integer), e)) if i < n else q["bias_real"][a]):
            faults.append(f"coefficients_q.csv row {r + 2} is not the artifact's integer and its value")
            break
    return faults


def test_explain_shows_the_int8_controller_beside_the_float_one(int8_dir, tmp_path):
    from hcexport.commands.explain import run as explain
    t = trusted.open_artifact(int8_dir)
    cal = json.loads(t.files[artifact.MANIFEST])["quant"]["calibration"]
    summary = explain.run(int8_dir, tmp_path / "x", episodes=2, max_steps=200)
    assert summary["backend"] == "c-int8" and "coefficients_q.csv" in summary["files"]
    assert _int8_explanation_faults(tmp_path / "x", t) == []
    q = json.loads((tmp_path / "x" / "usage.json").read_text())["quant"]
    assert q["calibration"] == {k: v for k, v in cal.items() if k.startswith(("agreement_", "return_", "measured_by"))}
    assert q["calibration"]["measured_by"].startswith("hcexport compile cartpole_swingup_hc8.pt")
    fu = q["float_usage"]
    assert fu["steps"] == 400 and len(fu["steps_per_subpolicy"]) == 8 and q["same_k_as_float"]["steps"] == 400
    card = (tmp_path / "x" / "card.html").read_text()
    assert "The deployed int8 controller beside the float one" in card and "the fixed-point C" in card
    for text in (cal["agreement_visited"], cal["return_kept"], cal["measured_by"],
                 str(int(t.quant.coefficients[1, 0, 2])), str(int(t.quant.bias[0])), f"2^{q['bias_unit_exponent']}"):
        assert text in html.unescape(card), text
    # numpy-int8 is bit-identical: the same episodes, step for step
    explain.run(int8_dir, tmp_path / "n", episodes=2, max_steps=200, backend="numpy-int8")
    a, b = np.load(tmp_path / "x" / "episodes.npz"), np.load(tmp_path / "n" / "episodes.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_the_int8_explanation_checks_catch_planted_faults(int8_dir, tmp_path, monkeypatch):
    """Planted: the artifact explained through its float C (not what it deploys); the real
    values computed with the gate's grid (f_i) instead of the fine one (f_i + 16)."""
    from hcexport.commands.explain import run as explain
    t = trusted.open_artifact(int8_dir)
    explain.run(int8_dir, tmp_path / "c", episodes=1, max_steps=200, backend="c")
    assert any("action bits differ" in f for f in _int8_explanation_faults(tmp_path / "c", t))
    monkeypatch.setattr(explain, "OBS_FINE_BITS", 0)
    explain.run(int8_dir, tmp_path / "e", episodes=1, max_steps=20)
    faults = _int8_explanation_faults(tmp_path / "e", t)
    assert "a real value is not the float32 coefficient to half a unit" in faults, faults


def test_explain_refuses_int8_backends_for_a_float_source(tmp_path, capsys):
    out = tmp_path / "f32"
    assert main(["compile", str(MODEL), "-o", str(out)]) == 0
    for source in (out, MODEL):
        assert main(["explain", str(source), "--backend", "c-int8", "-o", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "compile it with --precision int8" in err[0], err
        assert not (tmp_path / "x").exists()
