"""The int8 step against CMSIS-NN's arm_fully_connected_s8 chain and the float32 header, on
emulated Cortex-M4F (qemu mps2-an386, -icount: instructions, not cycles), issue 28:

    .venv/bin/python benchmarks/bench_int8_cmsis.py --cmsis-nn DIR [--model examples/cartpole_swingup_hc8.pt]

DIR is a checkout of https://github.com/ARM-software/CMSIS-NN (its Include/ and Source/); hcexport
neither ships nor builds it otherwise. For -O2 and -Os, with the board's flags and the strict
warnings of every hcexport firmware (CMSIS-NN's own sources with warnings off):

* hcexport int8: `hcexport firmware INT8-ARTIFACT --board mps2-an386 --opt O --run`, the median
  emulated instructions of `hc_policy_act` (float edges, gate, sub-policy, tanh table, action) and
  of `hc_policy_act_q` (integers in and out) over the 1,000 observations in the training ranges;
* hcexport float32: the same for the float32 artifact of the same checkpoint;
* CMSIS-NN: benchmarks/cmsis_nn_chain.c, the gate's layer shapes (the artifact's own int8 weights)
  through arm_fully_connected_s8 with int8 activations and the first maximal logit, timed one
  call at a time by the same timer (c_runtime/firmware/hc_measure.c) over 1,000 int8 inputs. It is
  the gate alone: no float edge, no sub-policy, no tanh.

Prints each median and the ratios int8 / CMSIS-NN and int8 / float32 (targets: at most 0.6 and
0.75).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
CHAIN = REPO / "benchmarks" / "cmsis_nn_chain.c"
FIRMWARE = REPO / "c_runtime" / "firmware"
BOARD = "mps2-an386"
OPTS = ("-O2", "-Os")
CMSIS_SOURCES = ("Source/FullyConnectedFunctions/arm_fully_connected_s8.c",
                 "Source/NNSupportFunctions/arm_nn_vec_mat_mult_t_s8.c")
TARGETS = {"cmsis": 0.6, "float": 0.75}


def chain_data(qp, n: int, rng) -> str:
    """cmsis_chain_data.h: the gate's shapes and int8 weights, a bias, multiplier and shift per
    layer in CMSIS-NN's conventions (shift < 0: a right shift), n int8 inputs."""
    layers = qp.layers
    lines = [f"#define HC_CN_LAYERS {len(layers)}", f"#define HC_CN_N {n}",
             f"#define HC_CN_MAX {max(layer.out_dim for layer in layers)}", f"#define HC_CN_IN_DIM {layers[0].in_dim}"]
    for i, layer in enumerate(layers):
        lines.append(f"static const int8_t hc_cn_w{i}[] = {{{', '.join(map(str, layer.weight.ravel().tolist()))}}};")
        bias = rng.integers(-2000, 2001, layer.out_dim)
        lines.append(f"static const int32_t hc_cn_b{i}[] = {{{', '.join(map(str, bias.tolist()))}}};")
    idx = range(len(layers))
    lines += [f"static const int8_t *const hc_cn_weights[] = {{{', '.join(f'hc_cn_w{i}' for i in idx)}}};",
              f"static const int32_t *const hc_cn_biases[] = {{{', '.join(f'hc_cn_b{i}' for i in idx)}}};",
              f"static const int32_t hc_cn_in[] = {{{', '.join(str(layer.in_dim) for layer in layers)}}};",
              f"static const int32_t hc_cn_out[] = {{{', '.join(str(layer.out_dim) for layer in layers)}}};",
              # a realistic per-tensor requantisation: about 2^-8, as the int8 layers' scales
              f"static const int32_t hc_cn_multiplier[] = {{{', '.join(['1518500250'] * len(layers))}}};",
              f"static const int32_t hc_cn_shift[] = {{{', '.join(['-8'] * len(layers))}}};"]
    x = rng.integers(-128, 128, (n, layers[0].in_dim))
    words = -(-layers[0].in_dim // 4)
    rows = ",\n".join("    {.q = {" + ", ".join(map(str, r.tolist())) + "}}" for r in x)
    lines += [f"static const union {{ float f[{words}]; int8_t q[{4 * words}]; }} hc_cn_inputs[HC_CN_N] = {{\n{rows}\n}};"]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cmsis-nn", type=Path, help="a checkout of ARM-software/CMSIS-NN (Include/, Source/)")
    ap.add_argument("--model", type=Path, default=REPO / "examples" / "cartpole_swingup_hc8.pt")
    args = ap.parse_args()
    root = args.cmsis_nn
    if root is None or not all((root / s).is_file() for s in CMSIS_SOURCES) or not (root / "Include").is_dir():
        print("bench_int8_cmsis: needs --cmsis-nn DIR, a checkout of https://github.com/ARM-software/CMSIS-NN "
              f"holding Include/ and {', '.join(CMSIS_SOURCES)} (got {root}); hcexport does not ship it",
              file=sys.stderr)
        return 2
    from hcexport import trusted
    from hcexport.commands.compile import compile_file
    from hcexport.commands.firmware import run_project
    from hcexport.targets.firmware import build
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.project import Project

    b = board(BOARD)
    commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "(not a git checkout)"
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        compile_file(args.model, work / "f32")
        compile_file(args.model, work / "q8", precision="int8")
        checked = {kind: trusted.open_artifact(work / kind) for kind in ("f32", "q8")}
        data = work / "data"
        data.mkdir()
        (data / "cmsis_chain_data.h").write_text(chain_data(checked["q8"].quant, 1000, np.random.default_rng(28)),
                                                 encoding="ascii")
        for opt in OPTS:
            for kind in ("f32", "q8"):
                folder = work / f"{kind}{opt}"
                folder.mkdir()
                proj = Project(checked[kind].policy, checked[kind].files, "hc_policy", b, opt, int8=kind == "q8")
                for name, text in proj.files().items():
                    (folder / name).write_bytes(text)
                r = run_project(folder, b, "hc_policy", timeout_s=300, int8=kind == "q8")
                assert r["pass"], f"{kind} {opt}: the firmware failed its self-test or CRC"
                rows[(kind, opt)] = r["steps"]["in_range"]["median"]
                if kind == "q8":
                    rows[("q8_act_q", opt)] = r["steps"]["act_q"]["median"]
            elf = build.build_elf(b, [CHAIN, *(root / s for s in CMSIS_SOURCES), FIRMWARE / "hc_measure.c"],
                                  [root / "Include", data, FIRMWARE], work / f"cmsis{opt}.elf", opt,
                                  (*b.timer_defines, "-w"))
            code = subprocess.run([build.tool("arm-none-eabi-objdump"), "-d", str(elf)], capture_output=True,
                                  text=True, check=True).stdout
            assert re.search(r"\tsmlad\s", code), "CMSIS-NN was built without its DSP path (no SMLAD)"
            out = build.run_qemu(b, elf, 300, icount=True)[1]
            m = re.search(r"steps cmsis_nn: n (\d+), min (\d+), median (\d+), max (\d+)", out)
            assert m, out[-2000:]
            rows[("cmsis", opt)] = int(m.group(3))
    print(f"Emulated Cortex-M4F (qemu {b.qemu_machine}, -icount shift=0: instructions, not cycles), {args.model.name}, "
          f"median instructions per step; CMSIS-NN {commit}, arm_fully_connected_s8 chain (the gate alone, built "
          "with its DSP path: SMLAD)")
    print(f"{'opt':4} {'int8 act':>9} {'int8 act_q':>11} {'float32 act':>12} {'CMSIS-NN':>9}  "
          f"{'int8/CMSIS-NN':>14} {'int8/float32':>13}")
    ok = True
    for opt in OPTS:
        q, qq, f, c = rows[("q8", opt)], rows[("q8_act_q", opt)], rows[("f32", opt)], rows[("cmsis", opt)]
        ok &= q / c <= TARGETS["cmsis"] and q / f <= TARGETS["float"]
        print(f"{opt:4} {q:>9,} {qq:>11,} {f:>12,} {c:>9,}  {q / c:>13.3f}x {q / f:>12.3f}x")
    print(f"targets: int8/CMSIS-NN <= {TARGETS['cmsis']}, int8/float32 <= {TARGETS['float']}: "
          f"{'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
