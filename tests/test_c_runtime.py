"""c_runtime/tests/test_hc_runtime.c, built and run with gcc and clang.

With the project's warnings at -O0 and -O2, and under -ffast-math and -Ofast, where the
bit-test non-finite checks must still hold (the checks that depend on IEEE sums are skipped
there by the C file itself, via __FAST_MATH__).
"""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest
from test_cgen import COMPILERS, compile_c, run_exe

from hcexport.targets.c import generate as cgen

from conftest import WARNINGS

TEST_C = cgen.c_runtime_dir() / "tests" / "test_hc_runtime.c"



@pytest.mark.parametrize("flags", [["-O0"], ["-O2"], ["-O2", "-ffast-math"], ["-Ofast"]], ids=" ".join)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_runtime_unit_tests(tmp_path, compiler, flags):
    exe = tmp_path / "test_hc_runtime"
    compile_c(compiler, TEST_C, exe, ["-std=c99", *flags, *WARNINGS])
    out = run_exe(exe)
    m = re.search(r"(\d+) checks, (\d+) failed", out)
    # 69 checks; under -ffast-math the 4 that depend on IEEE sums and signed zeros are skipped (see TEST_C).
    fast = "-ffast-math" in flags or "-Ofast" in flags
    assert m and int(m.group(2)) == 0 and int(m.group(1)) == (65 if fast else 69), out


def test_runtime_header_is_plain_c99():
    text = (cgen.c_runtime_dir() / "hc_runtime.h").read_text(encoding="ascii")
    code = re.sub(r"/\*.*?\*/", "", text, flags=re.DOTALL)
    assert re.findall(r"^\s*#\s*include\s*(.*)$", code, re.MULTILINE) == ["<stdint.h>", "<stddef.h>"]  # freestanding
    functions = re.findall(r"^HC_INLINE\s+\w+\s+(\w+)\(", code, re.MULTILINE)
    assert functions and all(f.startswith("hc_") for f in functions)
    assert "double" not in code and "tanh(" not in code and "malloc" not in code


# -- the register-blocked dense kernel against the axpy kernel it replaced, bit for bit --------

DENSE_MAIN = cgen.c_runtime_dir() / "tests" / "dense_bits_main.c"
GATE_MAIN = cgen.c_runtime_dir() / "tests" / "gate_bits_main.c"
# the host's default vector width, AVX2, AVX-512 (where -march=native has it: 64-byte vectors),
# 32-byte vectors with 32 registers, and scalar accumulators (the Cortex-M path), each with the
# host's compilers
KERNEL_BUILDS = [["-O2"], ["-O2", "-mavx2"], ["-O3", "-march=native"],
                 ["-O3", "-march=native", "-DHC_VECTOR_BYTES=32"], ["-O2", "-DHC_VECTOR_BYTES=0"],
                 ["-O2", "-DHC_NACC=2", "-DHC_VECTOR_BYTES=16"]]


def hostile_inputs(n: int, dim: int, seed: int) -> np.ndarray:
    """float32 [n, dim]: mostly normal with scale 2, and rows holding a NaN, +-Inf, huge values
    (1e30 to FLT_MAX, which overflow the sums), subnormals and signed zeros."""
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((n, dim)) * 2.0).astype(np.float32)
    rows = rng.permutation(n)
    specials = [np.nan, np.inf, -np.inf]
    for r in rows[: n // 20]:  # 5 %: one non-finite element, anywhere
        x[r, rng.integers(dim)] = specials[rng.integers(3)]
    for r in rows[n // 20: n // 10]:  # 5 %: huge elements
        idx = rng.integers(dim, size=max(1, dim // 4))
        x[r, idx] = (rng.choice([-1.0, 1.0], size=idx.size) * 10.0 ** rng.uniform(30, 38.5, idx.size)).clip(
            -3.4e38, 3.4e38).astype(np.float32)
    for r in rows[n // 10: n // 10 + n // 50]:  # 2 %: subnormals and signed zeros
        x[r] = rng.choice(np.array([0.0, -0.0, 1e-45, -1e-40, 1e-39], np.float32), size=dim)
    return x


@pytest.mark.parametrize("flags", KERNEL_BUILDS, ids=" ".join)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_blocked_dense_is_bit_identical_to_the_axpy_kernel(tmp_path, compiler, flags):
    """Widths 1, 3, 5, 63, 64, 65, 144 and 272 (tails shorter than a vector, than a panel,
    whole panels and one past; partial and full blocks of 64-byte vectors), at compile-time
    sizes, with and without ReLU, 2,000 inputs each."""
    rng = np.random.default_rng(5)
    for out_dim in (1, 3, 5, 63, 64, 65, 144, 272):
        for in_dim, relu in ((37, 1), (5, 0)):
            w = rng.standard_normal((out_dim, in_dim)).astype(np.float32)
            w[rng.random(w.shape) < 0.05] = 0.0
            b = rng.standard_normal(out_dim).astype(np.float32)
            data = tmp_path / "layer.bin"
            data.write_bytes(np.ascontiguousarray(w.T).tobytes() + cgen.panel_layout(w).tobytes() + b.tobytes()
                             + hostile_inputs(2000, in_dim, out_dim).tobytes())
            exe = tmp_path / f"dense_{in_dim}_{out_dim}"
            compile_c(compiler, DENSE_MAIN, exe, ["-std=c99", *flags, "-ffp-contract=off", *WARNINGS,
                                                  f"-DIN_DIM={in_dim}", f"-DOUT_DIM={out_dim}", f"-DRELU={relu}"])
            out = run_exe_args(exe, [str(data)])
            assert "2000 inputs, 0 differ" in out, (in_dim, out_dim, out)


def test_a_kernel_summing_in_another_order_fails_the_bit_test(tmp_path):
    """Planted: the same kernel with its inputs summed last to first must be caught."""
    rng = np.random.default_rng(6)
    w = rng.standard_normal((64, 37)).astype(np.float32)
    b = rng.standard_normal(64).astype(np.float32)
    data = tmp_path / "layer.bin"
    data.write_bytes(np.ascontiguousarray(w.T).tobytes() + cgen.panel_layout(w).tobytes() + b.tobytes()
                     + hostile_inputs(2000, 37, 0).tobytes())
    for plant, expect_fail in (("", False), ("-DPLANT_REVERSED_INPUTS", True), ("-DPLANT_BIAS_LAST", True)):
        exe = tmp_path / f"dense{plant}"
        compile_c("gcc", DENSE_MAIN, exe, ["-std=c99", "-O2", "-ffp-contract=off", *WARNINGS, "-DIN_DIM=37",
                                           "-DOUT_DIM=64", "-DRELU=0", *([plant] if plant else [])])
        proc = subprocess.run([str(exe), str(data)], capture_output=True, text=True, timeout=60, check=False)
        m = re.search(r"(\d+) inputs, (\d+) differ", proc.stdout)
        assert m and int(m.group(1)) == 2000, proc.stdout
        assert (proc.returncode != 0 and int(m.group(2)) > 0) == expect_fail, (plant, proc.stdout)


GATES = {"cartpole": None, "random_256": dict(obs_dim=24, act_dim=1, num_subpolicies=64, gate_hidden=(256, 256),
                                              seed=11)}


@pytest.mark.parametrize("flags", [["-O2"], ["-O3", "-march=native"]], ids=" ".join)
@pytest.mark.parametrize("gate", GATES)
def test_generated_gate_is_bit_identical_to_the_axpy_kernel(tmp_path, gate, flags):
    """10^5 observations (5 % with a NaN or an Inf, 5 % with huge values): the header's tables
    through hc_dense, and its hc_policy_logits, against the reference kernel over W^T."""
    from hcexport.formats import checkpoint
    from hcexport.formats.checkpoint import to_policy

    from conftest import REPO
    from factories import random_checkpoint

    spec = GATES[gate]
    path = REPO / "examples" / "cartpole_swingup_hc8.pt" if spec is None else random_checkpoint(tmp_path / "g.pt",
                                                                                                **spec)
    policy = to_policy(checkpoint.load(path))
    assert len(policy.gate) == 3 and policy.gate[0].out_dim == policy.gate[1].out_dim
    art = tmp_path / "c"
    art.mkdir()
    cgen.write_c(policy, art)
    data = tmp_path / "gate.bin"
    data.write_bytes(b"".join(np.ascontiguousarray(layer.weight.T, np.float32).tobytes() for layer in policy.gate)
                     + hostile_inputs(100_000, policy.obs_dim, 1).tobytes())
    exe = tmp_path / "gate"
    compile_c("gcc", GATE_MAIN, exe, ["-std=c99", *flags, "-ffp-contract=off", *WARNINGS, "-I", str(art),
                                        f"-DHIDDEN={policy.gate[0].out_dim}"])
    out = run_exe_args(exe, [str(data)])
    m = re.search(r"(\d+) observations \((\d+) non-finite\), (\d+) differ", out)
    assert m and int(m.group(1)) == 100_000 and int(m.group(2)) >= 4_000 and int(m.group(3)) == 0, out


def run_exe_args(exe, args: list[str]) -> str:
    proc = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, f"{exe.name} exited {proc.returncode}:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
    return proc.stdout
