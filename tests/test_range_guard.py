"""NAME_out_of_range and --range-guard safe: the C refuses exactly the observations outside the
training ranges, as every other backend does, and verify catches a guard that does not."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_cgen import COMPILERS, WARNINGS, compile_c, f32_bits, make_policy, run_exe

from hcexport.backends import NumpyPolicy
from hcexport.cli import main
from hcexport.commands.compile import compile_file
from hcexport.formats import artifact
from hcexport.policy import ERR_OUT_OF_RANGE
from hcexport.sensors import FeatureRanges
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.build import CPolicy
from hcexport.targets.render import render_files

REPO = Path(__file__).resolve().parent.parent
CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"


def guarded_policy(seed: int = 4):
    p = make_policy(obs_dim=5, act_dim=2, num_subpolicies=4, hidden=(8,), seed=seed)
    x = np.random.default_rng(seed).standard_normal((400, 5))
    return dataclasses.replace(p, ranges=FeatureRanges.measure(x, "replay"), range_guard=True)


def probe_observations(p, n: int = 3000, seed: int = 0) -> np.ndarray:
    """Inside, outside, and exactly on and one float32 step beyond each bound."""
    rng = np.random.default_rng(seed)
    r = p.ranges
    x = rng.uniform(r.min * 1.3, r.max * 1.3, (n, p.obs_dim)).astype(np.float32)
    x[: 4 * p.obs_dim] = (r.min + r.max) / 2  # every other feature inside
    for i in range(p.obs_dim):
        for j, edge in enumerate((r.min[i], r.max[i])):
            x[4 * i + j, i] = edge
            x[4 * i + j + 2, i] = np.nextafter(edge, np.float32(-np.inf) if j == 0 else np.float32(np.inf))
    return x


def guard_disagreements(c: CPolicy, p, x: np.ndarray) -> int:
    """Observations on which the C's guard decision or its refused action differs from the
    reference's (PiecewiseLinearPolicy.guard)."""
    a_ref, k_ref = NumpyPolicy(p).act(x)
    a_c, k_c = c.act(x)
    refused_ref, refused_c = k_ref == ERR_OUT_OF_RANGE, k_c == ERR_OUT_OF_RANGE
    safe = np.broadcast_to(p.safe_action, a_c.shape)
    wrong_action = refused_c & ~(f32_bits(a_c) == f32_bits(safe)).all(axis=1)
    return int((refused_ref != refused_c).sum() + wrong_action.sum())


def test_the_c_guard_refuses_exactly_what_the_reference_refuses(tmp_path):
    p = guarded_policy()
    x = probe_observations(p)
    refused = p.out_of_range(x)
    assert 0.2 < refused.mean() < 0.95  # both kinds are well represented, edges included
    c = CPolicy.for_policy(p, tmp_path)
    assert guard_disagreements(c, p, x) == 0
    a_ref, k_ref = NumpyPolicy(p).act(x)
    a_c, k_c = c.act(x)
    inside = ~refused
    assert np.array_equal(k_c[inside], k_ref[inside])
    # act_subpolicy and logits are not guarded: the forced sub-policy still answers outside
    _, forced = c.act_subpolicy(0, x[refused])
    assert (forced == 0).all()


def test_a_reversed_guard_comparison_is_caught(tmp_path):
    """Planted: hc_count_outside testing '<' where it must test '<=' (the exact bounds, which
    training observations attain, are refused)."""
    p = guarded_policy()
    c_dir = tmp_path / "c"
    c_dir.mkdir()
    cgen.write_c(p, c_dir)
    runtime = c_dir / "hc_runtime.h"
    text = runtime.read_text()
    planted = text.replace("!(lo[i] <= x[i] && x[i] <= hi[i])", "!(lo[i] < x[i] && x[i] < hi[i])")
    assert planted != text
    runtime.write_text(planted)
    c = CPolicy.build(c_dir, "hc_policy", p.obs_dim, p.act_dim, p.num_subpolicies, tmp_path / "build")
    assert guard_disagreements(c, p, probe_observations(p)) >= 2 * p.obs_dim  # every edge


OUT_OF_RANGE_C = r"""
#include <stdio.h>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
static const float obs[][HC_POLICY_OBS_DIM] = {
%s
};
int main(void)
{
    size_t r;
    for (r = 0; r < sizeof obs / sizeof obs[0]; ++r) {
        printf("%%d %%d\n", hc_policy_out_of_range(obs[r]), hc_policy_first_out_of_range(obs[r]));
    }
    printf("%%d %%d\n", hc_policy_out_of_range(NULL), hc_policy_first_out_of_range(NULL));
    return 0;
}
"""


@pytest.mark.parametrize("compiler", COMPILERS)
def test_out_of_range_counts_and_first_index(tmp_path, compiler):
    p = guarded_policy()
    x = probe_observations(p, n=60, seed=2)
    x[20, 3] = np.nan
    x[21] = (p.ranges.min + p.ranges.max) / 2
    cgen.write_c(p, tmp_path)
    rows = ",\n".join("    { " + ", ".join(cgen.c_value_literal(v) for v in row) + " }" for row in x)
    src = tmp_path / "main.c"
    src.write_text(OUT_OF_RANGE_C % rows)
    compile_c(compiler, src, tmp_path / "oor", ["-std=c99", "-O2", *WARNINGS, "-I", str(tmp_path)])
    lines = [tuple(map(int, line.split())) for line in run_exe(tmp_path / "oor").splitlines()]
    with np.errstate(invalid="ignore"):
        outside = ~((x >= p.ranges.min) & (x <= p.ranges.max))
    expected = [(int(o.sum()), int(np.argmax(o)) if o.any() else -1) for o in outside]
    assert lines[:-1] == expected and lines[-1] == (-3, -3)
    assert expected[21] == (0, -1) and expected[20][0] >= 1


def test_the_header_states_the_ranges_exactly_and_the_crc_covers_them():
    p = guarded_policy()
    h = cgen.render(p)["hc_policy.h"]
    for i, ident in enumerate(["OBSERVATIONS_0", "OBSERVATIONS_1"]):
        assert f"#define HC_POLICY_FEATURE_{ident}_MIN {cgen.c_float_literal(p.ranges.min[i])}" in h
        assert f"#define HC_POLICY_FEATURE_{ident}_MAX {cgen.c_decimal_literal(p.ranges.max[i])}" in h  # C++11
    assert "#define HC_POLICY_RANGE_GUARD 1" in h and "#define HC_POLICY_ERR_OUT_OF_RANGE (-6)" in h
    wider = dataclasses.replace(p, ranges=dataclasses.replace(p.ranges, max=p.ranges.max * 2))
    assert cgen.tables_crc32(wider) != cgen.tables_crc32(p)


@pytest.fixture(scope="module")
def guarded_cartpole(tmp_path_factory):
    out = tmp_path_factory.mktemp("guard") / "art"
    compile_file(CARTPOLE, out, range_guard="safe")
    return out


def test_verify_passes_a_guarded_artifact_and_reports_its_refusals(guarded_cartpole, tmp_path, capsys):
    report = tmp_path / "r.json"
    rc = main(["verify", "--env", "cartpole_swingup", "--artifact", str(guarded_cartpole), "--episodes", "1",
               "--max-steps", "200", "--backends", "torch,numpy,onnx,c", "--quiet", "--json", str(report)])
    out = capsys.readouterr().out
    assert rc == 0, out
    r = json.loads(report.read_text())
    assert r["artifact_check"]["range_guard"] == "safe"
    assert r["artifact_check"]["training_ranges"] == "equal to the checkpoint's (episodes:20)"
    c = r["backends"]["c"]
    assert c["probe"]["guard_refusals"] > 1000 and c["probe"]["guard_mismatches"] == 0
    assert "refused" in out and "range guard safe" in out


def test_verify_fails_an_artifact_whose_ranges_were_widened_consistently(guarded_cartpole, tmp_path, capsys):
    """Planted: the ranges widened in the manifest and every file regenerated and rehashed to
    match, so the artifact is self-consistent; only the checkpoint can tell."""
    art = artifact.load(guarded_cartpole)
    r = art.policy.ranges
    wide = dataclasses.replace(art.policy, ranges=dataclasses.replace(r, min=r.min - 10, max=r.max + 10))
    bad = tmp_path / "bad"
    shutil.copytree(guarded_cartpole, bad)
    for name, data in render_files(wide).items():
        (bad / name).write_bytes(data)
    rc = main(["verify", "--env", "cartpole_swingup", "--artifact", str(bad), "--episodes", "1", "--max-steps", "20",
               "--quiet"])
    assert rc == 1
    assert "training ranges (episodes:20) differ from the checkpoint's" in capsys.readouterr().err


# -- the int8 header's guard ---------------------------------------------------------------

def guarded_int8(p, tmp_path: Path, plant: tuple[str, str] | None = None):
    """(the integer controller of the guarded policy ``p``, its fixed-point C built through ctypes);
    ``plant`` replaces one string of hc_runtime_q.h first."""
    from hcexport.quant import calibrate as qcal
    from hcexport.targets.c_fixed import generate as qgen
    from hcexport.targets.c_fixed.build import QuantCPolicy
    x = np.random.default_rng(9).uniform(p.ranges.min, p.ranges.max, (600, p.obs_dim)).astype(np.float32)
    qp = qcal.calibrate(p, x)
    c_dir = tmp_path / "q"
    c_dir.mkdir()
    for name, text in qgen.render(qp, "hc_policy", p).items():
        if plant is not None and name == qgen.RUNTIME_HEADER:
            assert plant[0] in text
            text = text.replace(plant[0], plant[1])
        (c_dir / name).write_text(text)
    return qp, QuantCPolicy.build(c_dir, "hc_policy", qp.obs_dim, qp.act_dim, qp.num_subpolicies, qp.logit_scale,
                                  tmp_path / "qbuild")


def int8_guard_faults(qp, c, p, x: np.ndarray) -> list[str]:
    """How the int8 guard departs from the float header's: the rows c-int8 refuses must be
    exactly the finite rows PiecewiseLinearPolicy.out_of_range refuses, with the safe action;
    and c-int8 must be numpy-int8 bit for bit (k and action bits) on every row."""
    from hcexport.backends import QuantNumpyPolicy
    a_c, k_c = c.act(x)
    a_n, k_n = QuantNumpyPolicy(qp).act(x)
    faults = []
    if not (np.array_equal(k_c, k_n) and np.array_equal(f32_bits(a_c), f32_bits(a_n))):
        faults.append(f"c-int8 and numpy-int8 differ on {int((k_c != k_n).sum())} rows")
    want = p.out_of_range(x) & np.isfinite(x).all(axis=1)
    got = k_c == ERR_OUT_OF_RANGE
    if not np.array_equal(got, want):
        faults.append(f"c-int8 refuses {int(got.sum())} rows, the float header's test {int(want.sum())}")
    if not (f32_bits(a_c[got]) == f32_bits(np.broadcast_to(qp.safe_action, a_c[got].shape))).all():
        faults.append("a refused row did not get the safe action")
    return faults


def test_the_int8_guard_refuses_exactly_what_the_float_header_refuses(tmp_path):
    p = guarded_policy()
    qp, c = guarded_int8(p, tmp_path)
    assert qp.range_min is not None and np.array_equal(qp.range_min, p.ranges.min)
    x = probe_observations(p)
    x[7, 2], x[8, 0] = np.nan, np.inf  # non-finite keeps its own error
    assert 0.2 < p.out_of_range(x).mean() < 0.95
    assert int8_guard_faults(qp, c, p, x) == []
    a_c, k_c = c.act(x)
    assert k_c[7] == k_c[8] == -1 and (k_c == ERR_OUT_OF_RANGE).sum() > 500
    # the same refusals as the float C's guard, row for row
    _, k_f = CPolicy.for_policy(p, tmp_path / "f").act(x)
    assert np.array_equal(k_c == ERR_OUT_OF_RANGE, k_f == ERR_OUT_OF_RANGE)
    # act_subpolicy and the integer logits are not guarded
    refused = k_c == ERR_OUT_OF_RANGE
    assert (c.act_subpolicy(0, x[refused])[1] == 0).all()


@pytest.mark.parametrize("plant", [
    ("        count += (size_t)!(lo[i] <= x[i] && x[i] <= hi[i]);",
     "        count += (size_t)(i == 0 && !(lo[i] <= x[i] && x[i] <= hi[i]));"),  # reads x[0] only
    ("        count += (size_t)!(lo[i] <= x[i] && x[i] <= hi[i]);",
     "        count += (size_t)!(lo[i] < x[i] && x[i] < hi[i]);"),  # refuses the exact bounds
], ids=["first-feature-only", "strict-bounds"])
def test_a_planted_int8_guard_fault_is_caught(tmp_path, plant):
    p = guarded_policy()
    qp, c = guarded_int8(p, tmp_path, plant)
    faults = int8_guard_faults(qp, c, p, probe_observations(p))
    assert any("differ" in f for f in faults) and any("refuses" in f for f in faults), faults


def test_a_planted_numpy_int8_guard_fault_is_caught(tmp_path, monkeypatch):
    from hcexport.quant import scheme
    p = guarded_policy()
    qp, c = guarded_int8(p, tmp_path)
    monkeypatch.setattr(scheme, "outside_rows", lambda q, x: np.zeros(len(np.atleast_2d(x)), bool))  # guard off
    assert "c-int8 and numpy-int8 differ" in " ".join(int8_guard_faults(qp, c, p, probe_observations(p)))


def test_compile_int8_with_the_range_guard(guarded_cartpole, tmp_path, capsys):
    """The bundled cartpole, --precision int8 --range-guard safe: the artifact regenerates byte
    for byte, its header states and applies the guard, and verify passes it."""
    from hcexport import trusted
    out = tmp_path / "q8"
    assert main(["compile", str(CARTPOLE), "--target", "c", "--precision", "int8", "--range-guard", "safe",
                 "-o", str(out)]) == 0
    t = trusted.open_artifact(out)
    assert t.policy.range_guard and t.quant is not None and np.array_equal(t.quant.range_max, t.policy.ranges.max)
    h = t.files["hc_policy.h"].decode()
    assert "#define HC_POLICY_RANGE_GUARD 1" in h and "--range-guard safe" in h
    assert "int hc_policy_out_of_range(const float *obs);" in h
    c = trusted.make_backend("c-int8", t, tmp_path)
    assert int8_guard_faults(t.quant, c, t.policy, probe_observations(t.policy)) == []
    # the float artifact's guard and the int8 one refuse the same observations
    ft = trusted.open_artifact(guarded_cartpole)
    x = probe_observations(t.policy)
    assert np.array_equal(trusted.make_backend("c", ft, tmp_path).act(x)[1] == ERR_OUT_OF_RANGE,
                          c.act(x)[1] == ERR_OUT_OF_RANGE)
    capsys.readouterr()
    report = tmp_path / "r.json"
    assert main(["verify", "--env", "cartpole_swingup", "--artifact", str(out), "--episodes", "1", "--max-steps", "200",
                 "--backends", "torch,c,c-int8,numpy-int8", "--quiet", "--json", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["backends"]["c-int8"]["probe"]["guard_mismatches"] == 0
    assert r["backends"]["c-int8"]["probe"]["guard_refusals"] > 1000
