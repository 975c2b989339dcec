"""The int8 gate on the core's DSP instructions (c_runtime/hc_runtime_q.h, issue 28): on a core
with __ARM_FEATURE_DSP (Cortex-M4F mps2-an386, M7 mps2-an500) two products per SMLAD, the weights
sign-extended in pairs by SXTB16, the hidden activations kept pair-interleaved, the requantisation
in one SMLAL; the portable C everywhere else (M3, M0) and with -DHC_Q_PORTABLE. Both must give
numpy-int8's integers (hcexport/quant/scheme.py), bit for bit:

* the layer kernels alone (c_runtime/tests/quant/dsp_main.c) on random layers of every shape
  class, inputs at -32768 and 32767, weights at +-127, shifts 0-31, accumulators that saturate the
  ReLU both ways and ties of the rounding, on each board (M4F, M7, M3, M0, rv32imac, rv32imafc,
  AArch64) and path (the portable C's four-row and one-row forms both: the M0 sums one row at a
  time at -O2, see HC_Q_ROW_BLOCKS), and the DSP path built by clang as well as GCC;
* the bundled cartpole's controller (c_runtime/tests/quant/quant_main.c): k, action_q and every
  int32 logit of 10,000 observations in the training ranges and the quantisation test sets, and
  the float action bits of the same observations, on the M4F at -O2, -Os and -O0, on the M7, the
  M3, rv32imac, rv32imafc and AArch64;
* planted faults in the DSP path only (a zero- instead of sign-extension, the repacking of the
  observation swapped, the interleaving of a hidden layer swapped, the requantisation's rounding
  constant or its sign term changed): each is caught on the M4F, and the portable build of the
  same planted runtime still passes (the plant is in the DSP path alone);
* the M4F and M7 builds do use SMLAD and SXTB16 and the M3 and M0 builds do not.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_quant import art, episodes, policy, qp, sets, vectors_header  # noqa: F401 (fixtures)

from hcexport.quant import scheme
from hcexport.targets.firmware.boards import board
from hcexport.targets.firmware.build import build_elf, link_script, run_qemu, startup_c

from conftest import REPO, WARNINGS
from faults import replace_once

QUANT_TESTS = REPO / "c_runtime" / "tests" / "quant"
DSP_MAIN = QUANT_TESTS / "dsp_main.c"
QUANT_MAIN = QUANT_TESTS / "quant_main.c"
RUNTIME = REPO / "c_runtime" / "hc_runtime_q.h"
DSP_BOARDS = ("mps2-an386", "mps2-an500")
PORTABLE_BOARDS = ("mps2-an385", "microbit")
OTHER_BOARDS = ("sifive-e", "riscv32-virt", "aarch64-virt")
"""Boards of other architectures: the portable C (RISC-V has no packed-SIMD extension in QEMU)."""

pytestmark = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None or shutil.which("qemu-system-arm") is None,
                                reason="needs arm-none-eabi-gcc and qemu-system-arm")


# -- the layer kernels -------------------------------------------------------------------------

def _layer(rng, n_in: int, n_out: int, regime: str) -> dict[str, np.ndarray]:
    """One random int8 layer within the scheme's proven ranges (|bias| <= bias_limit)."""
    limit = scheme.bias_limit(n_in)
    if regime == "ties":  # small integers, small shifts: the rounding's ties are frequent
        w = rng.integers(-3, 4, (n_out, n_in))
        b = rng.integers(-64, 65, n_out)
        m = rng.choice([1 << 30, 3 << 29, (1 << 31) - 1, 1 << 29, 12345], n_out)
        e = rng.integers(0, 5, n_out)
    else:
        w = rng.integers(-127, 128, (n_out, n_in))
        if regime == "extreme":
            w = np.where(rng.random((n_out, n_in)) < 0.5, -127, 127)
        b = rng.integers(-limit, limit + 1, n_out)
        b[rng.random(n_out) < 0.2] = limit * rng.choice([-1, 1])
        m = rng.integers(0, 2**31, n_out)
        m[rng.random(n_out) < 0.1] = (1 << 31) - 1
        m[rng.random(n_out) < 0.05] = 0
        e = rng.integers(0, 32, n_out)
    if rng.random() < 0.5:  # one shift for every channel, as calibration mostly gives
        e[:] = e[0]
    return {"w": w.astype(np.int64), "b": b.astype(np.int64), "m": m.astype(np.int64), "e": e.astype(np.int64)}


def _forward(layer: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    acc = layer["w"] @ x + layer["b"]
    assert (np.abs(acc) <= scheme.INT32_MAX).all()
    return scheme.requantize(acc, layer["m"], layer["e"])


def kernel_cases(seed: int = 28, count: int = 360) -> str:
    """dsp_cases.h: ``count`` random layer pairs and numpy's integers for them. Every int8 table
    lies at an arbitrary byte offset of one array and every input at an arbitrary int16 offset of
    another, so the unaligned loads are exercised too."""
    rng = np.random.default_rng(seed)
    shapes = [(5, 64, 8), (64, 64, 8), (4, 4, 4), (8, 8, 1), (1, 1, 1), (3, 7, 2), (24, 16, 9), (16, 12, 5)]
    w_bytes: list[int] = []
    x_words: list[int] = []
    rows = []
    tables = []
    for c in range(count):
        if c < len(shapes):
            n_in, n_mid, n_out = shapes[c]
        else:
            n_in, n_mid, n_out = (int(v) for v in rng.integers(1, 25, 3))
        regime = ("random", "extreme", "ties")[c % 3]
        l0, l1 = _layer(rng, n_in, n_mid, regime), _layer(rng, n_mid, n_out, regime)
        x = rng.integers(-32768, 32768, n_in)
        x[rng.random(n_in) < 0.2] = -32768
        x[rng.random(n_in) < 0.2] = 32767
        if regime == "ties":
            x = rng.integers(-8, 9, n_in)
        direct = _forward(l0, x)
        h = np.clip(direct, 0, scheme.ACT_Q_MAX)
        logits = _forward(l1, h)
        offsets = {}
        for key, layer in (("w0", l0), ("w1", l1)):
            w_bytes += [0] * int(rng.integers(0, 4))
            offsets[key] = len(w_bytes)
            w_bytes += layer["w"].ravel().tolist()
        x_words += [0] * int(rng.integers(0, 2))
        offsets["x"] = len(x_words)
        x_words += x.tolist()

        def arr(ctype: str, name: str, values, c: int = c) -> str:
            tables.append(f"static const {ctype} {name}_{c}[] = {{{', '.join(str(int(v)) for v in values)}}};")
            return f"{name}_{c}"

        stride0, stride1 = (0 if (layer["e"] == layer["e"][0]).all() else 1 for layer in (l0, l1))
        fields = [str(n_in), str(n_mid), str(n_out), f"hc_dc_x + {offsets['x']}", f"hc_dc_w + {offsets['w0']}",
                  arr("int32_t", "b0", l0["b"]), arr("int32_t", "m0", l0["m"]),
                  arr("int8_t", "e0", l0["e"][:1] if stride0 == 0 else l0["e"]), str(stride0),
                  f"hc_dc_w + {offsets['w1']}", arr("int32_t", "b1", l1["b"]), arr("int32_t", "m1", l1["m"]),
                  arr("int8_t", "e1", l1["e"][:1] if stride1 == 0 else l1["e"]), str(stride1),
                  arr("int32_t", "logits", logits), arr("int32_t", "direct", direct)]
        rows.append("    {" + ", ".join(fields) + "}")
    int32_min = "(-2147483647 - 1)"
    text = "\n".join(tables).replace(str(-2**31), int32_min)
    return (f"#define HC_DC_N {count}\n#define HC_DC_MAX 64\n"
            "typedef struct {\n    size_t in, mid, out;\n    const int16_t *x;\n    const int8_t *w0;\n"
            "    const int32_t *b0, *m0;\n    const int8_t *e0;\n    size_t stride0;\n    const int8_t *w1;\n"
            "    const int32_t *b1, *m1;\n    const int8_t *e1;\n    size_t stride1;\n"
            "    const int32_t *logits, *direct;\n} hc_dc_case;\n"
            f"static const int8_t hc_dc_w[] = {{{', '.join(map(str, w_bytes))}}};\n"
            f"static const int16_t hc_dc_x[] = {{{', '.join(map(str, x_words))}}};\n"
            f"{text}\nstatic const hc_dc_case hc_dc_cases[HC_DC_N] = {{\n" + ",\n".join(rows) + "\n};\n")


CASES = 360
"""Cases a board runs (the micro:bit's 256 KB of flash hold the first SMALL_CASES)."""
SMALL_CASES = 120


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("dsp_cases")
    (folder / "dsp_cases.h").write_text(kernel_cases(count=CASES), encoding="ascii")
    return folder


@pytest.fixture(scope="module")
def small_cases(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("dsp_small_cases")
    (folder / "dsp_cases.h").write_text(kernel_cases(count=SMALL_CASES), encoding="ascii")
    return folder


def run_kernels(board_name: str, runtime_dir: Path, cases_dir: Path, out: Path, opt: str = "-O2",
                extra: tuple[str, ...] = ()) -> tuple[int, str]:
    b = board(board_name)
    elf = build_elf(b, [DSP_MAIN], [runtime_dir, cases_dir], out, opt, extra)
    return run_qemu(b, elf, 120, icount=False)


KERNEL_BUILDS = {**{f"{name} {opt}": (name, opt, ()) for name in DSP_BOARDS for opt in ("-O2", "-Os")},
                 "mps2-an386 -O0": ("mps2-an386", "-O0", ()),
                 "mps2-an386 -O2 portable": ("mps2-an386", "-O2", ("-DHC_Q_PORTABLE",)),
                 "mps2-an386 -O2 -mno-unaligned-access": ("mps2-an386", "-O2", ("-mno-unaligned-access",)),
                 **{f"{name} {opt}": (name, opt, ()) for name in PORTABLE_BOARDS + OTHER_BOARDS
                    for opt in ("-O2", "-Os")}}


@pytest.mark.parametrize("build", KERNEL_BUILDS)
def test_layer_kernels_match_numpy_on_every_shape(cases, small_cases, tmp_path, build):
    name, opt, extra = KERNEL_BUILDS[build]
    tools = board(name).toolchain
    if shutil.which(tools.cc) is None or shutil.which(tools.qemu) is None:
        pytest.skip(f"needs {tools.cc} and {tools.qemu}")
    count = SMALL_CASES if name == "microbit" else CASES
    rc, out = run_kernels(name, RUNTIME.parent, small_cases if name == "microbit" else cases, tmp_path / "dsp.elf",
                          opt, extra)
    m = re.search(r"dsp: (\d+) cases, (\d+) differ, path (\w+)", out)
    want_path = "dsp" if name in DSP_BOARDS and not extra else "portable"
    assert m and (int(m.group(1)), int(m.group(2)), m.group(3)) == (count, 0, want_path) and rc == 0, out[-3000:]


THUMB = ["--target=thumbv7em-none-eabihf", "-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]


CLANG_BUILDS = {"-O2 -munaligned-access": ("-O2", ("-munaligned-access",), "dsp"),
                "-Os -munaligned-access": ("-Os", ("-munaligned-access",), "dsp"),
                "-O2 (clang's bare-metal default: no unaligned access)": ("-O2", (), "portable")}


@pytest.mark.skipif(shutil.which("clang") is None, reason="needs clang")
@pytest.mark.parametrize("build", CLANG_BUILDS)
def test_clang_builds_the_dsp_path_with_the_same_bits(cases, tmp_path, build):
    """The inline assembly as clang's integrated assembler reads it: dsp_main.c and startup.c by
    clang for thumbv7em (freestanding, no C library), linked with libgcc alone, on the M4F. clang
    allows unaligned access on a bare-metal target only when told (-munaligned-access); without
    it the portable C runs, with the same bits."""
    opt, extra, path = CLANG_BUILDS[build]
    b = board("mps2-an386")
    objs = []
    for src in (startup_c(), DSP_MAIN):
        obj = tmp_path / f"{src.stem}.o"
        proc = subprocess.run(["clang", *THUMB, *extra, "-std=c99", opt, "-ffreestanding", "-nostdlib", *WARNINGS,
                               "-I", str(RUNTIME.parent), "-I", str(cases), "-c", str(src), "-o", str(obj)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[:2000]
        objs.append(obj)
    (tmp_path / "link.ld").write_text(link_script(b), encoding="ascii")
    elf = tmp_path / "dsp.elf"
    subprocess.run(["arm-none-eabi-gcc", *b.cflags, "-nostdlib", "-T", str(tmp_path / "link.ld"), *map(str, objs),
                    "-lgcc", "-o", str(elf)], check=True, capture_output=True, text=True, timeout=120)
    rc, out = run_qemu(b, elf, 120, icount=False)
    assert rc == 0 and f"dsp: {CASES} cases, 0 differ, path {path}" in out, out[-3000:]


# -- planted faults in the DSP path ------------------------------------------------------------

DSP_PLANTS = {
    "odd bytes zero-extended in the loop": (  # the last row's, in each group of four of the asm loop
        '"sxtb16 %[v], %[v], ror #8\\n\\t" \\\n    "smlad %[a2], %[s], %[x02], %[a2]\\n\\t" \\\n'
        '    "smlad %[a2], %[v], %[x13], %[a2]\\n\\t"\n',
        '"uxtb16 %[v], %[v], ror #8\\n\\t" \\\n    "smlad %[a2], %[s], %[x02], %[a2]\\n\\t" \\\n'
        '    "smlad %[a2], %[v], %[x13], %[a2]\\n\\t"\n'),
    "even bytes zero-extended": ('__asm__("sxtb16 %0, %1" : "=r"(r) : "r"(w));',
                                 '__asm__("uxtb16 %0, %1" : "=r"(r) : "r"(w));'),
    "observation pairs swapped": ("*x02 = interleaved ? a : hc_q_pack_lo(a, b);",
                                  "*x02 = interleaved ? a : hc_q_pack_hi(a, b);"),
    "hidden layer not interleaved": ("const size_t mid = relu ? 2u : 1u, other = relu ? 1u : 2u;",
                                     "const size_t mid = 1u, other = 2u;"),
    "requantisation rounding constant": ('"orr %[lo], %[lo], #0x40000000\\n\\t"',
                                         '"orr %[lo], %[lo], #0x20000000\\n\\t"'),
    "requantisation sign term dropped": ('"add %[hi], %[k], %[acc], asr #31\\n\\t"', '"add %[hi], %[k], #0\\n\\t"'),
}


def planted_runtime(folder: Path, plant: str) -> Path:
    folder.mkdir()
    old, new = DSP_PLANTS[plant]
    (folder / "hc_runtime_q.h").write_text(replace_once(RUNTIME.read_text(encoding="ascii"), old, new),
                                           encoding="ascii")
    return folder


@pytest.mark.parametrize("plant", DSP_PLANTS)
def test_a_planted_fault_in_the_dsp_path_is_caught(cases, tmp_path, plant):
    rt = planted_runtime(tmp_path / "rt", plant)
    rc, out = run_kernels("mps2-an386", rt, cases, tmp_path / "dsp.elf")
    m = re.search(r"dsp: (\d+) cases, (\d+) differ, path dsp", out)
    assert m and int(m.group(2)) > 0 and rc != 0 and "differ: case" in out, f"{plant} went unnoticed: {out[-2000:]}"
    rc, out = run_kernels("mps2-an386", rt, cases, tmp_path / "portable.elf", extra=("-DHC_Q_PORTABLE",))
    assert rc == 0 and f"{CASES} cases, 0 differ, path portable" in out, out[-2000:]


# -- the bundled controller ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def observations(policy, qp, sets, tmp_path_factory) -> Path:  # noqa: F811 (fixtures)
    """quant_vectors.h of 10,000 observations in the training ranges (seeded) plus every
    quantisation test set (saturating, boundary, special, int16 extremes), float and int16."""
    rng = np.random.default_rng(2028)
    r = policy.ranges
    inside = (r.min + rng.random((10_000, policy.obs_dim)) * (r.max - r.min)).astype(np.float32)
    floats = np.concatenate([inside, *sets["floats"].values()])
    obs_q = np.concatenate([scheme.quantize_obs(qp, inside), sets["obs_q"]])
    n = min(len(floats), len(obs_q))
    folder = tmp_path_factory.mktemp("dsp_vectors")
    (folder / "quant_vectors.h").write_text(vectors_header(qp, obs_q[:n], floats[:n]), encoding="ascii")
    return folder


CONTROLLER_BUILDS = {"mps2-an386 -O2": ("mps2-an386", "-O2"), "mps2-an386 -Os": ("mps2-an386", "-Os"),
                     "mps2-an386 -O0": ("mps2-an386", "-O0"), "mps2-an500 -Os": ("mps2-an500", "-Os"),
                     "mps2-an385 -Os": ("mps2-an385", "-Os"), "sifive-e -Os": ("sifive-e", "-Os"),
                     "riscv32-virt -O2": ("riscv32-virt", "-O2"), "aarch64-virt -O2": ("aarch64-virt", "-O2")}
"""The micro:bit's 256 KB of flash do not hold these vectors: tests/test_quant.py runs 1,500 there."""


@pytest.mark.parametrize("build", CONTROLLER_BUILDS)
def test_the_controller_gives_numpy_int8s_bits_on_10000_observations(art, observations, tmp_path, build):  # noqa: F811
    name, opt = CONTROLLER_BUILDS[build]
    b = board(name)
    if shutil.which(b.toolchain.cc) is None or shutil.which(b.toolchain.qemu) is None:
        pytest.skip(f"needs {b.toolchain.cc} and {b.toolchain.qemu}")
    elf = build_elf(b, [QUANT_MAIN], [art, observations], tmp_path / "quant.elf", opt, ("-DHC_Q_LOGITS", "-DHC_Q_EDGES"))
    rc, out = run_qemu(b, elf, 300, icount=False)
    m = re.search(r"quant: (\d+) vectors, (\d+) differ", out)
    assert m and int(m.group(1)) >= 10_000 and int(m.group(2)) == 0 and rc == 0, out[-3000:]


def disassembly(folder_of_art: Path, board_name: str, folder: Path) -> str:
    b = board(board_name)
    src = folder / "only.c"
    src.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n', encoding="ascii")
    obj = folder / f"{board_name}.o"
    subprocess.run(["arm-none-eabi-gcc", *b.cflags, "-std=c99", "-O2", "-I", str(folder_of_art), "-c", str(src), "-o",
                    str(obj)], check=True, capture_output=True, text=True)
    out = subprocess.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(obj)], capture_output=True,
                         text=True, check=True).stdout
    return "\n".join(line.split("\t", 1)[1] for line in out.splitlines() if re.match(r"^\s+[0-9a-f]+:\t", line))


def test_the_dsp_cores_use_smlad_and_the_others_do_not(art, tmp_path):  # noqa: F811 (the fixture)
    for name in DSP_BOARDS:
        code = disassembly(art, name, tmp_path)
        assert re.search(r"^smlad\b", code, re.M) and re.search(r"^sxtb16\b", code, re.M), name
    for name in PORTABLE_BOARDS:
        code = disassembly(art, name, tmp_path)
        assert not re.search(r"^(smlad|sxtb16)\b", code, re.M), name


# -- what it costs (emulated instructions, deterministic under -icount) ---------------------------

def step_ticks(art_dir: Path, vectors: Path, out: Path, opt: str, extra: tuple[str, ...] = ()) -> int:
    """SysTick ticks of every hc_policy_act call on the float observations (quant_main.c
    -DHC_Q_COUNT -DHC_Q_FLOAT), on the M4F under -icount: 40 instructions a tick."""
    b = board("mps2-an386")
    elf = build_elf(b, [QUANT_MAIN], [art_dir, vectors], out, opt, ("-DHC_Q_COUNT", "-DHC_Q_FLOAT", *extra))
    rc, text = run_qemu(b, elf, 300, icount=True)
    m = re.search(r"count: (\d+) calls, min (\d+), max (\d+), total (\d+) ticks", text)
    assert rc == 0 and m, text[-2000:]
    return int(m.group(4))


@pytest.mark.parametrize("opt", ["-O2", "-Os"])
def test_the_m4f_int8_step_costs_at_most_three_quarters_of_the_float32_step(art, observations, tmp_path, opt):  # noqa: F811
    """Issue 28's target on emulated Cortex-M4F, the same flags: hc_policy_act of the int8 header
    takes at most 0.75x the instructions of the float32 header's over the same 10,000+
    observations; and the DSP path is what does it: the portable C on the same core takes more
    than 1.5 times as many (the control)."""
    from hcexport.commands.compile import compile_file
    compile_file(REPO / "examples" / "cartpole_swingup_hc8.pt", tmp_path / "f32")
    int8 = step_ticks(art, observations, tmp_path / "q8.elf", opt)
    float32 = step_ticks(tmp_path / "f32", observations, tmp_path / "f32.elf", opt)
    portable = step_ticks(art, observations, tmp_path / "portable.elf", opt, ("-DHC_Q_PORTABLE",))
    assert int8 <= 0.75 * float32, (int8, float32)
    assert portable > 1.5 * int8, (portable, int8)
