"""compile --fma (issue 28): a header whose multiply-adds are explicit fused multiply-adds.

* ``ondevice.fma32``, the exact numpy fmaf the self-test's bits and the replay come from, equals
  C's fmaf (glibc, and the FMA3 instruction with -mfma) on 2,000,000 random triples and 1,000,000
  built on float32 halfway points, where rounding the float64 sum again (double rounding) is
  wrong; planted, that double-rounded fmaf differs from C on thousands of them;
* the --fma header built for the host (gcc and clang; -O2, -mfma (AVX, 16-byte vectors, the
  scalar kernel), -O3 -march=native (AVX-512), GNU mode with -ffp-contract=fast) gives the
  fused replay's bits (``c_bits(fused=True)``) for every action and logit of 10,000
  observations in the training ranges, and other bits than
  the default header on many of them; its logits stay within verify's certified bound;
* its self-test passes on those builds and fails, naming a vector, when planted: fmaf replaced by
  a rounded multiply and add (scalar, and the AVX vector kernel's), or the default header's
  (unfused) expected bits;
* the manifest records "fma": true and trusted.open_artifact regenerates it byte for byte; the
  default artifact's bytes do not change (no "fma" key, no hc_runtime_fma.h);
* on the emulated FMA cores (Cortex-M4F, M7, rv32imafc, AArch64) `firmware --run` passes the
  self-test: the same fused bits there; a board without a hardware FMA is refused (one line, also
  for PIL), see tests/hostile/cases_fma.py.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hcexport import trusted
from hcexport.commands.compile import compile_file
from hcexport.errors import BadArtifact, BadInput
from hcexport.reference import gate_forward
from hcexport.targets.c import selftest_header as ondevice
from hcexport.targets.c.build import CPolicy
from hcexport.targets.firmware.boards import BOARDS

from conftest import REPO, WARNINGS

F32, F64, U32 = np.float32, np.float64, np.uint32

FMAF_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
int main(int argc, char **argv) {
    FILE *in = fopen(argv[1], "rb"), *out = fopen(argv[2], "wb");
    float t[3], r;
    if (!in || !out) return 2;
    while (fread(t, sizeof(float), 3, in) == 3) {
        r = fmaf(t[0], t[1], t[2]);
        fwrite(&r, sizeof(float), 1, out);
    }
    return fclose(out) != 0;
}
"""

SELFTEST_MAIN = r"""
#include <stdio.h>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"
int main(void) {
    int first;
    hc_policy_selftest_failure f;
    int failed = hc_policy_selftest(&first);
    hc_policy_selftest_report(&f);
    printf("%d %d\n", failed, first);
    if (failed) fprintf(stderr, "vector %d %s[%d]\n", f.vector, hc_policy_selftest_output_name(f.output), f.element);
    return failed != 0;
}
"""


def has_fma3() -> bool:
    return " fma " in Path("/proc/cpuinfo").read_text()


# -- the exact fmaf ------------------------------------------------------------------------------

def triples(n: int, seed: int) -> np.ndarray:
    """[n, 3] float32: random floats over the whole range, and products near cancellation."""
    rng = np.random.default_rng(seed)
    bits = rng.integers(0, 2**32, (n // 2, 3), dtype=np.uint64).astype(U32).view(F32)
    bits = np.where(np.isfinite(bits), bits, F32(1.5))
    a = (rng.standard_normal(n - n // 2) * np.exp2(rng.integers(-30, 30, n - n // 2))).astype(F32)
    b = (rng.standard_normal(n - n // 2) * np.exp2(rng.integers(-30, 30, n - n // 2))).astype(F32)
    c = (-(a.astype(F64) * b) * (1 + rng.standard_normal(len(a)) * 2.0 ** -rng.integers(1, 30, len(a)))).astype(F32)
    return np.concatenate([bits, np.stack([a, b, c], axis=1)])


def halfway_triples(n: int, seed: int) -> np.ndarray:
    """[n, 3] float32 whose exact a*b + c lies within a float64 ulp of a float32 halfway point:
    a = 1 + 2^-m, b = (1 - 2^-m) 2^j s (m >= 15), so a*b = 2^j s (1 - 2^-2m), and c a float32
    whose half-ulp is 2^j s, of either sign."""
    rng = np.random.default_rng(seed)
    m = rng.integers(15, 24, n)
    j = rng.integers(-100, 100, n)
    s = rng.choice([1.0, -1.0], n)
    a = (1.0 + np.exp2(-m.astype(F64))) * rng.choice([1.0, -1.0], n)
    b = (1.0 - np.exp2(-m.astype(F64))) * np.exp2(j.astype(F64)) * s * np.sign(a)
    mant = rng.integers(2**23, 2**24, n).astype(F64)  # c = mant * 2^(j+1): its ulp is 2^(j+1)
    c = mant * np.exp2((j + 1).astype(F64)) * rng.choice([1.0, -1.0], n)
    return np.stack([a, b, c], axis=1).astype(F32)


def c_fmaf(t: np.ndarray, tmp: Path, flags: list[str]) -> np.ndarray:
    src, exe = tmp / "fmaf.c", tmp / ("fmaf" + "_".join(re.sub(r"\W", "", f) for f in flags))
    src.write_text(FMAF_MAIN)
    subprocess.run(["gcc", "-std=c99", "-O2", "-ffp-contract=off", *flags, str(src), "-o", str(exe), "-lm"],
                   check=True, capture_output=True, timeout=120)
    (tmp / "in.bin").write_bytes(np.ascontiguousarray(t, F32).tobytes())
    subprocess.run([str(exe), str(tmp / "in.bin"), str(tmp / "out.bin")], check=True, timeout=300)
    return np.frombuffer((tmp / "out.bin").read_bytes(), F32)


def double_rounded(t: np.ndarray) -> np.ndarray:
    """The planted fault: a*b + c in float64, then rounded to float32 (two roundings)."""
    with np.errstate(all="ignore"):
        return (t[:, 0].astype(F64) * t[:, 1] + t[:, 2]).astype(F32)


@pytest.mark.parametrize("flags", [[], ["-mfma"]], ids=["libm", "fma3"])
def test_fma32_is_cs_fmaf_on_random_and_halfway_triples(tmp_path, flags):
    if flags and not has_fma3():
        pytest.skip("this CPU has no FMA3")
    rand, half = triples(2_000_000, 1), halfway_triples(1_000_000, 2)
    for t, name in ((rand, "random"), (half, "halfway")):
        with np.errstate(all="ignore"):
            ours = ondevice.fma32(t[:, 0], t[:, 1], t[:, 2])
        c = c_fmaf(t, tmp_path, flags)
        same = (ours.view(U32) == c.view(U32)) | (np.isnan(ours) & np.isnan(c))
        bad = np.nonzero(~same)[0]
        assert len(bad) == 0, f"{name}: {len(bad)} differ, first {t[bad[0]].tolist()}: {ours[bad[0]]!r} vs {c[bad[0]]!r}"
    # the halfway triples do bite: the double-rounded fmaf is wrong on many of them
    wrong = (double_rounded(half).view(U32) != c_fmaf(half, tmp_path, flags).view(U32)).sum()
    assert wrong > 100_000, wrong


# -- the header ----------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["cartpole", "walker"])
def arts(request, tmp_path_factory):
    """(the --fma artifact, the default one) of a bundled model."""
    model = REPO / "examples" / f"{'cartpole_swingup' if request.param == 'cartpole' else 'walker_walk'}_hc8.pt"
    root = tmp_path_factory.mktemp(request.param)
    compile_file(model, root / "fma", fma=True)
    compile_file(model, root / "plain")
    return root / "fma", root / "plain"


def observations(policy, n: int = 10_000) -> np.ndarray:
    rng = np.random.default_rng(7)
    lo, hi = policy.ranges.min.astype(F64), policy.ranges.max.astype(F64)
    return np.clip(rng.uniform(lo, hi, (n, policy.obs_dim)).astype(F32), policy.ranges.min, policy.ranges.max)


def test_manifest_records_fma_and_the_artifact_regenerates_byte_for_byte(arts):
    fma, plain = arts
    t = trusted.open_artifact(fma)
    assert t.fma is True and json.loads((fma / "manifest.json").read_text())["c"]["fma"] is True
    assert (fma / "hc_runtime_fma.h").is_file() and (fma / "hc_runtime.h").read_bytes() == (plain / "hc_runtime.h").read_bytes()
    p = trusted.open_artifact(plain)
    assert p.fma is False and "fma" not in json.loads((plain / "manifest.json").read_text())["c"]
    assert not (plain / "hc_runtime_fma.h").exists() and "_fma" not in (plain / "hc_policy.h").read_text()
    header = (fma / "hc_policy.h").read_text()
    assert "hc_dot_fma(" in header and "hc_tanh_action_fma(" in header and "hc_dense_fma(" in header


def test_a_manifest_that_drops_fma_is_a_tampered_artifact(arts, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(arts[0], bad)
    m = json.loads((bad / "manifest.json").read_text())
    del m["c"]["fma"]
    (bad / "manifest.json").write_text(json.dumps(m, indent=2))
    with pytest.raises(BadArtifact, match=r"unexpected \['hc_runtime_fma\.h'\]"):
        trusted.open_artifact(bad)
    (bad / "hc_runtime_fma.h").unlink()  # and without the fused kernels, the fused header is refused
    with pytest.raises(BadArtifact, match=r"hc_runtime_fma\.h: missing"):  # the manifest hashes it
        trusted.open_artifact(bad)


HOST_BUILDS = {
    "gcc -O2": ("gcc", ()),
    "gcc -O2 -mfma": ("gcc", ("-mfma",)),
    "gcc gnu11 -O3 -march=native -ffp-contract=fast": ("gcc", ("-std=gnu11", "-O3", "-march=native", "-ffp-contract=fast")),
    "gcc -O2 -mfma, 16-byte vectors": ("gcc", ("-mfma", "-DHC_VECTOR_BYTES=16")),
    "gcc -O2 -mfma, scalar fused kernel": ("gcc", ("-mfma", "-DHC_FMA_VECTORS=0")),
    "clang -O2": ("clang", ()),
    "clang -O3 -march=native": ("clang", ("-O3", "-march=native")),
}


@pytest.mark.parametrize("build", HOST_BUILDS)
def test_the_fma_header_gives_the_fused_replays_bits(arts, tmp_path, build):
    compiler, flags = HOST_BUILDS[build]
    if "-mfma" in flags or "-march=native" in flags:
        if not has_fma3():
            pytest.skip("this CPU has no FMA3")
    fma, plain = arts
    policy = trusted.open_artifact(fma).policy
    obs = observations(policy)
    c = CPolicy.build(fma, "hc_policy", policy.obs_dim, policy.act_dim, policy.num_subpolicies, tmp_path / "b",
                      compiler=compiler, extra_flags=flags)
    actions, k = c.act(obs)
    logits, _ = c.logits_and_k(obs)
    e_actions, e_k, e_logits = ondevice.c_bits(policy, obs, fused=True)
    assert np.array_equal(e_k, k)
    assert np.array_equal(e_logits.view(U32), logits.view(U32)), "logits differ from the fused replay"
    assert np.array_equal(e_actions.view(U32), actions.view(U32)), "actions differ from the fused replay"
    # the fused bits are another arithmetic: the unfused replay (the default header's) differs
    u_actions, _, u_logits = ondevice.c_bits(policy, obs)
    assert (u_logits.view(U32) != logits.view(U32)).any(axis=1).mean() > 0.5
    assert (u_actions.view(U32) != actions.view(U32)).any(axis=1).sum() > 100
    # verify's certified bound ("in any order, with or without FMA") holds for the fused logits
    gf = gate_forward(policy, obs)
    assert (np.abs(logits.astype(F64) - gf.logits) <= gf.error_bound).all()


def selftest(art: Path, tmp: Path, compiler: str, flags: list[str]) -> tuple[int, int, int, str]:
    (tmp / "main.c").write_text(SELFTEST_MAIN)
    exe = tmp / "selftest"
    subprocess.run([compiler, *flags, *WARNINGS, "-I", str(art), str(tmp / "main.c"), "-o", str(exe), "-lm"],
                   check=True, capture_output=True, text=True, timeout=120)
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    failed, first = (int(v) for v in out.stdout.split())
    return out.returncode, failed, first, out.stderr.strip()


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
@pytest.mark.parametrize("flags", [["-std=c99", "-O0"], ["-std=c99", "-O2"], ["-std=gnu11", "-O3", "-march=native"],
                                   ["-std=c99", "-O3", "-ffast-math", "-mfma"]], ids=["O0", "O2", "native", "fast-math"])
def test_the_fma_selftest_passes_on_host_builds(arts, tmp_path, compiler, flags):
    assert selftest(arts[0], tmp_path, compiler, flags)[:3] == (0, 0, -1)


def test_fmaf_split_into_multiply_and_add_fails_the_selftest_naming_the_vector(arts, tmp_path):
    """Planted: HC_FMAF a rounded product and a rounded sum, built without -mfma and with
    -ffp-contract=off (so nothing fuses them again): other bits, and the self-test says where."""
    planted = tmp_path / "planted"
    shutil.copytree(arts[0], planted)
    runtime = planted / "hc_runtime_fma.h"
    text = runtime.read_text()
    assert text.count("#if !defined(HC_FMAF) && defined(__GNUC__)") == 1
    runtime.write_text(text.replace("#if !defined(HC_FMAF) && defined(__GNUC__)",
                                    "#define HC_FMAF(a, b, c) (hc_keep((a) * (b)) + (c))\n#if 0"))
    rc, failed, first, said = selftest(planted, tmp_path, "gcc", ["-std=c99", "-O2", "-ffp-contract=off"])
    assert rc == 1 and failed >= 10 and first >= 0
    assert re.fullmatch(rf"vector {first} (action|logit)\[\d+\]", said), said


def test_the_vector_kernel_unfused_fails_the_selftest_naming_the_vector(arts, tmp_path):
    """Planted: the AVX gate's lanes (gcc -O2 -mfma: 32-byte vectors) a rounded product and a
    rounded sum, kept apart by the barrier: other logit bits, and the self-test says where."""
    if not has_fma3():
        pytest.skip("this CPU has no FMA3")
    planted = tmp_path / "planted"
    shutil.copytree(arts[0], planted)
    runtime = planted / "hc_runtime_fma.h"
    text = runtime.read_text()
    new, n = re.subn(r"\(acc\) = \(T\)__builtin_ia32_vfmaddps256\(.*?\(hc_fma_v8sf\)\(acc\)\); \}",
                     "T p_ = (w) * x_; HC_KEEP_XMM(p_) (acc) = (acc) + p_; }", text, flags=re.DOTALL)
    assert n == 1
    runtime.write_text(new)
    assert selftest(arts[0], tmp_path, "gcc", ["-std=c99", "-O2", "-mfma"])[:3] == (0, 0, -1)
    rc, failed, first, said = selftest(planted, tmp_path, "gcc", ["-std=c99", "-O2", "-mfma"])
    assert rc == 1 and failed >= 10 and re.fullmatch(rf"vector {first} (action|logit)\[\d+\]", said), said


def test_the_unfused_expected_bits_fail_the_fused_header(arts, tmp_path):
    """Planted: the default artifact's self-test (the unfused bits) beside the --fma header, and
    the --fma self-test beside the default header: each fails, naming a vector."""
    fma, plain = arts
    for header_from, selftest_from in ((fma, plain), (plain, fma)):
        planted = tmp_path / f"p-{header_from.name}"
        shutil.copytree(header_from, planted)
        shutil.copyfile(selftest_from / "hc_policy_selftest.h", planted / "hc_policy_selftest.h")
        rc, failed, first, said = selftest(planted, tmp_path, "gcc", ["-std=c99", "-O2"])
        assert rc == 1 and failed >= 1 and said.startswith(f"vector {first} "), (header_from.name, said)


def test_the_fused_selftest_vectors_catch_the_unfused_arithmetic(arts):
    policy = trusted.open_artifact(arts[0]).policy
    obs = ondevice.vectors(policy, fused=True)[0]
    caught = ondevice.catches(policy, obs, fused=True)
    for variant in ("gate not fused", "dot product not fused", "no multiply-add fused"):
        assert sum(variant in c for c in caught) >= 2, variant


# -- the boards ----------------------------------------------------------------------------------

FMA_BOARDS = [b for b, x in BOARDS.items() if x.fma]


def test_the_boards_with_and_without_a_hardware_fma():
    assert FMA_BOARDS == ["mps2-an386", "mps2-an500", "riscv32-virt", "aarch64-virt"]
    assert sorted(set(BOARDS) - set(FMA_BOARDS)) == ["microbit", "mps2-an385", "sifive-e"]


@pytest.mark.parametrize("board", FMA_BOARDS)
def test_firmware_runs_the_fused_selftest_on_every_fma_core(arts, tmp_path, board):
    """The same fused bits on each emulated core (its self-test pins them), built with a
    hardware fused multiply-add (the disassembly holds the core's FMA instruction, no fmaf call)."""
    from hcexport.commands.firmware import FirmwareOptions, write_project
    from hcexport.targets.firmware import build

    try:
        build.tools(BOARDS[board])
    except BadInput as e:
        pytest.skip(str(e))
    out, report = write_project(FirmwareOptions(arts[0], board, tmp_path / "fw", opt="-O2", run=True))
    assert report["selftest"]["failed"] == 0 and report["selftest"]["vectors"] == ondevice.COUNT
    objdump = BOARDS[board].toolchain.cc.replace("gcc", "objdump")
    text = subprocess.run([objdump, "-d", str(out / "firmware.elf")], capture_output=True, text=True,
                          check=True, timeout=120).stdout
    instruction = {"mps2-an386": "vfma.f32", "mps2-an500": "vfma.f32", "riscv32-virt": "fmadd.s",
                   "aarch64-virt": "fmadd"}[board]
    assert instruction in text and "<fmaf>:" not in text
    if board == "aarch64-virt":  # the gate's lanes: NEON's FMLA
        assert re.search(r"\bfmla\s+v\d+\.4s", text)


@pytest.mark.parametrize("board", ["microbit", "mps2-an385", "sifive-e"])
def test_pil_refuses_the_fma_header_on_a_board_without_one(arts, tmp_path, board):
    from hcexport.targets.firmware.pil import PilPolicy

    with pytest.raises(BadInput, match=rf"compiled with --fma, and {board} \(\S+\) has no hardware fused multiply-add"):
        PilPolicy.build(BOARDS[board], arts[0], "hc_policy", 5, 1, 8, tmp_path / "pil")
