"""The generated C, run on emulated Cortex-M4F, M3 and M0 (qemu-system-arm, bare metal), returns
what the host build of the same header returns: the same k and the same action bits (or, for a
newlib-vs-glibc tanhf ulp, an action within cortex_m_vectors.action_tolerance).

The firmware is built and run as the product builds and runs it (hcexport.targets.firmware:
the board's flags, the strict warnings, c_runtime/firmware/startup.c and hc_measure.c, the memory
map of templates/firmware/link.ld.j2, qemu-system-arm with a time limit); where the product's
own firmware project (``hcexport firmware``) does what a test needs, the test runs that project.
c_runtime/tests/cortex_m/ holds only the test mains that compare with the host (selftest_main.c)
or measure more than the product (stack_main.c). The firmware talks to the host through
semihosting, so no UART model is needed. qemu-system-arm and arm-none-eabi-gcc come from
Debian's qemu-system-arm and gcc-arm-none-eabi (with libnewlib-arm-none-eabi for libm),
installed by scripts/setup.sh --dev.
"""

from __future__ import annotations

import re
import shutil

import cortex_m_vectors as selftest
import pytest

from hcexport import trusted
from hcexport.commands.compile import compile_file
from hcexport.commands.firmware import run_project
from hcexport.targets.firmware import build as fw
from hcexport.targets.firmware.boards import BOARDS
from hcexport.targets.firmware.project import Project

from conftest import REPO

FIRMWARE = REPO / "c_runtime" / "tests" / "cortex_m"
PRODUCT_FIRMWARE = REPO / "c_runtime" / "firmware"
STARTUP = PRODUCT_FIRMWARE / "startup.c"
MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
# cpu -> (QEMU machine, compiler flags): the product's boards (hcexport.targets.firmware.boards).
TARGETS = {cpu: (machine, list(BOARDS[machine].cflags))
           for cpu, machine in (("cortex-m4f", "mps2-an386"), ("cortex-m3", "mps2-an385"), ("cortex-m0", "microbit"))}
M4F_INSNS_PER_CALL = 17_170
"""Emulated Cortex-M4F instructions per hc_policy_act of the bundled cartpole, averaged over the 202
vectors (8 of them non-finite, which return early), as the README quotes it: 35,600 with the axpy
dense kernel, 17,170 since the register-blocked one (16 accumulators in s-registers)."""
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
    """A test main with the product's build (targets.firmware.build.build_elf: the board's flags,
    the strict warnings, startup.c, the board's memory map), -O2 unless ``extra`` says otherwise,
    and hc_measure.c (with the board's timer flags) for the mains that use it."""
    board = BOARDS[TARGETS[cpu][0]]
    sources = [FIRMWARE / main]
    if "hc_measure.h" in (FIRMWARE / main).read_text():
        sources.append(PRODUCT_FIRMWARE / "hc_measure.c")
    fw.build_elf(board, sources, [art, vec, PRODUCT_FIRMWARE], elf, "-O2", (*board.timer_defines, *extra))


def emulate(cpu: str, elf, extra=()) -> tuple[int, str]:
    """(exit status, semihosting output) of targets.firmware.build.run_qemu; ``extra`` may ask
    for "-icount", "shift=0" (the only qemu flag the tests add)."""
    return fw.run_qemu(BOARDS[TARGETS[cpu][0]], elf, timeout_s=20, icount="-icount" in extra)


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


def product_project(art, folder, cpu: str, opt: str = "-Os") -> dict:
    """The firmware project ``hcexport firmware ART --board B --run`` writes and runs, from the
    checked artifact (hcexport.commands.firmware.run_project): its report."""
    t = trusted.open_artifact(art)
    folder.mkdir()
    for name, data in Project(t.policy, t.files, t.c_name, BOARDS[TARGETS[cpu][0]], opt).files().items():
        (folder / name).write_bytes(data)
    return run_project(folder, BOARDS[TARGETS[cpu][0]], t.c_name, timeout_s=60)


@pytest.mark.parametrize("cpu", ["cortex-m4f", "cortex-m0"])
def test_shipped_selftest_header_passes_on_target(vectors, tmp_path, cpu):
    """hc_policy_selftest.h from the artifact, run on the target at start-up by the product's
    firmware (templates/firmware/main.c.j2), with the tables' CRC-32 checked."""
    art, _, _ = vectors
    report = product_project(art, tmp_path / "project", cpu)
    assert report["selftest"] == {"failed": 0, "vectors": 32, "first_failure": None}, report
    assert report["crc32"]["match"] and report["qemu_exit_status"] == 0 and report["pass"], report


def test_linked_m4f_firmware_takes_no_ram_with_the_builtin_tanh(vectors, tmp_path):
    """The product firmware's RAM less its baseline's (the same main.c without the controller)
    is the controller's and what it pulls from the C library: 0 with hc_tanhf; with --tanh libm,
    newlib's tanhf pulls in errno's impure data, which shows the measurement can see it."""
    art, _, _ = vectors
    libm = tmp_path / "libm"
    compile_file(MODEL, libm, tanh="libm")
    ram = {}
    for name, folder in (("builtin", art), ("libm", libm)):
        report = product_project(folder, tmp_path / f"{name}-project", "cortex-m4f")
        assert report["pass"], report
        ram[name] = report["ram"]["controller"]
        symbols = fw.symbol_sizes(tmp_path / f"{name}-project" / "firmware.elf")
        assert ("__errno" in symbols) == (name == "libm")
    assert ram["builtin"] == 0 and ram["libm"] > 0, ram


STACK = re.compile(r"stack: act (\d+), explain (\d+), selftest (\d+), out_of_range (-?\d+)")


@pytest.mark.parametrize("cpu", ["cortex-m4f", "cortex-m0"])
def test_stack_painting_measures_each_call(vectors, tmp_path, cpu):
    """stack_main.c paints the stack with the product's hc_stack_peak and reports each call's
    peak (benchmarks/bench_cortex_m.py prints them for both tanh choices and -Os/-O2); here only
    that the figures are real: act holds the two 256-byte scratch buffers, explain and the
    self-test go deeper."""
    art, vec, _ = vectors
    elf = tmp_path / "stack.elf"
    build(cpu, art, vec, elf, main="stack_main.c")
    rc, out = emulate(cpu, elf)
    m = STACK.search(out)
    assert rc == 0 and m, out
    act, explain, selftest, oor = map(int, m.groups())
    assert 512 < act <= explain < selftest and 0 < oor < 128
