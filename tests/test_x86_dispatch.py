"""NAME_X86_DISPATCH: the gate's dense kernels built for AVX-512, AVX2 and SSE2 in one x86-64
build, one chosen at run time (c_runtime/hc_runtime.h, templates/policy.h.j2).

Each clone is forced in turn (-DHC_X86_FORCE_LEVEL) and its actions, logits and return codes
on hostile observations are compared byte for byte with the default build's; the assembly is
searched for fused multiply-adds; planted faults (a clone whose products may be fused, a clone
with one weight 1 ulp off) must be caught. Without x86-64 or without the macro nothing changes:
a Cortex-M4F object is the same with and without it.
"""

from __future__ import annotations

import platform
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_c_build import SHAPES, write_main
from test_c_runtime import hostile_inputs
from test_cgen import COMPILERS, compile_c, make_policy

from hcexport.formats import checkpoint
from hcexport.targets.c import generate as cgen

from conftest import REPO, WARNINGS

pytestmark = pytest.mark.skipif(platform.machine() != "x86_64", reason="the dispatch is for x86-64 hosts")

MAIN = cgen.c_runtime_dir() / "tests" / "dispatch_bits_main.c"
DISPATCH = "-DHC_POLICY_X86_DISPATCH"
# the bundled cartpole (64-wide layers, 8 logits) and a gate whose layers take every path of the
# clones: 256 outputs (one full AVX-512 block), 80 (5 panels, a partial block of zmm), 13 logits
# (a tail of 8 and 5 left over, 3 vectors and 1 left over for SSE2)
GATES = {"cartpole": 100_000, "random_256_80": 30_000}
# gcc's GNU modes fuse across statements by default; clang needs to be told
FUSING = ["-std=gnu11", "-O2", "-ffp-contract=fast"]


def _cpu_levels() -> list[int]:
    """The clones this CPU can run: 0 (SSE2), 1 (AVX2), 2 (AVX-512F)."""
    flags = set(re.search(r"^flags\s*:(.*)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE).group(1).split())
    return [0] + ([1] if "avx2" in flags else []) + ([2] if {"avx2", "avx512f"} <= flags else [])


LEVELS = _cpu_levels()


@pytest.fixture(scope="module")
def gates(tmp_path_factory) -> dict[str, tuple[Path, Path]]:
    """{gate: (folder with hc_policy.h and hc_runtime.h, observations file)}."""
    root = tmp_path_factory.mktemp("dispatch")
    policies = {"cartpole": checkpoint.to_policy(checkpoint.load(REPO / "examples" / "cartpole_swingup_hc8.pt")),
                "random_256_80": make_policy(obs_dim=24, act_dim=2, num_subpolicies=13, hidden=(256, 80), seed=4)}
    out = {}
    for gate, policy in policies.items():
        c_dir = root / gate
        c_dir.mkdir()
        cgen.write_c(policy, c_dir)
        obs = root / f"{gate}.bin"
        obs.write_bytes(hostile_inputs(GATES[gate], policy.obs_dim, 7).tobytes())
        out[gate] = (c_dir, obs)
    return out


def bits(compiler: str, c_dir: Path, obs: Path, work: Path, tag: str, flags: list[str]) -> tuple[int, bytes]:
    """(hc_x86_level() or -1, the raw codes, actions and logits) of dispatch_bits_main.c built
    with ``flags`` against c_dir."""
    exe, out = work / f"bits-{tag}", work / f"bits-{tag}.out"
    compile_c(compiler, MAIN, exe, [*flags, *WARNINGS, "-I", str(c_dir)])
    proc = subprocess.run([str(exe), str(obs), str(out)], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, f"{tag}: exit {proc.returncode} {proc.stdout}{proc.stderr}"
    m = re.fullmatch(r"(\d+) observations, level (-?\d+)\n", proc.stdout)
    assert m and int(m.group(1)) == obs.stat().st_size // (4 * _obs_dim(c_dir)), proc.stdout
    return int(m.group(2)), out.read_bytes()


def _obs_dim(c_dir: Path) -> int:
    return int(re.search(r"#define HC_POLICY_OBS_DIM (\d+)", (c_dir / "hc_policy.h").read_text()).group(1))


def first_difference(a: bytes, b: bytes, c_dir: Path) -> str:
    """Where two outputs of dispatch_bits_main.c first differ: observation and field."""
    text = (c_dir / "hc_policy.h").read_text()
    act = int(re.search(r"#define HC_POLICY_ACT_DIM (\d+)", text).group(1))
    d_g = int(re.search(r"#define HC_POLICY_NUM_SUBPOLICIES (\d+)", text).group(1))
    record = 4 * (2 + act + d_g)
    if len(a) != len(b):
        return f"lengths {len(a)} and {len(b)}"
    at = next(i for i in range(len(a)) if a[i] != b[i])
    field = (at % record) // 4
    what = ("act code" if field == 0 else f"action[{field - 1}]" if field <= act else
            "logits code" if field == act + 1 else f"logits[{field - act - 2}]")
    word = slice(at - at % 4, at - at % 4 + 4)
    return f"observation {at // record}, {what}: 0x{a[word][::-1].hex()} against 0x{b[word][::-1].hex()}"


@pytest.mark.parametrize("gate", GATES)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_every_clone_gives_the_default_builds_bits(gates, tmp_path, compiler, gate):
    """Forced SSE2, AVX2 and AVX-512 clones, the run-time choice, and the AVX-512 clone with
    -ffp-contract=fast (gcc's default in its GNU modes) against the default build at -O2."""
    c_dir, obs = gates[gate]
    base = ["-std=c99", "-O2", "-ffp-contract=off"]
    level, ref = bits(compiler, c_dir, obs, tmp_path, "default", base)
    assert level == -1
    for forced in LEVELS:
        level, got = bits(compiler, c_dir, obs, tmp_path, f"L{forced}", [*base, DISPATCH, f"-DHC_X86_FORCE_LEVEL={forced}"])
        assert level == forced
        assert got == ref, f"clone {forced} differs from the default build: {first_difference(got, ref, c_dir)}"
    level, got = bits(compiler, c_dir, obs, tmp_path, "auto", [*base, DISPATCH])
    assert level == max(LEVELS) and got == ref, (level, first_difference(got, ref, c_dir) if got != ref else "")
    level, got = bits(compiler, c_dir, obs, tmp_path, "fast", [*FUSING, DISPATCH, f"-DHC_X86_FORCE_LEVEL={max(LEVELS)}"])
    assert got == ref, f"-ffp-contract=fast, clone {level}: {first_difference(got, ref, c_dir)}"


def clone_assembly(compiler: str, c_dir: Path, work: Path, flags: list[str]) -> dict[str, str]:
    """{clone: its function's assembly} of the dispatch build, and "all": the whole unit's."""
    unit = work / "unit.c"
    unit.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n')
    obj = work / "unit.o"
    compile_c(compiler, unit, obj, [*flags, DISPATCH, *WARNINGS, "-c", "-I", str(c_dir)])
    asm = subprocess.run(["objdump", "-d", "--no-show-raw-insn", str(obj)], capture_output=True, text=True,
                         check=True).stdout
    out = {"all": asm}
    for clone in ("avx512", "avx2", "sse2"):
        m = re.search(rf"<hc_policy_gate_layers_{clone}>:\n(.*?)(?:\n\n|\Z)", asm, re.DOTALL)
        assert m, f"no hc_policy_gate_layers_{clone} in the {compiler} object"
        out[clone] = m.group(1)
    return out


@pytest.mark.parametrize("compiler", COMPILERS)
def test_no_clone_fuses_a_multiply_add(gates, tmp_path, compiler):
    """No vfmadd anywhere, with -ffp-contract=off and =fast; and each clone is what its name
    says: AVX-512 multiplies zmm, AVX2 ymm and no zmm, SSE2 xmm only."""
    c_dir, _ = gates["random_256_80"]
    for flags in (["-std=c99", "-O2", "-ffp-contract=off"], FUSING, [*FUSING, "-O3"]):
        asm = clone_assembly(compiler, c_dir, tmp_path, flags)
        assert "vfmadd" not in asm["all"] and "vfnmadd" not in asm["all"], flags
        assert re.search(r"vmulps .*zmm", asm["avx512"]), flags
        assert re.search(r"vmulps .*ymm", asm["avx2"]) and "zmm" not in asm["avx2"], flags
        assert re.search(r"mulps .*xmm", asm["sse2"]) and not re.search("[yz]mm", asm["sse2"]), flags


def planted_runtime(c_dir: Path, work: Path) -> Path:
    """A copy of c_dir whose hc_runtime.h has no barrier between a clone's multiply and its add."""
    planted = work / "no-barrier"
    shutil.copytree(c_dir, planted)
    runtime = planted / "hc_runtime.h"
    text, n = re.subn(r"^#define HC_KEEP_(XMM|ZMM)\(v\) .*$", r"#define HC_KEEP_\1(v)", runtime.read_text(),
                      flags=re.MULTILINE)
    assert n == 2
    runtime.write_text(text)
    return planted


@pytest.mark.skipif(2 not in LEVELS, reason="needs an AVX-512 CPU")
@pytest.mark.parametrize("compiler", COMPILERS)
def test_a_clone_that_may_fuse_is_caught(gates, tmp_path, compiler):
    """Planted: without the barrier, -ffp-contract=fast fuses the AVX-512 clone's multiply-adds
    (vfmadd in its assembly), and its bits differ from the default build's. (On the random gate: gcc's
    avx512f fuses only 512-bit vectors, and cartpole's 64-wide layers take 256-bit ones.)"""
    c_dir, obs = gates["random_256_80"]
    planted = planted_runtime(c_dir, tmp_path)
    asm = clone_assembly(compiler, planted, tmp_path, FUSING)
    assert "vfmadd" in asm["avx512"]
    _, ref = bits(compiler, c_dir, obs, tmp_path, "default", ["-std=c99", "-O2", "-ffp-contract=off"])
    _, got = bits(compiler, planted, obs, tmp_path, "fused", [*FUSING, DISPATCH, "-DHC_X86_FORCE_LEVEL=2"])
    assert got != ref
    _, kept = bits(compiler, planted, obs, tmp_path, "unfused", ["-std=c99", "-O2", "-ffp-contract=off", DISPATCH,
                                                                  "-DHC_X86_FORCE_LEVEL=2"])
    assert kept == ref  # the plant is the fusion, nothing else


def test_a_clone_with_a_perturbed_weight_is_caught(gates, tmp_path):
    """Planted: the AVX2 clone reads layer 1's weights from a copy with one weight 1 ulp up; the
    forced AVX2 build differs from the default, the SSE2 one does not."""
    c_dir, obs = gates["random_256_80"]
    planted = tmp_path / "perturbed"
    shutil.copytree(c_dir, planted)
    header = planted / "hc_policy.h"
    text = header.read_text()
    body = re.search(r"HC_X86_AVX2 static void hc_policy_gate_layers_avx2\(.*?\n}\n", text, re.DOTALL)
    assert body
    table = re.search(r"const float hc_policy_gate_weight_t1\[256 \* 80\] = \{\n(.*?)\n\};",
                      text[text.index("#else\n", text.index("#ifdef HC_POLICY_IMPLEMENTATION")):], re.DOTALL)
    literals = re.findall(r"-?0x[0-9a-f.]+p[+-]\d+f|-?0\.0f", table.group(1))
    assert len(literals) == 256 * 80
    value = np.float32(float.fromhex(literals[1000][:-1]))
    literals[1000] = cgen.c_float_literal(np.nextafter(value, np.float32(np.inf)))
    copy = f"static const float planted_t1[256 * 80] = {{\n{', '.join(literals)}\n}};\n\n"
    clone = body.group(0).replace("hc_policy_gate_weight_t1", "planted_t1")
    header.write_text(text[:body.start()] + copy + clone + text[body.end():])
    base = ["-std=c99", "-O2", "-ffp-contract=off"]
    _, ref = bits("gcc", c_dir, obs, tmp_path, "default", base)
    _, avx2 = bits("gcc", planted, obs, tmp_path, "avx2", [*base, DISPATCH, "-DHC_X86_FORCE_LEVEL=1"])
    _, sse2 = bits("gcc", planted, obs, tmp_path, "sse2", [*base, DISPATCH, "-DHC_X86_FORCE_LEVEL=0"])
    assert avx2 != ref and sse2 == ref


def test_the_macro_changes_nothing_where_it_does_not_apply(tmp_path):
    """Cortex-M4F: the same object with and without the macro. x86-64 without the macro: no
    clone in the object and no CPU-feature read; with it, the three clones and libgcc's
    __cpu_model."""
    c_dir = tmp_path / "c"
    c_dir.mkdir()
    cgen.write_c(make_policy(hidden=(64, 64)), c_dir)
    unit = tmp_path / "unit.c"
    unit.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n')
    m4f = ["-std=c99", "-Os", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16",
           "-ffp-contract=off", *WARNINGS, "-c", "-I", str(c_dir)]
    objects = []
    for flags in ([], [DISPATCH]):
        obj = tmp_path / f"m4f{len(objects)}.o"
        compile_c("arm-none-eabi-gcc", unit, obj, [*m4f, *flags])
        objects.append(subprocess.run(["arm-none-eabi-objdump", "-d", "-s", str(obj)], capture_output=True,
                                      text=True, check=True).stdout.split("\n", 2)[2])
    assert objects[0] == objects[1]
    for flags, clones in (([], False), ([DISPATCH], True)):
        obj = tmp_path / "x86.o"
        compile_c("gcc", unit, obj, ["-std=c99", "-O2", *WARNINGS, "-c", "-I", str(c_dir), *flags])
        syms = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
        assert ("hc_policy_gate_layers_avx512" in syms) == clones
        assert ("__cpu_model" in syms) == clones


@pytest.mark.parametrize("shape", ["1-action-1-hidden", "6-actions-3-hidden-dG1"])
@pytest.mark.parametrize("compiler", COMPILERS)
def test_dispatch_build_is_warning_free(tmp_path, compiler, shape):
    """test_c_build's warnings with the macro (-Werror), C99 and C11, -O0 to -O3 and -Os."""
    dims, name = SHAPES[shape]
    main = write_main(tmp_path, make_policy(**dims), name)
    for std, opt in (("c99", "-O0"), ("c99", "-O2"), ("c11", "-O3"), ("c11", "-Os")):
        compile_c(compiler, main, tmp_path / "main.o", [f"-std={std}", opt, *WARNINGS, "-c",
                                                        f"-D{name.upper()}_X86_DISPATCH"])


@pytest.mark.parametrize("compiler", ["g++", "clang++"])
def test_dispatch_build_compiles_as_cplusplus(tmp_path, compiler):
    main = write_main(tmp_path, make_policy(hidden=(40,)), "hc_policy")
    for std in ("c++11", "c++17"):
        compile_c(compiler, main, tmp_path / "main.o", ["-x", "c++", f"-std={std}", "-O2", "-Wall", "-Wextra",
                                                        "-Werror", "-pedantic", "-c", DISPATCH])
