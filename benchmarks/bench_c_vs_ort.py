"""Speed and size of the generated C against onnxruntime, on the bundled cartpole controller.

    .venv/bin/python benchmarks/bench_c_vs_ort.py [--model examples/cartpole_swingup_hc8.pt]

Times one NAME_act step (gate, argmax, one |A| x n product, tanh) of the C header built at
plain -O2 (no -march, no -ffast-math) by a small C timing loop, against onnxruntime's
session.run on gate.onnx alone at batch 1 (one thread), on the same visited observations.
Prints ns per step and the ratio, the same C with --tanh libm (the baseline of the built-in
tanh), plus the code and data size of the controller's object file.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

TIMER_C = r"""
#define _POSIX_C_SOURCE 199309L
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

int main(int argc, char **argv) {
    FILE *f = fopen(argv[1], "rb");
    long n = atol(argv[2]), reps = atol(argv[3]), r, i;
    float *obs = malloc(sizeof(float) * (size_t)n * HC_POLICY_OBS_DIM);
    float action[HC_POLICY_ACT_DIM];
    volatile long sink = 0;
    double best = 1e30;
    (void)argc;
    if (fread(obs, sizeof(float) * HC_POLICY_OBS_DIM, (size_t)n, f) != (size_t)n) return 1;
    for (r = 0; r < reps; ++r) {
        double t0 = now();
        for (i = 0; i < n; ++i) sink += hc_policy_act(obs + i * HC_POLICY_OBS_DIM, action);
        double dt = (now() - t0) / (double)n;
        if (dt < best) best = dt;
    }
    printf("%.1f\n", best * 1e9);
    return (int)(sink & 0);
}
"""


def visited_observations(model: Path, episodes: int = 2) -> np.ndarray:
    from hcexport.backends import TorchPolicy
    from hcexport.formats import checkpoint
    from hcexport.sim.rollout import rollout, single

    ckpt = checkpoint.load(model)
    policy = TorchPolicy(ckpt)
    return np.concatenate([rollout(ckpt.task.env, s, single(policy), ckpt.task.observation_keys).obs
                           for s in range(episodes)])


HOST_CC = "gcc"
"""The host compiler, named (not whatever `cc` is): the figures say which compiler made them."""


def compiler_version(cc: str) -> str:
    return subprocess.run([cc, "--version"], check=True, capture_output=True, text=True).stdout.splitlines()[0]


def time_c(art: Path, obs: np.ndarray, flags: list[str], work: Path) -> float:
    (work / "timer.c").write_text(TIMER_C)
    exe = work / "timer"
    subprocess.run([HOST_CC, *flags, "-I", str(art), str(work / "timer.c"), "-o", str(exe), "-lm"], check=True)
    (work / "obs.bin").write_bytes(np.ascontiguousarray(obs, np.float32).tobytes())
    out = subprocess.run([str(exe), str(work / "obs.bin"), str(len(obs)), "20"], check=True,
                         capture_output=True, text=True).stdout
    return float(out)


def time_ort(art: Path, obs: np.ndarray, reps: int = 5) -> float:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(art / "gate.onnx"), opts, providers=["CPUExecutionProvider"])
    rows = [np.ascontiguousarray(o[None], np.float32) for o in obs]
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for x in rows:
            sess.run(None, {"obs": x})
        best = min(best, (time.perf_counter() - t0) / len(rows))
    return best * 1e9


def object_size(art: Path, work: Path, cc: str, flags: list[str]) -> dict[str, int]:
    """{".text", ".rodata", ".data.rel.ro", ".data", ".bss"}: bytes of each in a translation unit
    holding the controller, each section summed with its subsections (.rodata.cst4 ...) under the
    longest family it starts with, none mixed. .data.rel.ro holds const pointers that a
    position-independent build relocates at load (the name tables): read-only after that."""
    src = work / "unit.c"
    src.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n')
    obj = work / "unit.o"
    subprocess.run([cc, *flags, "-c", "-I", str(art), str(src), "-o", str(obj)], check=True)
    out = subprocess.run(["size", "-A", str(obj)], check=True, capture_output=True, text=True).stdout
    sizes = {line.split()[0]: int(line.split()[1]) for line in out.splitlines() if line.startswith(".")}
    families = (".text", ".rodata", ".data.rel.ro", ".data", ".bss")

    def family(section: str) -> str | None:
        hits = [f for f in families if section == f or section.startswith(f + ".")]
        return max(hits, key=len) if hits else None

    return {f: sum(v for k, v in sizes.items() if family(k) == f) for f in families}


def _sizes(s: dict[str, int]) -> str:
    return ", ".join(f"{k} {v} B" for k, v in s.items())


def main() -> None:
    from hcexport.commands.compile import compile_file

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=REPO / "examples" / "cartpole_swingup_hc8.pt")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        art = work / "art"
        result = compile_file(args.model, art, target="c")
        obs = visited_observations(args.model)
        pol = result.policy
        print(f"model {args.model.name}: obs {pol.obs_dim}, act {pol.act_dim}, d_G {pol.num_subpolicies}, "
              f"gate {list(pol.gate_hidden)}, {pol.macs_per_step} MACs/step, {len(obs)} visited observations")
        print(f"host compiler: {compiler_version(HOST_CC)}")
        libm = work / "libm"
        compile_file(args.model, libm, target="c", tanh="libm")
        c_o2 = time_c(art, obs, ["-O2", "-std=c99"], work)
        c_libm = time_c(libm, obs, ["-O2", "-std=c99"], work)
        ort_ns = time_ort(art, obs)
        print(f"C  hc_policy_act, gcc -O2 (no -march, no -ffast-math): {c_o2:9.1f} ns/step")
        print(f"C  the same with --tanh libm (glibc's tanhf):         {c_libm:9.1f} ns/step "
              f"(built-in / libm: {c_o2 / c_libm:.2f}x)")
        c_native = time_c(art, obs, ["-O3", "-march=native", "-std=c99"], work)
        print(f"C  hc_policy_act, gcc -O3 -march=native (for reference): {c_native:7.1f} ns/step")
        print(f"onnxruntime session.run(gate.onnx), batch 1, 1 thread: {ort_ns:9.1f} ns/step")
        print(f"ratio onnxruntime / C -O2: {ort_ns / c_o2:.1f}x")
        for flags in (["-Os"], ["-O2"]):
            print(f"object size, {HOST_CC} {flags[0]} (x86-64 host): {_sizes(object_size(art, work, HOST_CC, flags))}")
        if shutil.which("arm-none-eabi-gcc"):
            arm = ["-Os", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]
            print(f"object size, arm-none-eabi-gcc -Os cortex-m4: "
                  f"{_sizes(object_size(art, work, 'arm-none-eabi-gcc', arm))}")


if __name__ == "__main__":
    main()
