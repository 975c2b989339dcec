"""hc_tanhf (c_runtime/hc_runtime.h), the float32 tanh behind hc_tanh_action.

Checked on ~290,000 magnitudes spread over every exponent (dense around each threshold) and
their negatives, against a correctly rounded reference made here (numpy's float64 tanh rounded
to float32; the few inputs whose float64 value lies near a float32 midpoint are decided by
mpmath). Then: the special values; the same bits from gcc, clang, g++ and clang++ at -O0 to -O3,
in ISO and GNU modes, with FMA contraction and with fast-math, and on emulated Cortex-M4F (which
has VFMA) and Cortex-M0; nothing of newlib's errno in a linked M4F firmware; and planted faults
that the error, saturation and cross-build checks must catch. benchmarks/tanh_error.py scans
all 2^32 inputs: it measured the bounds used here.
"""

from __future__ import annotations

import re
import subprocess
import zlib
from pathlib import Path

import mpmath
import numpy as np
import pytest
from test_cortex_m import FIRMWARE, STARTUP, TARGETS, emulate, tool

from hcexport.targets.firmware.boards import board
from hcexport.targets.firmware.build import link_script

from conftest import REPO, WARNINGS

RUNTIME = REPO / "c_runtime"
MAX_ULPS = 1
"""Largest distance from the correctly rounded float32 tanh over all 2^32 inputs
(benchmarks/tanh_error.py: 464,794 inputs at 1 ulp, none further)."""
MAX_ERR = 0.6147
"""Largest error in ulps of the exact tanh over all 2^32 inputs: 0.614668, at 0x3f055ef1."""
WORST = 0x3F055EF1
TINY = 0x39800000  # 2^-12: below, tanh(x) rounds to x
ONE = 0x41102CB4  # the first float whose tanh rounds to 1 (1 - tanh(x) <= 2^-25)
SPLIT = 0x3E99999A  # 0.3f: the polynomial below, the exponential form from here
CPUINFO = Path("/proc/cpuinfo")
HAS_FMA = CPUINFO.exists() and " fma " in CPUINFO.read_text().replace("\n", " ")

DRIVER = r"""
#include <stdio.h>
#include "hc_runtime.h"

#define N_MAX (1 << 20)
static uint32_t buf[N_MAX];

/* tanh_driver IN OUT: hc_tanhf of every float (bit pattern, native endianness) in IN, to OUT. */
int main(int argc, char **argv)
{
    FILE *f;
    size_t n, i;
    if (argc != 3 || (f = fopen(argv[1], "rb")) == NULL) {
        return 2;
    }
    n = fread(buf, sizeof buf[0], N_MAX, f);
    fclose(f);
    for (i = 0; i < n; ++i) {
        buf[i] = hc_float_bits(hc_tanhf(hc_bits_float(buf[i])));
    }
    if ((f = fopen(argv[2], "wb")) == NULL || fwrite(buf, sizeof buf[0], n, f) != n) {
        return 3;
    }
    return fclose(f) != 0;
}
"""
REFERENCE_BUILD = ["gcc", "-std=c99", "-O2", "-ffp-contract=off", *WARNINGS]
CXX_WARNINGS = ["-Wall", "-Wextra", "-Werror", "-pedantic", "-Wconversion", "-Wdouble-promotion", "-Wshadow"]
# The compilers' own contraction defaults unless a flag says otherwise: off for gcc in ISO modes,
# within one expression for clang, across statements for gcc in GNU modes; and fast-math, which
# would reassociate and cancel the compensated sums if hc_keep did not stop it.
HOST_BUILDS = {
    "gcc -O0 c99": ["gcc", "-std=c99", "-O0", *WARNINGS],
    "gcc -O3 c99": ["gcc", "-std=c99", "-O3", *WARNINGS],
    "gcc -O2 c99 one form": ["gcc", "-std=c99", "-O2", "-DHC_TANHF_BOTH_FORMS=0", *WARNINGS],
    "gcc -O2 gnu11": ["gcc", "-std=gnu11", "-O2", *WARNINGS],
    "clang -O0 c99": ["clang", "-std=c99", "-O0", *WARNINGS],
    "clang -O2 c99": ["clang", "-std=c99", "-O2", *WARNINGS],
    "clang -O3 gnu11": ["clang", "-std=gnu11", "-O3", *WARNINGS],
    "g++ -O2 c++11": ["g++", "-x", "c++", "-std=c++11", "-O2", *CXX_WARNINGS],
    "clang++ -O2 c++17": ["clang++", "-x", "c++", "-std=c++17", "-O2", *CXX_WARNINGS],
    "gcc -O2 gnu11 -mfma": ["gcc", "-std=gnu11", "-O2", "-mfma", *WARNINGS],
    "gcc -O3 -ffp-contract=fast -mfma": ["gcc", "-std=c99", "-O3", "-ffp-contract=fast", "-mfma", *WARNINGS],
    "clang -O2 -ffp-contract=fast -mfma": ["clang", "-std=c99", "-O2", "-ffp-contract=fast", "-mfma", *WARNINGS],
    "g++ -O2 gnu++17 -mfma": ["g++", "-x", "c++", "-std=gnu++17", "-O2", "-mfma", *CXX_WARNINGS],
    "gcc -Ofast gnu11 -mfma": ["gcc", "-std=gnu11", "-Ofast", "-mfma", *WARNINGS],
    "clang -O2 -ffast-math": ["clang", "-std=c99", "-O2", "-ffast-math", *WARNINGS],
}
# Cortex-M builds: the project's flags, and GNU mode (GCC contracts into VFMA on the M4F there;
# build_firmware's -O2 comes first, so -Ofast wins). The M0 has no FPU: there hc_tanhf evaluates
# only the form it needs (HC_TANHF_BOTH_FORMS=0), the host both.
CORTEX_M_BUILDS = {
    "cortex-m4f c99": ("cortex-m4f", ["-std=c99", "-ffp-contract=off"]),
    "cortex-m4f gnu17": ("cortex-m4f", ["-std=gnu17"]),
    "cortex-m4f gnu17 -Ofast": ("cortex-m4f", ["-std=gnu17", "-Ofast"]),
    "cortex-m0 c99": ("cortex-m0", ["-std=c99", "-ffp-contract=off"]),
}
FW_SUMMARY = re.compile(r"tanh: (\d+) inputs, crc ([0-9a-f]{8}), (\d+) differ, first (-?\d+)")


# -- inputs and the reference -------------------------------------------------------------------

def f32(bits) -> np.ndarray:
    return np.asarray(bits, dtype=np.uint32).view(np.float32)


def bits_of(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).view(np.uint32)


def special_patterns() -> np.ndarray:
    """Magnitudes: zero, subnormals, the range limits, each rule's threshold and neighbours,
    the worst input, Inf and NaNs (quiet, signalling, with payloads)."""
    out = [0, 1, 2, 0x3FF, 0x7FFFFF, 0x800000, 0x7F7FFFFF, 0x7F800000, 0x7FC00000, 0x7F800001, 0x7FBFFFFF,
           0x7FC12345, 0x7FFFFFFF, WORST, 0x3F800000, 0x3F000000]
    for t in (TINY, ONE, SPLIT):
        out += list(range(t - 3, t + 4))
    return np.array(out, dtype=np.uint32)


def sample_patterns(seed: int = 0) -> np.ndarray:
    """~300,000 magnitudes: 1,024 random ones in every binade (and the subnormals), dense runs of
    consecutive patterns around each threshold and each boundary of the exponential form's k
    (2|x| = (k + 1/2) ln 2), and the special values. Sorted, without duplicates."""
    rng = np.random.default_rng(seed)
    exponents = np.repeat(np.arange(0, 255, dtype=np.uint32), 1024)
    mantissas = rng.integers(0, 1 << 23, exponents.size, dtype=np.uint32)
    parts = [exponents << 23 | mantissas]
    centres = [TINY, ONE, SPLIT, WORST] + [int(bits_of(np.float32((k + 0.5) * np.log(2) / 2))) for k in range(27)]
    for c in centres:
        parts.append(np.arange(c - 512, c + 512, dtype=np.uint32))
    parts.append(special_patterns())
    return np.unique(np.concatenate(parts))


def with_negatives(magnitudes: np.ndarray) -> np.ndarray:
    """The magnitudes, then the same with the sign bit set (index i + n is -x[i])."""
    return np.concatenate([magnitudes, magnitudes | np.uint32(0x80000000)])


def correctly_rounded(magnitudes: np.ndarray) -> np.ndarray:
    """The correctly rounded float32 tanh (bits) of finite x >= 0: float64 tanh rounded to
    float32, except where the float64 value is within 16 of its ulps of a float32 midpoint,
    where mpmath decides (tanh of a nonzero float is irrational: never exactly a midpoint)."""
    x = f32(magnitudes).astype(np.float64)
    d = np.tanh(x)
    f = d.astype(np.float32)
    fb = bits_of(f).astype(np.int64)
    below = f.astype(np.float64) <= d
    lo = np.where(below, fb, fb - 1)
    hi = np.where(below, fb + 1, fb)
    mid = (f32(lo).astype(np.float64) + f32(hi).astype(np.float64)) / 2
    near = np.flatnonzero((d > 0) & (np.abs(d - mid) <= 16 * np.spacing(d)))
    out = fb.copy()
    mpmath.mp.prec = 200
    for i in near:
        exact = mpmath.tanh(mpmath.mpf(float(x[i])))
        out[i] = lo[i] if exact < mpmath.mpf(float(mid[i])) else hi[i]
    return out.astype(np.uint32)


def key(bits: np.ndarray) -> np.ndarray:
    """An integer that orders floats as their values (sign-magnitude to two's complement)."""
    b = bits.astype(np.int64)
    return np.where(b & 0x80000000, -(b & 0x7FFFFFFF), b)


def errors(inputs: np.ndarray, outputs: np.ndarray) -> tuple[int, float, str]:
    """(largest distance in ulps from the correctly rounded tanh, largest error in ulps of the
    exact tanh, where), over the finite inputs; NaN and Inf are checked elsewhere."""
    finite = (inputs & 0x7F800000) != 0x7F800000
    x, y = inputs[finite], outputs[finite]
    mag = x & np.uint32(0x7FFFFFFF)
    ref = correctly_rounded(mag) | (x & np.uint32(0x80000000))
    dist = np.abs(key(y) - key(ref))
    exact = np.copysign(np.tanh(f32(mag).astype(np.float64)), f32(x).astype(np.float64))
    _, e = np.frexp(np.abs(exact))  # |exact| in [2^(e-1), 2^e)
    ulp = np.ldexp(1.0, np.maximum(e - 1, -126) - 23)
    err = np.where(exact != 0, np.abs(f32(y).astype(np.float64) - exact) / ulp, 0.0)
    d, w = int(dist.argmax()), int(err.argmax())
    where = (f"largest distance {dist[d]} ulp at input 0x{x[d]:08x} ({f32(x[d])!r}): got 0x{y[d]:08x}, correctly "
             f"rounded 0x{ref[d]:08x}; largest error {err[w]:.4f} ulp at 0x{x[w]:08x}: got {f32(y[w])!r}, "
             f"tanh {exact[w]!r}")
    return int(dist[d]), float(err[w]), where


def differences(inputs: np.ndarray, want: np.ndarray, got: np.ndarray) -> str | None:
    """None when the bits agree; otherwise how many differ and the first one."""
    bad = np.flatnonzero(want != got)
    if bad.size == 0:
        return None
    i = bad[0]
    return (f"{bad.size} of {inputs.size} outputs differ; first: input 0x{inputs[i]:08x} ({f32(inputs[i])!r}) gave "
            f"0x{got[i]:08x}, the reference build 0x{want[i]:08x}")


# -- host builds --------------------------------------------------------------------------------

def build_driver(cmd: list[str], exe: Path, header_dir: Path = RUNTIME) -> None:
    src = exe.parent / "tanh_driver.c"
    src.write_text(DRIVER)
    proc = subprocess.run([*cmd, "-I", str(header_dir), str(src), "-o", str(exe)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stderr[:3000]}"


def run_driver(exe: Path, inputs: np.ndarray) -> np.ndarray:
    src, dst = exe.parent / "in.bin", exe.parent / "out.bin"
    inputs.astype(np.uint32).tofile(src)
    subprocess.run([str(exe), str(src), str(dst)], check=True, timeout=60)
    out = np.fromfile(dst, dtype=np.uint32)
    assert out.size == inputs.size
    return out


def tanh_with(cmd: list[str], tmp: Path, inputs: np.ndarray, header_dir: Path = RUNTIME) -> np.ndarray:
    tmp.mkdir(parents=True, exist_ok=True)
    exe = tmp / "tanh_driver"
    build_driver(cmd, exe, header_dir)
    return run_driver(exe, inputs)


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    """(inputs, hc_tanhf's bits from the reference build): the sample and its negatives."""
    inputs = with_negatives(sample_patterns())
    return inputs, tanh_with(REFERENCE_BUILD, tmp_path_factory.mktemp("tanh_host"), inputs)


def planted(tmp_path: Path, changes: list[tuple[str, str]]) -> Path:
    """A copy of hc_runtime.h with planted changes (old, new); returns its folder."""
    text = (RUNTIME / "hc_runtime.h").read_text(encoding="ascii")
    for old, new in changes:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    (tmp_path / "fault").mkdir()
    (tmp_path / "fault" / "hc_runtime.h").write_text(text, encoding="ascii")
    return tmp_path / "fault"


NO_BARRIER = [('    __asm__("" : "+x"(v));\n#elif defined(__GNUC__) && defined(__aarch64__)',
               '    (void)0;\n#elif defined(__GNUC__) && defined(__aarch64__)'),
              ('__asm__("" : "+t"(v));', "(void)0;")]
"""The planted fault for the cross-build checks: hc_keep's barrier gone (x86 and Arm with FPU)."""


# -- accuracy and special values ----------------------------------------------------------------

def test_error_is_within_the_measured_bound(host):
    inputs, out = host
    dist, err, where = errors(inputs, out)
    assert dist <= MAX_ULPS and err <= MAX_ERR, where


def test_planted_coefficient_fault_is_caught_by_the_error_check(host, tmp_path):
    inputs, _ = host
    # Two digits of Q's s^2 coefficient swapped (-0.0539663769f): 2.5 ulp off near |x| = 0.3.
    fault = planted(tmp_path, [("p + -0.0539663769f)", "p + -0.0536963769f)")])
    dist, err, where = errors(inputs, tanh_with(REFERENCE_BUILD, tmp_path / "b", inputs, fault))
    assert dist > MAX_ULPS and err > MAX_ERR, where


def saturation_problem(inputs: np.ndarray, out: np.ndarray) -> str | None:
    """None when, over the 1,024 patterns around ONE, every magnitude below ONE gives 1 - 2^-24
    and every one from ONE gives 1, with the input's sign; otherwise the first that does not."""
    mag = inputs & np.uint32(0x7FFFFFFF)
    near = np.flatnonzero((mag >= ONE - 512) & (mag < ONE + 512))
    assert near.size == 2 * 1024
    want = np.where(mag[near] < ONE, np.uint32(0x3F7FFFFF), np.uint32(0x3F800000)) | (inputs[near] & 0x80000000)
    bad = near[out[near] != want]
    if bad.size == 0:
        return None
    return f"tanh(0x{inputs[bad[0]]:08x}) gave 0x{out[bad[0]]:08x} ({bad.size} wrong near the threshold)"


def test_saturates_at_the_first_float_whose_tanh_rounds_to_one(host):
    # The threshold itself, from mpmath: tanh of the float below ONE rounds below 1, of ONE to 1.
    mpmath.mp.prec = 200
    half_ulp_below_one = 1 - mpmath.mpf(2) ** -25
    assert mpmath.tanh(mpmath.mpf(float(f32(ONE - 1)))) < half_ulp_below_one
    assert mpmath.tanh(mpmath.mpf(float(f32(ONE)))) >= half_ulp_below_one
    problem = saturation_problem(*host)
    assert problem is None, problem


def test_planted_threshold_fault_is_caught(host, tmp_path):
    inputs, _ = host
    fault = planted(tmp_path, [("abs_bits >= 0x41102cb4u;", "abs_bits >= 0x41102cb3u;")])
    out = tanh_with(REFERENCE_BUILD, tmp_path / "b", inputs, fault)
    # tanh(0x1.205966p+3) rounds to 1 - 2^-24; 1 is 0.5000004 ulp off, inside the error bound,
    # so it is the saturation check that must see it.
    assert saturation_problem(inputs, out) is not None
    assert errors(inputs, out)[0] <= MAX_ULPS


def test_tiny_inputs_and_zeros_come_back_unchanged(host):
    inputs, out = host
    tiny = (inputs & 0x7FFFFFFF) < TINY  # +-0 and the subnormals too
    assert tiny.sum() > 2000
    assert np.array_equal(out[tiny], inputs[tiny])


def test_nan_stays_nan_quiet_with_its_sign_and_payload(host):
    inputs, out = host
    nan = (inputs & 0x7FFFFFFF) > 0x7F800000
    assert nan.sum() >= 10
    assert np.all((out[nan] & 0x7FFFFFFF) > 0x7F800000), "NaN in, not NaN out"
    assert np.array_equal(out[nan], inputs[nan] | 0x00400000)


def test_infinities_give_plus_minus_one(host):
    inputs, out = host
    assert out[inputs == 0x7F800000].tolist() == [0x3F800000]
    assert out[inputs == 0xFF800000].tolist() == [0xBF800000]


def test_odd_symmetry_bit_for_bit(host):
    inputs, out = host
    n = inputs.size // 2
    assert np.array_equal(inputs[n:], inputs[:n] | 0x80000000)
    bad = np.flatnonzero(out[n:] != (out[:n] ^ 0x80000000))
    assert bad.size == 0, f"hc_tanhf(-x) != -hc_tanhf(x) at x = 0x{inputs[bad[0]]:08x}"


def test_monotonic_non_decreasing(host):
    inputs, out = host
    keep = (inputs & 0x7FFFFFFF) <= 0x7F800000  # no NaN
    order = np.argsort(f32(inputs[keep]), kind="stable")
    x, y = f32(inputs[keep])[order], f32(out[keep])[order]
    drops = np.flatnonzero(np.diff(y) < 0)
    assert drops.size == 0, f"tanh({x[drops[0] + 1]!r}) = {y[drops[0] + 1]!r} < tanh({x[drops[0]]!r}) = {y[drops[0]]!r}"


# -- the same bits everywhere -------------------------------------------------------------------

@pytest.mark.parametrize("name", HOST_BUILDS)
def test_every_host_build_gives_the_reference_bits(host, tmp_path, name):
    if "fma" in name and not HAS_FMA:
        pytest.skip("this CPU has no FMA (no fma in /proc/cpuinfo)")
    inputs, want = host
    diff = differences(inputs, want, tanh_with(HOST_BUILDS[name], tmp_path, inputs))
    assert diff is None, f"{name}: {diff}"


@pytest.mark.skipif(not HAS_FMA, reason="this CPU has no FMA (no fma in /proc/cpuinfo)")
def test_planted_barrier_fault_is_caught_by_the_host_cross_build_check(host, tmp_path):
    inputs, want = host
    fault = planted(tmp_path, NO_BARRIER)
    got = tanh_with(HOST_BUILDS["gcc -O3 -ffp-contract=fast -mfma"], tmp_path / "b", inputs, fault)
    assert differences(inputs, want, got) is not None
    # and without contraction the barrier-less copy is the same function: the barrier is what mattered
    assert differences(inputs, want, tanh_with(REFERENCE_BUILD, tmp_path / "c", inputs, fault)) is None


def cortex_m_inputs(inputs: np.ndarray, want: np.ndarray, n: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """n of the host inputs (the special values, the rest drawn evenly), with the host's bits."""
    specials = np.flatnonzero(np.isin(inputs & 0x7FFFFFFF, special_patterns()))
    rest = np.setdiff1d(np.arange(inputs.size), specials)
    pick = np.concatenate([specials, rest[np.linspace(0, rest.size - 1, n - specials.size).astype(int)]])
    return inputs[pick], want[pick]


def write_vectors(path: Path, inputs: np.ndarray, want: np.ndarray) -> None:
    def table(name, values):
        rows = ",\n".join("    " + ", ".join(f"0x{v:08x}u" for v in values[i:i + 8]) for i in range(0, len(values), 8))
        return f"static const uint32_t {name}[HC_TANH_N] = {{\n{rows}\n}};\n"

    path.mkdir(parents=True, exist_ok=True)
    (path / "tanh_vectors.h").write_text(
        "/* Generated by tests/test_tanh.py: inputs and the host build's hc_tanhf bits. */\n"
        f"#define HC_TANH_N {inputs.size}\n" + table("hc_tanh_in", inputs) + table("hc_tanh_want", want))


def build_firmware(cpu: str, flags: list[str], elf: Path, header_dir: Path = RUNTIME,
                   vectors: Path | None = None) -> None:
    link_ld = elf.with_suffix(".ld")  # the product's memory map for the board
    link_ld.write_text(link_script(board(TARGETS[cpu][0])), encoding="ascii")
    cmd = [tool("arm-none-eabi-gcc"), *TARGETS[cpu][1], "-O2", *WARNINGS, *flags, "-ffunction-sections",
           "-fdata-sections", "-nostartfiles", "-T", str(link_ld), "-Wl,--gc-sections", "-I",
           str(header_dir), *(["-I", str(vectors)] if vectors else []), str(STARTUP),
           str(FIRMWARE / "tanh_main.c"), "-lm", "-lc", "-lgcc", "-o", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[:3000]


def run_on_target(build: str, tmp_path: Path, inputs, want, header_dir: Path = RUNTIME) -> tuple[int, str, re.Match]:
    cpu, flags = CORTEX_M_BUILDS[build]
    write_vectors(tmp_path / "vec", inputs, want)
    elf = tmp_path / "tanh.elf"
    build_firmware(cpu, flags, elf, header_dir, tmp_path / "vec")
    rc, out = emulate(cpu, elf)
    m = FW_SUMMARY.search(out)
    assert m, f"no summary line from the emulated {cpu}: {out[-2000:]}"
    return rc, out, m


@pytest.mark.parametrize("build", CORTEX_M_BUILDS)
def test_emulated_cortex_m_gives_the_host_bits(host, tmp_path, build):
    inputs, want = cortex_m_inputs(*host)
    rc, out, m = run_on_target(build, tmp_path, inputs, want)
    n, crc, differ, first = int(m.group(1)), int(m.group(2), 16), int(m.group(3)), int(m.group(4))
    assert (n, differ, first, rc) == (inputs.size, 0, -1, 0), out[-2000:]
    assert crc == zlib.crc32(want.astype("<u4").tobytes()), out[-2000:]


def test_planted_barrier_fault_is_caught_on_the_cortex_m4f(host, tmp_path):
    inputs, want = cortex_m_inputs(*host)
    rc, out, m = run_on_target("cortex-m4f gnu17", tmp_path, inputs, want, planted(tmp_path, NO_BARRIER))
    assert rc != 0 and int(m.group(3)) > 0 and "tanh: differ at" in out, out[-2000:]


# -- what the built-in tanh pulls in from the C library -----------------------------------------

def linked(tmp_path: Path, libm: bool) -> tuple[dict[str, int], set[str], str]:
    """(section sizes, symbols, what it printed) of the minimal M4F firmware calling
    hc_tanh_action (hc_action_map of the C library's tanhf when libm)."""
    elf = tmp_path / ("libm.elf" if libm else "builtin.elf")
    build_firmware("cortex-m4f", ["-std=c99", "-ffp-contract=off", "-DHC_TANH_ACTION",
                                  *(["-DHC_TANH_LIBM"] if libm else [])], elf)
    size = subprocess.run([tool("arm-none-eabi-size"), "-A", str(elf)], capture_output=True, text=True, check=True)
    sections = {p[0]: int(p[1]) for p in (line.split() for line in size.stdout.splitlines()) if len(p) == 3
                and p[1].isdigit()}
    nm = subprocess.run([tool("arm-none-eabi-nm"), str(elf)], capture_output=True, text=True, check=True)
    symbols = {line.split()[-1] for line in nm.stdout.splitlines() if line.split()}
    return sections, symbols, emulate("cortex-m4f", elf)[1]


def test_builtin_tanh_links_no_errno_and_no_ram(tmp_path):
    sections, symbols, out = linked(tmp_path, libm=False)
    libm_sections, libm_symbols, libm_out = linked(tmp_path, libm=True)
    errno = {"__errno", "impure_data", "_impure_ptr"}
    assert sections.get(".data", 0) == 0 and sections.get(".bss", 0) == 0, sections
    assert not symbols & errno, symbols & errno
    assert "tanhf" not in symbols
    # The libm variant is the control: the same firmware with newlib's tanhf pulls errno's home in.
    assert errno <= libm_symbols and libm_sections[".data"] >= 1000, (libm_sections, libm_symbols & errno)
    t = f32(tanh_with(REFERENCE_BUILD, tmp_path / "h", bits_of([0.5])))[0]
    low, high = np.float32(-1), np.float32(1)
    want = low + (t + np.float32(1)) / np.float32(2) * (high - low)  # hc_tanh_action's order, in float32
    assert f"tanh action: {int(bits_of(want)):08x}" in out, out
    assert "tanh action: " in libm_out, libm_out
