"""The generated C, run on emulated Cortex-M4F, M3 and M0 (qemu-system-arm, bare metal), returns
what the host build of the same header returns: the same k and the same action bits (or, for a
newlib-vs-glibc tanhf ulp, an action within cortex_m_vectors.action_tolerance).

c_runtime/tests/cortex_m/ holds the test firmware (linker script, mains), c_runtime/firmware/ the start-up; it
talks to the host through semihosting, so no UART model is needed. qemu-system-arm and
arm-none-eabi-gcc come from Debian's qemu-system-arm and gcc-arm-none-eabi (with
libnewlib-arm-none-eabi for libm), installed by scripts/setup.sh --dev.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import cortex_m_vectors as selftest
import pytest

from hcexport.commands.compile import compile_file

from conftest import REPO, WARNINGS

FIRMWARE = REPO / "c_runtime" / "tests" / "cortex_m"
STARTUP = REPO / "c_runtime" / "firmware" / "startup.c"
MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
# cpu -> (QEMU machine, compiler flags). All three boards have code at 0 and RAM at 0x20000000.
TARGETS = {
    "cortex-m4f": ("mps2-an386", ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]),
    "cortex-m3": ("mps2-an385", ["-mcpu=cortex-m3", "-mthumb"]),
    "cortex-m0": ("microbit", ["-mcpu=cortex-m0", "-mthumb"]),
}
M4F_INSNS_PER_CALL = 35_600
"""Emulated Cortex-M4F instructions per hc_policy_act of the bundled cartpole, averaged over the 202
vectors (8 of them non-finite, which return early), as the README quotes it."""
SUMMARY = re.compile(r"selftest: (\d+) passed, (\d+) failed, (\d+) bit-exact")
TICKS = re.compile(r"selftest: (\d+) calls took (\d+) systick ticks")
# MPS2's SysTick runs at the 25 MHz system clock; under -icount shift=0 one instruction is 1 ns.
INSNS_PER_MPS2_TICK = 40


def tool(name: str) -> str:
    path = shutil.which(name)
    assert path, f"{name} missing: run scripts/setup.sh --dev"
    return path


@pytest.fixture(scope="module")
def vectors(tmp_path_factory):
    """(artifact dir, vectors dir, N): the bundled controller and ~200 host-checked vectors."""
    root = tmp_path_factory.mktemp("cortex_m")
    art = root / "art"
    compile_file(MODEL, art)
    (root / "vec").mkdir()
    n = selftest.write_vectors(art, selftest.default_observations(MODEL), root / "vec" / "vectors.h",
                               build_dir=root / "host")
    return art, root / "vec", n


def build(cpu: str, art, vec, elf, extra=(), main: str = "selftest_main.c") -> None:
    gcc = tool("arm-none-eabi-gcc")
    cmd = [gcc, *TARGETS[cpu][1], "-std=c99", "-O2", "-ffp-contract=off", *WARNINGS, *extra,
           "-ffunction-sections", "-fdata-sections", "-nostartfiles", "-T", str(FIRMWARE / "link.ld"),
           "-Wl,--gc-sections", "-I", str(art), "-I", str(vec),
           str(STARTUP), str(FIRMWARE / main), "-lm", "-lc", "-lgcc", "-o", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def emulate(cpu: str, elf, extra=()) -> tuple[int, str]:
    """(exit status, semihosting output): QEMU prints semihosting text on stderr."""
    cmd = [tool("qemu-system-arm"), "-M", TARGETS[cpu][0], "-nodefaults", "-display", "none", "-monitor", "none",
           "-serial", "null", "-semihosting-config", "enable=on,target=native", *extra, "-kernel", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    return proc.returncode, proc.stdout + proc.stderr


@pytest.mark.parametrize("cpu", TARGETS)
def test_emulated_target_matches_host(vectors, tmp_path, cpu):
    art, vec, n = vectors
    elf = tmp_path / f"selftest-{cpu}.elf"
    timed = cpu == "cortex-m4f"  # SysTick's clock is known on MPS2 only
    build(cpu, art, vec, elf, ["-DHC_SELFTEST_SYSTICK"] if timed else [])
    rc, out = emulate(cpu, elf, ["-icount", "shift=0"] if timed else [])
    m = SUMMARY.search(out)
    assert m, f"no summary line from the emulated {cpu}: {out}"
    passed, failed, exact = map(int, m.groups())
    assert (passed, failed, rc) == (n, 0, 0), out
    assert exact == n, f"{n - exact} of {n} vectors are not bit-identical to the host build: {out}"
    if timed:
        t = TICKS.search(out)
        assert t, out
        insns_per_call = int(t.group(2)) * INSNS_PER_MPS2_TICK / int(t.group(1))
        # The README quotes this figure; QEMU's -icount makes it deterministic for one build.
        assert abs(insns_per_call - M4F_INSNS_PER_CALL) <= 0.02 * M4F_INSNS_PER_CALL, insns_per_call


def flip_coefficient_sign(header, k: int, feature: int) -> None:
    """Negate hc_policy_coefficients[k][0][feature] in a generated header (in the hexadecimal
    tables, the ones C reads; C++11/14 read a decimal copy)."""
    text = header.read_text(encoding="ascii")
    implementation = text.index("#ifdef HC_POLICY_IMPLEMENTATION")
    c_tables = text.index("\n#else\n", text.index("#if defined(__cplusplus) && __cplusplus < 201703L", implementation))
    start = text.index("const float hc_policy_coefficients[", c_tables)
    end = text.index("};", start)
    literals = list(re.finditer(r"-?0x1\.[0-9a-f]*p[-+]\d+f|-?0\.0f", text[start:end]))
    obs_dim = int(re.search(r"#define HC_POLICY_OBS_DIM (\d+)", text).group(1))
    lit = literals[k * obs_dim + feature]  # act_dim is 1 for cartpole
    assert lit.group(0) not in ("0.0f", "-0.0f")
    flipped = lit.group(0)[1:] if lit.group(0).startswith("-") else "-" + lit.group(0)
    a, b = start + lit.start(), start + lit.end()
    header.write_text(text[:a] + flipped + text[b:], encoding="ascii")


def test_planted_coefficient_fault_is_caught_on_target(vectors, tmp_path):
    art, vec, n = vectors
    bad = tmp_path / "art"
    shutil.copytree(art, bad)
    k0 = int(re.search(r"hc_selftest_k\[\d+\] = \{\s*(-?\d+)", (vec / "vectors.h").read_text()).group(1))
    flip_coefficient_sign(bad / "hc_policy.h", k0, 1)  # pole_angle_cos: |obs| ~ 1 in the episode
    elf = tmp_path / "bad.elf"
    build("cortex-m4f", bad, vec, elf)
    rc, out = emulate("cortex-m4f", elf)
    m = SUMMARY.search(out)
    assert m, out
    passed, failed, _ = map(int, m.groups())
    assert rc != 0 and failed > 0 and passed + failed == n, out
    assert out.count("mismatch: vector") >= failed


ONDEVICE = re.compile(r"ondevice: (\d+) failed, first (-?\d+)")


@pytest.mark.parametrize("cpu", ["cortex-m4f", "cortex-m0"])
def test_shipped_selftest_header_passes_on_target(vectors, tmp_path, cpu):
    """hc_policy_selftest.h from the artifact, run on the target as firmware would at start-up."""
    art, vec, _ = vectors
    elf = tmp_path / f"ondevice-{cpu}.elf"
    build(cpu, art, vec, elf, main="ondevice_main.c")
    rc, out = emulate(cpu, elf)
    m = ONDEVICE.search(out)
    assert m and (int(m.group(1)), int(m.group(2)), rc) == (0, -1, 0), out


def ram_bytes(elf) -> int:
    """.data + .bss of a linked firmware (arm-none-eabi-size -A)."""
    out = subprocess.run([tool("arm-none-eabi-size"), "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    return sum(int(m.group(1)) for m in re.finditer(r"^\.(?:data|bss)\s+(\d+)", out, re.M))


def test_linked_m4f_firmware_takes_no_ram_with_the_builtin_tanh(vectors, tmp_path):
    """ondevice_main.c has no variables of its own, so the linked firmware's .data + .bss is the
    controller's and the C library's: 0 with hc_tanhf; with --tanh libm, newlib's tanhf pulls in
    errno's impure_data (1,072 B here), which shows the measurement can see it."""
    art, vec, _ = vectors
    libm = tmp_path / "libm"
    compile_file(MODEL, libm, tanh="libm")
    sizes = {}
    for name, folder in (("builtin", art), ("libm", libm)):
        elf = tmp_path / f"{name}.elf"
        build("cortex-m4f", folder, vec, elf, extra=["-Os"], main="ondevice_main.c")
        rc, out = emulate("cortex-m4f", elf)
        assert rc == 0 and "ondevice: 0 failed" in out, out
        sizes[name] = ram_bytes(elf)
        symbols = subprocess.run([tool("arm-none-eabi-nm"), str(elf)], capture_output=True, text=True).stdout
        assert ("__errno" in symbols) == (name == "libm")
    assert sizes["builtin"] == 0 and sizes["libm"] > 0, sizes


STACK = re.compile(r"stack: act (\d+), explain (\d+), selftest (\d+), out_of_range (-?\d+)")


@pytest.mark.parametrize("cpu", ["cortex-m4f", "cortex-m0"])
def test_stack_painting_measures_each_call(vectors, tmp_path, cpu):
    """stack_main.c paints the stack and reports each call's peak (benchmarks/bench_cortex_m.py
    prints them for both tanh choices and -Os/-O2); here only that the figures are real: act
    holds the two 256-byte scratch buffers, explain and the self-test go deeper."""
    art, vec, _ = vectors
    elf = tmp_path / "stack.elf"
    build(cpu, art, vec, elf, main="stack_main.c")
    rc, out = emulate(cpu, elf)
    m = STACK.search(out)
    assert rc == 0 and m, out
    act, explain, selftest, oor = map(int, m.groups())
    assert 512 < act <= explain < selftest and 0 < oor < 128
