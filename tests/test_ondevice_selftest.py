"""NAME_selftest.h: the on-device self-test passes on a faithful build, under every compiler and
flag set we try (gcc, clang, -O0/-O2/-Os, -ffast-math, Cortex-M4F), and fails on a planted fault:
a wrong coefficient, a guard that reads one element, kernels without their barrier built with
-ffp-contract=fast -mfma, and the C library's tanhf in place of hc_tanhf, naming the vector.
Its expected bits are those of hcexport's own build (CPolicy), on every vector."""

import re
import shutil
import subprocess

import numpy as np
import pytest

from hcexport import trusted
from hcexport.commands.compile import compile_file
from hcexport.formats import checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.reference import gate_forward
from hcexport.targets.c import selftest_header as ondevice
from hcexport.targets.c.build import CPolicy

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
    hc_policy_selftest_failure f;
    int failed = hc_policy_selftest(&first);
    if (hc_policy_selftest_report(&f) != failed || f.vector != first) return 2;
    printf("%d %d\n", failed, first);
    if (failed) fprintf(stderr, "vector %d %s[%d]: expected 0x%08lx, got 0x%08lx\n", f.vector,
                        hc_policy_selftest_output_name(f.output), f.element, (unsigned long)f.expected,
                        (unsigned long)f.got);
    return failed != 0;
}
"""
DETAIL = re.compile(r"^vector (\d+) (k|action|logit|reference)\[(-?\d+)\]: expected 0x([0-9a-f]{8}), got 0x([0-9a-f]{8})$")


@pytest.fixture(scope="module", params=["cartpole", "walker"])
def art(request, tmp_path_factory):
    model = REPO / "examples" / f"{'cartpole_swingup' if request.param == 'cartpole' else 'walker_walk'}_hc8.pt"
    out = tmp_path_factory.mktemp(request.param) / "art"
    compile_file(model, out)
    (out.parent / "main.c").write_text(MAIN)
    return out


def run(art, compiler, flags, detail=False):
    """(exit status, failed, first) of the self-test built from art's headers; with ``detail``
    also what it said failed first: (vector, output, element, expected bits, got bits)."""
    exe = art.parent / ("st-" + art.name + compiler + "".join(flags).replace("-", "_").replace("=", ""))
    subprocess.run([compiler, *flags, *WARNINGS, "-I", str(art), str(art.parent / "main.c"), "-o", str(exe), "-lm"],
                   check=True, capture_output=True, text=True, timeout=120)
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    failed, first = (int(v) for v in out.stdout.split())
    if not detail:
        return out.returncode, failed, first
    m = DETAIL.match(out.stderr.strip())
    assert (m is not None) == (failed > 0), out.stderr
    said = (int(m.group(1)), m.group(2), int(m.group(3)), m.group(4), m.group(5)) if m else None
    return out.returncode, failed, first, said


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
@pytest.mark.parametrize("flags", [["-std=c99", "-O0"], ["-std=c11", "-O2"], ["-std=c99", "-Os"],
                                   ["-std=c99", "-O3", "-ffast-math"]], ids=["O0", "O2", "Os", "fast-math"])
def test_selftest_passes_on_a_faithful_build(art, compiler, flags):
    assert run(art, compiler, flags) == (0, 0, -1)


def test_vectors_follow_the_reference_and_keep_a_margin():
    policy = to_policy(checkpoint.load(REPO / "examples" / "cartpole_swingup_hc8.pt"))
    obs, ks, actions, min_ratio = ondevice.vectors(policy)
    again = ondevice._vectors(policy, ondevice.COUNT, 0)  # the remembered vectors are the computed ones
    assert np.array_equal(obs.view(np.uint32), again[0].view(np.uint32)) and np.array_equal(ks, again[1])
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


def test_a_planted_coefficient_fault_fails_the_selftest(art, tmp_path):
    planted = tmp_path / "planted"
    shutil.copytree(art, planted)  # the module's artifact stays as compiled
    faults.alter_c_coefficient_literal(planted)
    (tmp_path / "main.c").write_text(MAIN)
    rc, failed, first = run(planted, "gcc", ["-std=c99", "-O2"])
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
    # freestanding: <math.h> (NAN, INFINITY) only for a compiler without GCC's builtins
    assert re.findall(r"#include <([a-z]+\.h)>", header) == ["stdint.h", "stddef.h", "math.h"]
    assert "__builtin_nanf(\"\")\n#else\n#include <math.h>\n" in header


# -- the bits of hcexport's own build ----------------------------------------------------------

def test_expected_bits_are_those_of_hcexports_build(art, tmp_path):
    """The C is the authority: every vector's action and logit bits in the header are what
    hcexport's own build (CPolicy, -std=c99 -O2 -ffp-contract=off) returns for it."""
    policy = trusted.open_artifact(art).policy
    obs, ks, _, _ = ondevice.vectors(policy)
    c = CPolicy.for_policy(policy, tmp_path)
    actions, k = c.act(obs)
    logits, _ = c.logits_and_k(obs)
    header = (art / "hc_policy_selftest.h").read_text()

    def table(name):
        body = header[header.index(f"hc_policy_selftest_{name}_bits["):]
        body = body[body.index("= {"):body.index("};")]
        return np.array([int(v, 16) for v in re.findall(r"0x([0-9a-f]{8})u", body)], np.uint32)

    assert np.array_equal(table("action"), actions.view(np.uint32).ravel())
    assert np.array_equal(table("logit"), logits.view(np.uint32).ravel())
    assert np.array_equal(k, ks)


def test_the_vectors_catch_every_variant_they_were_chosen_for(art):
    """Each replayed kind of other arithmetic (ondevice.VARIANTS) changes the bits of at least two
    vectors, but an FMA in the action map, which cannot change anything when high - low is a
    power of 2 (dm_control's [-1, 1]: the product is exact); the replay of hcexport's own
    arithmetic is the C's (test_expected_bits_are_those_of_hcexports_build)."""
    policy = trusted.open_artifact(art).policy
    obs = ondevice.vectors(policy)[0]
    caught = ondevice.catches(policy, obs)
    for variant in ondevice.VARIANTS:
        n = sum(variant in c for c in caught)
        if variant == "FMA in the action map":
            assert n == 0 and (policy.action_high - policy.action_low == 2).all()
        else:
            assert n >= 2, f"{variant}: {n} vectors"


def planted_no_barrier(art, out):
    """The kernels as they were before the barrier (the dense kernels, hc_dot and the action map
    with HC_KEEP_* empty; hc_tanhf keeps its own)."""
    shutil.copytree(art, out)
    runtime = out / "hc_runtime.h"
    text, n = re.subn(r"^#define HC_KEEP_(F|XMM|ZMM|NEON)\(v\) .*$", r"#define HC_KEEP_\1(v)", runtime.read_text(),
                      flags=re.MULTILINE)
    assert n == 4
    runtime.write_text(text)
    return out


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_kernels_without_the_barrier_built_with_fma_fail_the_selftest_naming_the_vector(art, tmp_path, compiler):
    """Planted: the kernels without their barrier, built with -ffp-contract=fast -mfma: the gate's
    multiply-adds are fused, other bits, and the self-test says which vector and output, with both
    bit patterns (the same build with the barrier passes: test_build_matrix)."""
    planted = planted_no_barrier(art, tmp_path / "planted")
    (tmp_path / "main.c").write_text(MAIN)
    rc, failed, first, said = run(planted, compiler, ["-std=c99", "-O2", "-ffp-contract=fast", "-mfma"], detail=True)
    assert rc == 1 and failed >= 10 and said[0] == first
    assert said[1] in ("action", "logit") and said[3] != said[4]
    # the same planted kernels with -ffp-contract=off fuse nothing and pass
    assert run(planted, compiler, ["-std=c99", "-O2", "-ffp-contract=off", "-mfma"]) == (0, 0, -1)


def test_the_c_librarys_tanhf_fails_the_selftest_naming_the_vector(art, tmp_path):
    """Planted: glibc's tanhf in place of hc_tanhf (what --tanh libm builds) under the built-in
    header's self-test: some action's bits differ (on the cartpole, only on vectors chosen for it:
    the first to fail is one of the sensitive ones)."""
    planted = tmp_path / "planted"
    shutil.copytree(art, planted)
    header = planted / "hc_policy.h"
    text = header.read_text()
    assert text.count("hc_tanh_action(pre, ") == 1
    text = text.replace("hc_tanh_action(pre, ", "hc_action_map(tanhf(pre), ").replace(
        '#include "hc_runtime.h"', '#include <math.h>\n#include "hc_runtime.h"')
    header.write_text(text)
    (tmp_path / "main.c").write_text(MAIN)
    rc, failed, first, said = run(planted, "gcc", ["-std=c99", "-O2"], detail=True)
    assert rc == 1 and failed >= 1 and said[0] == first and said[1] == "action" and said[3] != said[4]
    if "cartpole" in art.parent.name:
        assert first >= ondevice.COUNT - ondevice.NONFINITE - ondevice.SENSITIVE
