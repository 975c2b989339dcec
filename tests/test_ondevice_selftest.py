"""NAME_selftest.h: the on-device self-test passes on a faithful build, under every compiler and
flag set we try (gcc, clang, -O0/-O2/-Os, -ffast-math, Cortex-M4F), and fails on a planted fault."""

import re
import shutil
import subprocess

import numpy as np
import pytest

from hcexport.commands.compile import compile_file
from hcexport.formats import checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.reference import gate_forward
from hcexport.targets.c import selftest_header as ondevice

import faults
from conftest import REPO, WARNINGS
from factories import random_checkpoint

MAIN = r"""
#include <stdio.h>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"
int main(void) {
    int first;
    int failed = hc_policy_selftest(&first);
    printf("%d %d\n", failed, first);
    return failed != 0;
}
"""


@pytest.fixture(scope="module", params=["cartpole", "walker"])
def art(request, tmp_path_factory):
    model = REPO / "examples" / f"{'cartpole_swingup' if request.param == 'cartpole' else 'walker_walk'}_hc8.pt"
    out = tmp_path_factory.mktemp(request.param) / "art"
    compile_file(model, out)
    (out.parent / "main.c").write_text(MAIN)
    return out


def run(art, compiler, flags):
    exe = art.parent / ("st-" + compiler + "".join(flags).replace("-", "_").replace("=", ""))
    subprocess.run([compiler, *flags, *WARNINGS, "-I", str(art), str(art.parent / "main.c"), "-o", str(exe), "-lm"],
                   check=True, capture_output=True, text=True, timeout=120)
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    failed, first = (int(v) for v in out.stdout.split())
    return out.returncode, failed, first


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
@pytest.mark.parametrize("flags", [["-std=c99", "-O0"], ["-std=c11", "-O2"], ["-std=c99", "-Os"],
                                   ["-std=c99", "-O3", "-ffast-math"]], ids=["O0", "O2", "Os", "fast-math"])
def test_selftest_passes_on_a_faithful_build(art, compiler, flags):
    assert run(art, compiler, flags) == (0, 0, -1)


def test_vectors_follow_the_reference_and_keep_a_margin():
    policy = to_policy(checkpoint.load(REPO / "examples" / "cartpole_swingup_hc8.pt"))
    obs, ks, actions, min_ratio = ondevice.vectors(policy)
    assert len(obs) == ondevice.COUNT and min_ratio >= ondevice.MARGIN_FACTOR
    regular = ondevice.COUNT - ondevice.NONFINITE
    gf = gate_forward(policy, obs[:regular])
    assert np.array_equal(gf.reference_k, ks[:regular])
    assert (gf.margin() >= ondevice.MARGIN_FACTOR * gf.flip_bound()).all()
    # +Inf in the middle element, NaN in the last: a guard that reads obs[0] only misses both
    inf_row, nan_row = obs[regular], obs[regular + 1]
    assert np.isposinf(inf_row[policy.obs_dim // 2]) and np.isfinite(np.delete(inf_row, policy.obs_dim // 2)).all()
    assert np.isnan(nan_row[-1]) and np.isfinite(nan_row[:-1]).all()
    assert (ks[regular:] == -1).all() and (actions[regular:] == 0).all()
    assert len(set(ks[:regular].tolist())) >= 3  # several sub-policies are exercised


def test_a_planted_coefficient_fault_fails_the_selftest(art):
    faults.alter_c_coefficient_literal(art)
    rc, failed, first = run(art, "gcc", ["-std=c99", "-O2"])
    assert rc == 1 and failed > 0 and first >= 0


@pytest.mark.parametrize("model", ["cartpole_swingup_hc8.pt", "walker_walk_hc8.pt"])
def test_a_guard_that_reads_only_the_first_element_fails_the_selftest(model, tmp_path):
    """Planted: the runtime's non-finite check reads x[0] only. The +Inf (middle element) and
    NaN (last element) vectors catch it; a NaN in element 0 alone would not."""
    import re

    planted = tmp_path / "planted"
    compile_file(REPO / "examples" / model, planted)
    runtime = planted / "hc_runtime.h"
    text = runtime.read_text()
    new = re.sub(r"(hc_any_nonfinite\(size_t n, const float \*HC_RESTRICT x\)\s*\{)",
                 r"\1 (void)n; return hc_is_nonfinite(x[0]);", text, count=1)
    assert new != text
    runtime.write_text(new)
    (tmp_path / "main.c").write_text(MAIN)
    rc, failed, first = run(planted, "gcc", ["-std=c99", "-O2"])
    assert (rc, failed, first) == (1, 2, ondevice.COUNT - ondevice.NONFINITE)


def test_selftest_cross_compiles_for_cortex_m4f_warning_free(tmp_path):
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc, "arm-none-eabi-gcc missing: run scripts/setup.sh --dev"
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=24, act_dim=6, env="walker_walk")
    compile_file(model, tmp_path / "art")
    src = tmp_path / "unit.c"
    src.write_text('#define HC_POLICY_SELFTEST_IMPLEMENTATION\n#include "hc_policy_selftest.h"\n')
    subprocess.run([gcc, "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-std=c99", "-Os",
                    *WARNINGS, "-I", str(tmp_path / "art"), "-c", str(src), "-o", str(tmp_path / "unit.o")],
                   check=True, capture_output=True, text=True, timeout=120)
    header = (tmp_path / "art" / "hc_policy_selftest.h").read_text()
    assert re.findall(r"#include <([a-z]+\.h)>", header) == ["stddef.h", "math.h"]
