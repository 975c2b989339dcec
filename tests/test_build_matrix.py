"""The same bits from every build (issue 25): the bundled cartpole's header, built the ways users
build it, gives hcexport's own build's bits for every output of NAME_act, NAME_logits,
NAME_act_subpolicy (every k) and NAME_explain, on 10,000 observations drawn in the training
ranges (and the self-test's vectors, non-finite and huge rows), and passes the self-test, which
pins the action and logit bits of its own vectors.

* the host: {gcc, clang} x {c99, gnu99, gnu11} x {-ffp-contract=off, fast} x {-O0, -O2, -Os,
  -O3 -march=native} (48 builds, this machine has AVX-512 and FMA), and g++/clang++ -std=c++11
  and c++17, and -mfma alone: compiled once each, in a thread pool, and compared word for word
  with hcexport's build (c_runtime/tests/matrix_main.c, -std=c99 -O2 -ffp-contract=off, which is
  itself compared with CPolicy, the shared library verify loads, and with the numpy replay the
  self-test's expected bits come from);
* Cortex-M4F (qemu mps2-an386) with arm-none-eabi-gcc and what a CMake project passes: the
  core's flags, no -std or -std=gnu99, no -O (CMake's empty build type), -O2, -Os, -O3 (its
  RelWithDebInfo, MinSizeRel and Release), never -ffp-contract: the outputs folded into a CRC-32
  on the target and compared with the host's;
* AArch64 (aarch64-linux-gnu-gcc, static, qemu-aarch64-static: NEON) and RISC-V rv32imafc and
  rv32imac (riscv64-unknown-elf-gcc with picolibc, qemu-system-riscv32 virt) with the same
  CMake-like flags; skipped, saying which Debian packages to install, where the tools are missing;
* freestanding: clang --target=thumbv7em-none-eabihf -ffreestanding -nostdlib (no libc sysroot),
  linked with nothing but libgcc and run on the same board, and gcc -ffreestanding -nostdlib on
  the host with its own _start, run as a Linux program.

Planted, each check fails: the kernels without their barrier, built for the host in GNU mode
with -march=native and for the M4F, AArch64 and rv32imafc with CMake's defaults, give other bits
and fail the self-test naming the vector; the --tanh libm header does not build freestanding.

Through the artifact's CMake target (add_subdirectory, hcexport::hc_policy, CMake's flags for an
empty build type, Release and MinSizeRel, gcc and clang), matrix_main.c gives the same words for the
float32 and the int8 artifact; planted without the barrier, with -march=native in CMAKE_C_FLAGS, it
does not.

The int8 header (issue 25, item 4), with the same matrix_main.c, written for the float header:
hcexport's flags, a subset of HOST (all of it with HCEXPORT_INT8_FULL_MATRIX=1) and the M4F with
CMake's defaults; every build passes the int8 self-test (the integer bits of its vectors) and
gives numpy-int8's words (``int8_words``: the float API over hcexport.quant.scheme). Planted in
the int8 C, each fails the self-test naming the vector: SRDHM's negative nudge, RDBP's tie rule,
the tanh interpolation's rounding, one gate weight off by one.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from hcexport import trusted
from hcexport.commands.compile import compile_file
from hcexport.targets.c import generate as cgen
from hcexport.targets.c import selftest_header as ondevice
from hcexport.targets.c.build import CPolicy
from hcexport.targets.firmware import build as fw
from hcexport.targets.firmware.boards import BOARDS

from conftest import REPO, WARNINGS

MAIN = REPO / "c_runtime" / "tests" / "matrix_main.c"
MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
N_RANGES = 10_000
OWN = ["gcc", "-std=c99", "-O2", "-ffp-contract=off"]
"""hcexport's own flags (targets/c/build.BASE_FLAGS, less those of a shared library)."""
OPT = {"O0": ["-O0"], "O2": ["-O2"], "Os": ["-Os"], "O3-native": ["-O3", "-march=native"]}
HOST = {f"{cc} {std} contract={fc} {o}": [cc, f"-std={std}", f"-ffp-contract={fc}", *flags]
        for cc in ("gcc", "clang") for std in ("c99", "gnu99", "gnu11") for fc in ("off", "fast")
        for o, flags in OPT.items()}
HOST.update({f"{cc} {std} O2-native": [cc, f"-std={std}", "-x", "c++", "-O2", "-march=native"]
             for cc in ("g++", "clang++") for std in ("c++11", "c++17")})
HOST.update({f"{cc} gnu99 O2 -mfma": [cc, "-std=gnu99", "-O2", "-mfma"] for cc in ("gcc", "clang")})
M4F = BOARDS["mps2-an386"]
M4F_BUILDS = {f"{std or 'no -std'} {opt or 'no -O'}": [*([f"-std={std}"] if std else []), *([opt] if opt else [])]
              for std in ("", "gnu99") for opt in ("", "-O2", "-Os", "-O3")}
"""arm-none-eabi-gcc as a CMake project calls it: the board's core flags and these, nothing else."""
SUBSAMPLE = 10
"""Table builds (the targets) run act_subpolicy and explain on every 10th observation (act and
logits on all): a -O0 Cortex-M4F build runs about 300,000 emulated instructions a step."""
SMALL = np.r_[0:1_000, N_RANGES:N_RANGES + ondevice.COUNT + 6]
"""The rows of table-small/: the first 1,000 observations and every special one, for the soft-float
RISC-V build (its floats in libgcc take 12 s for the 10,038 rows under qemu)."""
SELFTEST = re.compile(r"selftest (-?\d+) (-?\d+) (\w+) (-?\d+) ([0-9a-f]{8}) ([0-9a-f]{8})")
MATRIX = re.compile(r"matrix (\d+) ([0-9a-f]{8})")


def tool(name: str) -> str:
    path = shutil.which(name)
    assert path, f"{name} missing: run scripts/setup.sh --dev"
    return path


def record_words(policy) -> tuple[int, int]:
    """(words a record of matrix_main.c holds, of which act and logits take the first)."""
    a, d, n = policy.act_dim, policy.num_subpolicies, policy.obs_dim
    head = (1 + a) + (1 + d)
    return head + d * (1 + a) + (3 + 3 * a + a * n), head


def observations(policy) -> np.ndarray:
    """10,000 in the training ranges, then the self-test's vectors, non-finite and huge rows."""
    rng = np.random.default_rng(25)
    r = policy.ranges
    inside = np.clip(rng.uniform(r.min.astype(np.float64), r.max.astype(np.float64),
                                 (N_RANGES, policy.obs_dim)).astype(np.float32), r.min, r.max)
    special = np.zeros((6, policy.obs_dim), np.float32)
    special[0, 0], special[1, -1], special[2, 1] = np.nan, np.inf, -np.inf
    special[3], special[4], special[5] = 1e38, -1e38, 3e38
    return np.concatenate([inside, ondevice.vectors(policy)[0], special]).astype(np.float32)


CXX_WARNINGS = [w for w in WARNINGS if w not in ("-Wstrict-prototypes", "-Wmissing-prototypes")]  # C only


def compile_main(cmd: list[str], art: Path, exe: Path, extra=()) -> subprocess.CompletedProcess:
    """matrix_main.c built with ``cmd`` and every warning an error."""
    warnings = CXX_WARNINGS if "c++" in cmd else WARNINGS
    return subprocess.run([*cmd, *warnings, *extra, "-I", str(art), str(MAIN), "-o", str(exe)],
                          capture_output=True, text=True, timeout=300)


def run_hosted(exe: Path, obs_file: Path, out: Path) -> tuple[re.Match, np.ndarray]:
    proc = subprocess.run([str(exe), str(obs_file), str(out)], capture_output=True, text=True, timeout=120)
    m = SELFTEST.search(proc.stdout)
    assert m and proc.returncode == (1 if int(m.group(1)) else 0), (proc.returncode, proc.stdout, proc.stderr)
    return m, np.fromfile(out, "<u4")


def first_difference(words: np.ndarray, ref: np.ndarray, policy, obs: np.ndarray) -> str:
    """Which observation and output differ first, with both bit patterns."""
    per, _ = record_words(policy)
    if words.shape != ref.shape:
        return f"{words.size} words, expected {ref.size}"
    i = int(np.nonzero(words != ref)[0][0])
    a, d = policy.act_dim, policy.num_subpolicies
    row, at = divmod(i, per)
    names = (["act k"] + [f"action[{j}]" for j in range(a)] + ["logits k"] + [f"logit[{j}]" for j in range(d)]
             + [f"subpolicy {k} {w}" for k in range(d) for w in ["code", *(f"action[{j}]" for j in range(a))]]
             + ["explain k", "runner_up", "margin"] + [f"{f}[{j}]" for f in ("pre", "bias") for j in range(a)]
             + [f"contribution[{j}]" for j in range(a * policy.obs_dim)] + [f"explain action[{j}]" for j in range(a)])
    return (f"observation {row} ({obs[row].tolist()}), {names[at]}: 0x{int(words[i]):08x}, hcexport's build "
            f"0x{int(ref[i]):08x}; {int((words != ref).sum())} words differ")


def float_words(policy) -> np.ndarray:
    """bool [record_words]: which words of a record are floats (the others are codes)."""
    a, d, n = policy.act_dim, policy.num_subpolicies, policy.obs_dim
    code = [True] + [False] * a + [True] + [False] * d + ([True] + [False] * a) * d + [True, True]
    return ~np.array(code + [False] * (1 + 3 * a + a * n))


def canonical_nans(words: np.ndarray, policy) -> np.ndarray:
    """The words with every NaN float as 0x7fc00000: a NaN the arithmetic makes (inf - inf in the
    logits of huge inputs) has the core's sign and payload, x86's 0xffc00000, Arm's 0x7fc00000."""
    per, _ = record_words(policy)
    rows = words.reshape(-1, per)
    nan = float_words(policy)[None] & ((rows & 0x7FFFFFFF) > 0x7F800000)
    return np.where(nan, np.uint32(0x7FC00000), rows).ravel()


def subsampled_crc(ref: np.ndarray, policy) -> int:
    """zlib.crc32 of the words a table build (matrix_main.c, HC_MATRIX_FULL_EVERY) folds in, a NaN
    (made by the arithmetic, whose sign and payload are the core's) as 0x7fc00000."""
    per, head = record_words(policy)
    rows = canonical_nans(ref, policy).reshape(-1, per)
    keep = np.ones(rows.shape, bool)
    keep[np.arange(len(rows)) % SUBSAMPLE != 0, head:] = False
    return zlib.crc32(rows[keep].astype("<u4").tobytes())


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(policy, artifact, work folder, observations, their file, hcexport's build's words)."""
    work = tmp_path_factory.mktemp("matrix")
    art = work / "art"
    compile_file(MODEL, art)
    policy = trusted.open_artifact(art).policy
    obs = observations(policy)
    obs_file = work / "obs.bin"
    obs_file.write_bytes(obs.tobytes())
    proc = compile_main(OWN, art, work / "own")
    assert proc.returncode == 0, proc.stderr
    m, ref = run_hosted(work / "own", obs_file, work / "own.bin")
    assert int(m.group(1)) == 0, m.group(0)
    for folder, rows in (("table", obs), ("table-small", obs[SMALL])):
        text = "\n".join("    {" + ", ".join(cgen.c_value_literal(v) for v in row) + "}," for row in rows)
        (work / folder).mkdir()
        (work / folder / "matrix_obs.h").write_text(
            f"#define HC_MATRIX_N {len(rows)}\n#define HC_MATRIX_FULL_EVERY {SUBSAMPLE}\n"
            f"static const float hc_matrix_obs[{len(rows)}][{policy.obs_dim}] = {{\n{text}\n}};\n")
    return policy, art, work, obs, obs_file, ref


def test_hcexports_build_is_cpolicy_and_the_selftests_replay(setup, tmp_path):
    """The reference of every comparison below: its act, logits and act_subpolicy words are what
    CPolicy (the shared library verify certifies) returns, and its act and logits what the numpy
    replay that writes the self-test's expected bits gives (ondevice.c_bits)."""
    policy, art, _, obs, _, ref = setup
    per, _ = record_words(policy)
    rows = ref.reshape(len(obs), per)
    a, d = policy.act_dim, policy.num_subpolicies
    c = CPolicy.for_policy(policy, tmp_path)
    actions, k = c.act(obs)
    logits, lk = c.logits_and_k(obs)
    assert np.array_equal(rows[:, 0].view(np.int32), k) and np.array_equal(rows[:, 1:1 + a], actions.view(np.uint32))
    assert np.array_equal(rows[:, 1 + a].view(np.int32), lk)
    assert np.array_equal(rows[:, 2 + a:2 + a + d], logits.view(np.uint32))
    for j in range(d):
        sub, code = c.act_subpolicy(j, obs)
        at = 2 + a + d + j * (1 + a)
        assert np.array_equal(rows[:, at].view(np.int32), code) and np.array_equal(rows[:, at + 1:at + 1 + a],
                                                                                   sub.view(np.uint32))
    e_actions, e_k, e_logits = ondevice.c_bits(policy, obs)
    assert np.array_equal(e_actions.view(np.uint32), actions.view(np.uint32)) and np.array_equal(e_k, k)
    assert np.array_equal(e_logits.view(np.uint32), logits.view(np.uint32))


def compile_all(builds: dict[str, list[str]], art: Path, work: Path) -> dict:
    """{build: (compile result, exe)}: matrix_main.c against ``art`` for each build, in a pool of two."""
    def one(item):
        name, cmd = item
        exe = work / ("h-" + re.sub(r"[^A-Za-z0-9]+", "_", name))
        return name, (compile_main(cmd, art, exe), exe)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, builds.items()))


@pytest.fixture(scope="module")
def host_builds(setup):
    """{build: (compile result, exe)}: every HOST build."""
    return compile_all(HOST, setup[1], setup[2])


@pytest.mark.parametrize("build", HOST)
def test_host_build_gives_hcexports_bits(setup, host_builds, build):
    policy, _, work, obs, obs_file, ref = setup
    proc, exe = host_builds[build]
    assert proc.returncode == 0, f"{HOST[build]}: {proc.stderr[:2000]}"
    m, words = run_hosted(exe, obs_file, work / f"{exe.name}.bin")
    assert int(m.group(1)) == 0, f"{build}: self-test {m.group(0)}"
    assert np.array_equal(words, ref), f"{build}: {first_difference(words, ref, policy, obs)}"


def planted_no_barrier(art: Path, out: Path) -> Path:
    """The kernels without their barrier: HC_KEEP_* empty, and the Arm asm multiply-add off
    (hc_tanhf keeps its own barrier, as before issue 25)."""
    shutil.copytree(art, out)
    runtime = out / "hc_runtime.h"
    text, n = re.subn(r"^#define HC_KEEP_(F|XMM|ZMM|NEON)\(v\) .*$", r"#define HC_KEEP_\1(v)", runtime.read_text(),
                      flags=re.MULTILINE)
    text, arm = re.subn(r"defined\(__arm__\) && defined\(__ARM_FP\) && \(__ARM_FP & 4\)", "0", text)
    assert (n, arm) == (4, 2)
    runtime.write_text(text)
    return out


def test_a_build_without_the_barrier_is_caught_by_the_matrix_and_the_selftest(setup):
    """Planted: the kernels without their barrier, gcc -std=gnu11 -O3 -march=native (fuses into
    vfmadd): other bits, and the self-test fails naming a vector."""
    policy, art, work, obs, obs_file, ref = setup
    planted = planted_no_barrier(art, work / "planted")
    proc = compile_main(HOST["gcc gnu11 contract=fast O3-native"], planted, work / "planted-exe")
    assert proc.returncode == 0, proc.stderr
    m, words = run_hosted(work / "planted-exe", obs_file, work / "planted.bin")
    failed, vector, output = int(m.group(1)), int(m.group(2)), m.group(3)
    assert failed > 0 and vector >= 0 and output in ("action", "logit") and m.group(5) != m.group(6), m.group(0)
    assert not np.array_equal(words, ref)
    assert "differ" in first_difference(words, ref, policy, obs)


# -- Cortex-M4F, as a CMake project builds it ------------------------------------------------------

def m4f_elf(art: Path, table: Path, elf: Path, flags: list[str], runtime_dir: Path | None = None) -> Path:
    """matrix_main.c for the M4F with arm-none-eabi-gcc and only ``flags`` besides the core's, the
    product's start-up code and memory map (targets.firmware.build), newlib and libgcc."""
    link_ld = elf.with_suffix(".ld")
    link_ld.write_text(fw.link_script(M4F), encoding="ascii")
    cmd = [tool("arm-none-eabi-gcc"), *M4F.cflags, *flags, "-DHC_MATRIX_TABLE", "-nostartfiles", "-T", str(link_ld),
           "-I", str(runtime_dir or art), "-I", str(art), "-I", str(table), str(fw.startup_c()), str(MAIN),
           *fw.LIBS, "-o", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{cmd}: {proc.stderr[:2000]}"
    return elf


def run_target(elf: Path) -> tuple[int, re.Match, re.Match]:
    rc, out = fw.run_qemu(M4F, elf, timeout_s=120, icount=False)
    st, mx = SELFTEST.search(out), MATRIX.search(out)
    assert st and mx, out[-2000:]
    return rc, st, mx


@pytest.fixture(scope="module")
def m4f_runs(setup):
    """{build: (exit status, self-test line, matrix line)}: every M4F build, two at a time."""
    _, art, work, _, _, _ = setup
    tool("qemu-system-arm")

    def one(item):
        name, flags = item
        elf = m4f_elf(art, work / "table", work / ("m4f-" + re.sub(r"[^A-Za-z0-9]+", "_", name) + ".elf"), flags)
        return name, run_target(elf)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, M4F_BUILDS.items()))


@pytest.mark.parametrize("build", M4F_BUILDS)
def test_cortex_m4f_with_cmakes_flags_gives_hcexports_bits(setup, m4f_runs, build):
    policy, _, _, obs, _, ref = setup
    rc, st, mx = m4f_runs[build]
    assert int(st.group(1)) == 0 and rc == 0, f"{build}: self-test {st.group(0)}"
    assert int(mx.group(1)) == len(obs)
    assert int(mx.group(2), 16) == subsampled_crc(ref, policy), f"{build}: the outputs' CRC differs from the host's"


def test_cortex_m4f_without_the_barrier_is_caught(setup):
    """Planted: the kernels without their barrier (and without the asm VMUL/VADD), built as CMake
    would (gcc's GNU default, -ffp-contract=fast: VFMA) at -O2: the CRC and the self-test fail."""
    policy, art, work, _, _, ref = setup
    planted = work / "planted" if (work / "planted").exists() else planted_no_barrier(art, work / "planted")
    elf = m4f_elf(planted, work / "table", work / "m4f-planted.elf", ["-O2"])
    rc, st, mx = run_target(elf)
    assert rc != 0 and int(st.group(1)) > 0 and st.group(3) in ("action", "logit"), st.group(0)
    assert int(mx.group(2), 16) != subsampled_crc(ref, policy)


# -- AArch64 (Linux, user-mode qemu), as a CMake project builds it ---------------------------------

A64_BUILDS = {f"{std or 'no -std'} {opt or 'no -O'}": [*([f"-std={std}"] if std else []), *([opt] if opt else [])]
              for std, opt in (("", ""), ("", "-O2"), ("", "-Os"), ("", "-O3"), ("gnu99", "-O2"))}
A64_TOOLS = ("aarch64-linux-gnu-gcc", "qemu-aarch64-static")
needs_a64 = pytest.mark.skipif(not all(shutil.which(t) for t in A64_TOOLS),
                               reason="needs gcc-aarch64-linux-gnu and qemu-user-static (scripts/setup.sh --dev)")


def a64_words(art: Path, work: Path, name: str, flags: list[str], obs_file: Path) -> tuple[re.Match, np.ndarray]:
    """matrix_main.c built by aarch64-linux-gnu-gcc with only ``flags`` (static), run under qemu."""
    exe = work / ("a64-" + re.sub(r"[^A-Za-z0-9]+", "_", name))
    proc = subprocess.run(["aarch64-linux-gnu-gcc", *flags, *WARNINGS, "-static", "-I", str(art), str(MAIN), "-o",
                           str(exe)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[:2000]
    out = exe.with_suffix(".bin")
    run = subprocess.run(["qemu-aarch64-static", str(exe), str(obs_file), str(out)], capture_output=True, text=True,
                         timeout=300)
    m = SELFTEST.search(run.stdout)
    assert m, (run.returncode, run.stdout, run.stderr)
    return m, np.fromfile(out, "<u4")


@pytest.fixture(scope="module")
def a64_runs(setup):
    _, art, work, _, obs_file, _ = setup

    def one(name):
        return name, a64_words(art, work, name, A64_BUILDS[name], obs_file)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, A64_BUILDS))


@needs_a64
@pytest.mark.parametrize("build", A64_BUILDS)
def test_aarch64_with_cmakes_flags_gives_hcexports_bits(setup, a64_runs, build):
    """NEON vectors of 4 (HC_MAC_NEON), FMA in every core, GCC's GNU default contracting: the
    same words as the host, but for a NaN's sign (canonical_nans)."""
    policy, _, _, obs, _, ref = setup
    m, words = a64_runs[build]
    assert int(m.group(1)) == 0, f"{build}: self-test {m.group(0)}"
    got, want = canonical_nans(words, policy), canonical_nans(ref, policy)
    assert np.array_equal(got, want), f"{build}: {first_difference(got, want, policy, obs)}"


@needs_a64
def test_aarch64_without_the_barrier_is_caught(setup):
    """Planted: the kernels without their barrier, -O2 with gcc's defaults (fmla, fmadd): other
    bits, and the self-test fails naming a vector."""
    policy, art, work, obs, obs_file, ref = setup
    planted = work / "planted" if (work / "planted").exists() else planted_no_barrier(art, work / "planted")
    m, words = a64_words(planted, work, "planted", ["-O2"], obs_file)
    assert int(m.group(1)) > 0 and m.group(3) in ("action", "logit") and m.group(5) != m.group(6), m.group(0)
    assert not np.array_equal(canonical_nans(words, policy), canonical_nans(ref, policy))


# -- RISC-V (qemu-system-riscv32 virt, picolibc), as a CMake project builds it ---------------------

RV_TOOLS = ("riscv64-unknown-elf-gcc", "qemu-system-riscv32")
RV_PICOLIBC = Path("/usr/lib/picolibc/riscv64-unknown-elf/picolibc.specs")
needs_rv = pytest.mark.skipif(not (all(shutil.which(t) for t in RV_TOOLS) and RV_PICOLIBC.exists()),
                              reason="needs gcc-riscv64-unknown-elf, picolibc-riscv64-unknown-elf and "
                                     "qemu-system-misc (scripts/setup.sh --dev)")
RV_CORE = {"rv32imafc": ["-march=rv32imafc", "-mabi=ilp32f"], "rv32imac": ["-march=rv32imac", "-mabi=ilp32"]}
RV_BUILDS = {f"{core} {std or 'no -std'} {opt or 'no -O'}": (core, [*([f"-std={std}"] if std else []),
                                                                   *([opt] if opt else [])])
             for core, std, opt in (("rv32imafc", "", ""), ("rv32imafc", "", "-O2"), ("rv32imafc", "", "-Os"),
                                    ("rv32imafc", "gnu99", "-O3"), ("rv32imac", "", "-O2"))}
"""rv32imafc: hardware floats, FMADD.S in the ISA, so GNU mode's contraction would fuse; rv32imac:
soft float (libgcc), whose barrier is an integer register, on table-small/ (SMALL)."""
RV_SEMIHOST = REPO / "c_runtime" / "tests" / "riscv_semihost.c"


def rv_run(art: Path, table: Path, elf: Path, core: str, flags: list[str]) -> tuple[int, re.Match, re.Match]:
    """matrix_main.c for qemu's riscv32 virt board (RAM at 0x80000000), picolibc's crt0."""
    cmd = ["riscv64-unknown-elf-gcc", *RV_CORE[core], *flags, "--specs=picolibc.specs",
           "-Wl,--defsym=__flash=0x80000000", "-Wl,--defsym=__flash_size=0x400000",
           "-Wl,--defsym=__ram=0x80400000", "-Wl,--defsym=__ram_size=0x400000", *WARNINGS, "-DHC_MATRIX_TABLE",
           "-I", str(art), "-I", str(table), str(MAIN), str(RV_SEMIHOST), "-o", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{cmd}: {proc.stderr[:2000]}"
    run = subprocess.run(["qemu-system-riscv32", "-M", "virt", "-nographic", "-bios", "none", "-kernel", str(elf),
                          "-semihosting-config", "enable=on,target=native"], capture_output=True, text=True,
                         timeout=300, stdin=subprocess.DEVNULL)
    out = run.stdout + run.stderr  # (qemu writes what semihosting writes on its stderr)
    st, mx = SELFTEST.search(out), MATRIX.search(out)
    assert st and mx, (run.returncode, out[-2000:])
    return run.returncode, st, mx


@pytest.fixture(scope="module")
def rv_runs(setup):
    _, art, work, _, _, _ = setup

    def one(item):
        name, (core, flags) = item
        table = work / ("table" if core == "rv32imafc" else "table-small")
        return name, rv_run(art, table, work / ("rv-" + re.sub(r"[^A-Za-z0-9]+", "_", name) + ".elf"), core, flags)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, RV_BUILDS.items()))


@needs_rv
@pytest.mark.parametrize("build", RV_BUILDS)
def test_riscv_with_cmakes_flags_gives_hcexports_bits(setup, rv_runs, build):
    policy, _, _, obs, _, ref = setup
    rc, st, mx = rv_runs[build]
    assert int(st.group(1)) == 0 and rc == 0, f"{build}: self-test {st.group(0)}"
    if RV_BUILDS[build][0] != "rv32imafc":  # table-small/
        per, _ = record_words(policy)
        obs, ref = obs[SMALL], ref.reshape(-1, per)[SMALL].ravel()
    assert int(mx.group(1)) == len(obs)
    assert int(mx.group(2), 16) == subsampled_crc(ref, policy), f"{build}: the outputs' CRC differs from the host's"


@needs_rv
def test_riscv_without_the_barrier_is_caught(setup):
    """Planted: the kernels without their barrier, rv32imafc -O2 with gcc's defaults (fmadd.s)."""
    policy, art, work, _, _, ref = setup
    planted = work / "planted" if (work / "planted").exists() else planted_no_barrier(art, work / "planted")
    rc, st, mx = rv_run(planted, work / "table", work / "rv-planted.elf", "rv32imafc", ["-O2"])
    assert rc != 0 and int(st.group(1)) > 0 and st.group(3) in ("action", "logit"), st.group(0)
    assert int(mx.group(2), 16) != subsampled_crc(ref, policy)


# -- freestanding --------------------------------------------------------------------------------

THUMB = ["--target=thumbv7em-none-eabihf", "-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]


def clang_freestanding_objects(art: Path, table: Path, out: Path) -> list[Path]:
    """startup.c and matrix_main.c by clang for thumbv7em, -ffreestanding -nostdlib, no sysroot."""
    objs = []
    for src in (fw.startup_c(), MAIN):
        obj = out / f"{src.stem}.o"
        proc = subprocess.run([tool("clang"), *THUMB, "-std=c99", "-O2", "-ffreestanding", "-nostdlib", *WARNINGS,
                               "-DHC_MATRIX_TABLE", "-I", str(art), "-I", str(table), "-c", str(src), "-o", str(obj)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[:2000]
        objs.append(obj)
    return objs


def undefined(objs: list[Path]) -> set[str]:
    defined, wanted = set(), set()
    for obj in objs:
        for line in subprocess.run([tool("arm-none-eabi-nm"), str(obj)], capture_output=True, text=True,
                                   check=True).stdout.splitlines():
            parts = line.split()
            (wanted if parts[0] == "U" else defined).add(parts[-1])
    return wanted - defined


def test_clang_freestanding_thumbv7em_links_with_libgcc_alone_and_gives_the_bits(setup):
    """No C library at all: the objects need nothing but libgcc's __aeabi_* (none, with the FPU),
    link with -nostdlib and libgcc, and run on the M4F with the host's bits."""
    policy, art, work, obs, _, ref = setup
    out = work / "thumb"
    out.mkdir()
    objs = clang_freestanding_objects(art, work / "table", out)
    linker_script = {"_sidata", "_sdata", "_edata", "_sbss", "_ebss", "_estack"}
    assert all(s.startswith("__aeabi_") or s in linker_script for s in undefined(objs)), undefined(objs)
    link_ld = out / "link.ld"
    link_ld.write_text(fw.link_script(M4F), encoding="ascii")
    elf = out / "matrix.elf"
    subprocess.run([tool("arm-none-eabi-gcc"), *M4F.cflags, "-nostdlib", "-T", str(link_ld), *map(str, objs),
                    "-lgcc", "-o", str(elf)], check=True, capture_output=True, text=True, timeout=120)
    rc, st, mx = run_target(elf)
    assert rc == 0 and int(st.group(1)) == 0, st.group(0)
    assert int(mx.group(2), 16) == subsampled_crc(ref, policy)


def test_gcc_freestanding_host_program_links_with_libgcc_alone_and_gives_the_bits(setup):
    """x86-64: -ffreestanding -nostdlib -static with its own _start (system calls for write and
    exit), libgcc and nothing else; run as a Linux program."""
    policy, art, work, obs, _, ref = setup
    exe = work / "freestanding"
    proc = subprocess.run(["gcc", "-std=c99", "-O2", "-ffreestanding", "-nostdlib", "-static", "-no-pie",
                           "-fno-stack-protector", *WARNINGS, "-DHC_MATRIX_TABLE", "-DHC_MATRIX_LINUX_START",
                           "-I", str(art), "-I", str(work / "table"), str(MAIN), "-lgcc", "-o", str(exe)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[:2000]
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    st, mx = SELFTEST.search(run.stdout), MATRIX.search(run.stdout)
    assert run.returncode == 0 and st and mx and int(st.group(1)) == 0, run.stdout
    assert int(mx.group(2), 16) == subsampled_crc(ref, policy)


def test_the_libm_header_is_not_freestanding(setup, tmp_path):
    """The control: --tanh libm's header includes <math.h>, which clang for thumbv7em finds
    nowhere without a C library, and calls tanhf, which a -nostdlib link of the host program
    cannot find."""
    libm = tmp_path / "libm"
    compile_file(MODEL, libm, tanh="libm")
    proc = subprocess.run([tool("clang"), *THUMB, "-std=c99", "-O2", "-ffreestanding", "-nostdlib",
                           "-DHC_MATRIX_TABLE", "-I", str(libm), "-I", str(setup[2] / "table"), "-c", str(MAIN),
                           "-o", str(tmp_path / "m.o")], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "math.h" in proc.stderr, proc.stderr
    proc = subprocess.run(["gcc", "-std=c99", "-O2", "-ffreestanding", "-nostdlib", "-static", "-no-pie",
                           "-fno-stack-protector", "-DHC_MATRIX_TABLE", "-DHC_MATRIX_LINUX_START", "-I", str(libm),
                           "-I", str(setup[2] / "table"), str(MAIN), "-lgcc", "-o", str(tmp_path / "fs")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "undefined reference to `tanhf'" in proc.stderr, proc.stderr


# -- the int8 header: the same program, the same flags, numpy-int8's bits ---------------------------

INT8_HOST = HOST if os.environ.get("HCEXPORT_INT8_FULL_MATRIX") == "1" else {
    name: HOST[name] for name in ("gcc c99 contract=off O0", "gcc gnu99 contract=fast O2", "gcc gnu11 contract=fast O3-native",
                                  "gcc c99 contract=fast Os", "clang c99 contract=off O2",
                                  "clang gnu11 contract=fast O3-native", "g++ c++11 O2-native", "clang++ c++17 O2-native")}
"""A representative subset of HOST: each compiler at -O0 to -O3 -march=native, ISO and GNU C, C++11
(the 9-digit decimal literals) and C++17; HCEXPORT_INT8_FULL_MATRIX=1 builds all 54 of HOST."""


def int8_words(qp, obs: np.ndarray) -> np.ndarray:
    """What matrix_main.c records of the int8 header, from numpy-int8 (hcexport.quant.scheme): the
    float API over the integer step, each real value an integer converted to float32 times its unit."""
    from hcexport.quant import scheme

    f32, i64 = np.float32, np.int64
    x = np.ascontiguousarray(obs, f32)
    n, a, d = qp.obs_dim, qp.act_dim, qp.num_subpolicies
    bad = scheme.nonfinite_rows(x)
    obs32 = scheme.quantize_obs32(qp, x).astype(i64)
    obs32[bad] = 0
    logits_q = scheme.gate_q(qp, scheme.gate_input(obs32))[1]
    kg = scheme.argmax_first(logits_q)
    action, k = scheme.act(qp, x)
    scale, pre_unit = f32(qp.logit_scale), f32(2.0 ** -qp.pre_frac)
    cols = [k[:, None].astype(np.int32).view(np.uint32), action.view(np.uint32),
            np.where(bad, -1, kg)[:, None].astype(np.int32).view(np.uint32),
            np.where(bad[:, None], f32(0), logits_q.astype(f32) * scale).astype(f32).view(np.uint32)]
    for j in range(d):
        sub = scheme.dequantize_action(qp, scheme.act_subpolicy_q32(qp, j, obs32))
        sub[bad] = qp.safe_action
        cols += [np.where(bad, -1, j)[:, None].astype(np.int32).view(np.uint32), sub.view(np.uint32)]
    ok = k >= 0
    others = np.where(np.arange(d)[None] == kg[:, None], np.iinfo(i64).min, logits_q)
    runner = np.argmax(others, axis=1) if d > 1 else np.full(len(x), -1)
    margin = (logits_q[np.arange(len(x)), kg] - others[np.arange(len(x)), runner]).astype(f32) * scale if d > 1 \
        else np.zeros(len(x), f32)
    pre = scheme.pre_q32(qp, kg, obs32).astype(f32) * f32(2.0 ** -scheme.TANH_IN_FRAC)
    bias = np.broadcast_to(qp.bias.astype(f32) * pre_unit, (len(x), a))
    contrib = (qp.coefficients.astype(i64)[kg] * obs32[:, None, :]).astype(f32) * pre_unit
    zero = ~ok[:, None]
    cols += [k[:, None].astype(np.int32).view(np.uint32),
             np.where(ok, runner, -1)[:, None].astype(np.int32).view(np.uint32),
             np.where(ok, margin, f32(0))[:, None].astype(f32).view(np.uint32),
             np.where(zero, f32(0), pre).astype(f32).view(np.uint32), np.where(zero, f32(0), bias).astype(f32).view(np.uint32),
             np.where(zero, f32(0), contrib.reshape(len(x), a * n)).astype(f32).view(np.uint32), action.view(np.uint32)]
    return np.concatenate(cols, axis=1).astype("<u4").ravel()


@pytest.fixture(scope="module")
def int8_setup(setup, tmp_path_factory):
    """(quantised policy, int8 artifact, work folder, its words from numpy-int8): the bundled
    cartpole's integer controller as compile --precision int8 calibrates it (without the agreement
    report, which only adds comment lines), on the same observations as the float rows."""
    from hcexport.commands.compile import calibrate_policy, compile_policy

    policy, _, _, obs, obs_file, _ = setup
    work = tmp_path_factory.mktemp("matrix-int8")
    compile_policy(policy, work / "art", quant=calibrate_policy(policy))
    t = trusted.open_artifact(work / "art")
    return t.quant, work / "art", work, int8_words(t.quant, obs)


def test_int8_hcexports_build_is_numpy_int8_word_for_word(setup, int8_setup):
    """matrix_main.c, written against the float header, builds unchanged against the int8 one, passes
    its self-test (the integer bits of 32 vectors) and records numpy-int8's words on every output of
    the 10,000 observations, the self-test's vectors and the non-finite and huge rows."""
    policy, _, _, obs, obs_file, _ = setup
    qp, art, work, want = int8_setup
    proc = compile_main(OWN, art, work / "own")
    assert proc.returncode == 0, proc.stderr[:3000]
    m, words = run_hosted(work / "own", obs_file, work / "own.bin")
    assert int(m.group(1)) == 0, m.group(0)
    assert np.array_equal(words, want), first_difference(words, want, policy, obs)


@pytest.fixture(scope="module")
def int8_host_builds(int8_setup):
    return compile_all(INT8_HOST, int8_setup[1], int8_setup[2])


@pytest.mark.parametrize("build", INT8_HOST)
def test_int8_host_build_gives_numpy_int8s_bits(setup, int8_setup, int8_host_builds, build):
    policy, _, _, obs, obs_file, _ = setup
    _, _, work, want = int8_setup
    proc, exe = int8_host_builds[build]
    assert proc.returncode == 0, f"{INT8_HOST[build]}: {proc.stderr[:2000]}"
    m, words = run_hosted(exe, obs_file, work / f"{exe.name}.bin")
    assert int(m.group(1)) == 0, f"{build}: self-test {m.group(0)}"
    assert np.array_equal(words, want), f"{build}: {first_difference(words, want, policy, obs)}"


def test_int8_cortex_m4f_with_cmakes_defaults_gives_numpy_int8s_bits(setup, int8_setup):
    """arm-none-eabi-gcc with the core's flags alone (CMake's empty build type: no -std, no -O), on
    QEMU mps2-an386: the self-test passes and the outputs' CRC is numpy-int8's."""
    policy, _, work_f, _, _, _ = setup
    _, art, work, want = int8_setup
    tool("qemu-system-arm")
    rc, st, mx = run_target(m4f_elf(art, work_f / "table", work / "m4f.elf", []))
    assert int(st.group(1)) == 0 and rc == 0, f"self-test {st.group(0)}"
    assert int(mx.group(2), 16) == subsampled_crc(want, policy), "the outputs' CRC differs from numpy-int8's"


INT8_PLANTS = {
    "SRDHM's negative nudge rounding half up": ("hc_runtime_q.h", "(int64_t)1 - ((int64_t)1 << 30)", "((int64_t)1 << 30)"),
    "RDBP's negative ties up": ("hc_runtime_q.h", "uint32_t threshold = (mask >> 1) + (x < 0 ? 1u : 0u)",
                                "uint32_t threshold = (mask >> 1)"),
    "tanh interpolation truncating": ("hc_runtime_q.h", " + (1 << (HC_Q_TANH_STEP_BITS - 1))) >>", ") >>"),
    "one gate weight off by one": ("hc_policy.h", None, None),
}


@pytest.mark.parametrize("plant", INT8_PLANTS)
def test_int8_selftest_catches_a_planted_fault_naming_the_vector(setup, int8_setup, plant, tmp_path):
    """Each fault, built with hcexport's own flags: the self-test fails, naming a vector, an output
    and the expected and received bits; a weight off by one also fails the tables' CRC."""
    policy, _, _, obs, obs_file, _ = setup
    _, art, _, want = int8_setup
    planted = tmp_path / "art"
    shutil.copytree(art, planted)
    file_name, old, new = INT8_PLANTS[plant]
    text = (planted / file_name).read_text()
    if old is None:  # the first weight of layer 0's first row, one up (or down at 127)
        start = text.index("/* out 0 */", text.index("hc_policy_q_weight0[")) + len("/* out 0 */\n    ")
        value = re.match(r"-?\d+", text[start:]).group(0)
        text = text[:start] + str(int(value) + (1 if int(value) < 127 else -1)) + text[start + len(value):]
    else:
        assert text.count(old) == 1, plant
        text = text.replace(old, new)
    (planted / file_name).write_text(text)
    proc = compile_main(OWN, planted, tmp_path / "exe")
    assert proc.returncode == 0, proc.stderr[:2000]
    m, words = run_hosted(tmp_path / "exe", obs_file, tmp_path / "out.bin")
    assert int(m.group(1)) > 0 and int(m.group(2)) >= 0 and m.group(3) in ("action", "logit", "action_q"), m.group(0)
    assert m.group(5) != m.group(6) and not np.array_equal(words, want)


# -- through the artifact's CMake target, with CMake's own flags -------------------------------------

CMAKE_BUILDS = {f"{cc} {bt or 'no build type'}": (cc, bt)
                for cc, bt in (("gcc", ""), ("clang", ""), ("gcc", "Release"), ("clang", "MinSizeRel"))}
"""How a CMake project builds the header: add_subdirectory(ARTIFACT) and target_link_libraries(app
hcexport::hc_policy), the compiler chosen by CMAKE_C_COMPILER, the flags CMake's build type gives
(none for an empty one, -O3 -DNDEBUG for Release, -Os -DNDEBUG for MinSizeRel), no -std."""


def cmake_build(art: Path, folder: Path, cc: str, build_type: str) -> Path:
    """matrix_main.c as a CMake project's executable linked to the artifact's target; its path."""
    folder.mkdir()
    shutil.copy(MAIN, folder / "main.c")
    (folder / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.14...3.31)\nproject(matrix C)\n"
        f"add_subdirectory({art} hc_policy)\nadd_executable(matrix main.c)\n"
        "target_link_libraries(matrix PRIVATE hcexport::hc_policy)\n")
    cmake = tool("cmake")
    for cmd in ([cmake, "-S", str(folder), "-B", str(folder / "b"), f"-DCMAKE_C_COMPILER={tool(cc)}",
                 f"-DCMAKE_BUILD_TYPE={build_type}"], [cmake, "--build", str(folder / "b")]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (cmd, proc.stdout[-2000:], proc.stderr[-2000:])
    flags = (folder / "b" / "CMakeFiles" / "matrix.dir" / "flags.make").read_text()
    assert "-ffp-contract" not in flags and "-std" not in flags, flags
    return folder / "b" / "matrix"


@pytest.mark.parametrize("precision", ["float32", "int8"])
@pytest.mark.parametrize("build", CMAKE_BUILDS)
def test_the_cmake_target_with_cmakes_flags_gives_the_certified_bits(setup, int8_setup, precision, build, tmp_path):
    """matrix_main.c built as a CMake project through the artifact's own CMakeLists.txt (float32:
    hcexport's build's words; int8: numpy-int8's), passing its self-test."""
    policy, art, _, obs, obs_file, ref = setup
    if precision == "int8":
        art, ref = int8_setup[1], int8_setup[3]
    exe = cmake_build(art, tmp_path / "p", *CMAKE_BUILDS[build])
    m, words = run_hosted(exe, obs_file, tmp_path / "out.bin")
    assert int(m.group(1)) == 0, f"{build}: self-test {m.group(0)}"
    assert np.array_equal(words, ref), f"{build}: {first_difference(words, ref, policy, obs)}"


def test_the_cmake_target_without_the_barrier_is_caught(setup, tmp_path):
    """Planted: the kernels without their barrier, built by CMake with gcc, Release, and
    -march=native in CMAKE_C_FLAGS (as a project tuning for its host would): other bits and a
    failed self-test naming the vector."""
    policy, art, work, obs, obs_file, ref = setup
    planted = planted_no_barrier(art, tmp_path / "planted")
    folder = tmp_path / "p"
    exe = cmake_build(planted, folder, "gcc", "Release")
    proc = subprocess.run([tool("cmake"), "-S", str(folder), "-B", str(folder / "b"), "-DCMAKE_C_FLAGS=-march=native"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([tool("cmake"), "--build", str(folder / "b")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    m, words = run_hosted(exe, obs_file, tmp_path / "out.bin")
    assert int(m.group(1)) > 0 and m.group(5) != m.group(6), m.group(0)
    assert not np.array_equal(words, ref)
