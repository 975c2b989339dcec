"""The int8 controller against the float one: agreement, flips against the bound, closed-loop
return, action error, bytes, and emulated Cortex-M0 instructions per step.

    .venv/bin/python benchmarks/bench_quant.py [--model cartpole walker] [--seeds 10] [--no-m0]

For each bundled controller (examples/cartpole_swingup_hc8.pt, examples/walker_walk_hc8.pt):

* calibrates on the visited states of 5 deterministic float episodes, task seeds 1000-1004
  (hcexport.quant.calibrate.calibrate), so that everything below is held out;
* agreement with the float64 reference (hcexport.reference; it and float32 torch differ only
  within the certified float32 bound, ~1e-6) on the visited states of the float controller's
  episodes over task seeds 0-9, on 4,000 uniform draws inside the training ranges, and on
  1,000 points bisected onto sub-policy boundaries between such draws (verify's probe); the
  margin distribution; every flip's float margin against the quantisation bound;
* closed-loop return over task seeds 0-9 (--seeds N: 0 .. N-1) with the numpy integer policy (scheme.act) driving the
  task, beside the float controller's; and, as the task's own sensitivity, the float controller
  with a uniform +-1e-6 and +-1e-4 perturbation of every action, 5 seeded draws each, and how
  many of them keep 95 % of the float return;
* bytes: the gate's int8 weights, int32 biases, Q31 multipliers and shifts, and the whole
  .rodata of the generated C (one .c defining NAME_IMPLEMENTATION) with gcc -Os on the host
  and arm-none-eabi-gcc -Os -mcpu=cortex-m0, beside the float32 header's (`hcexport compile`);
* on the emulated Cortex-M0 (qemu-system-arm -M microbit -icount shift=0), SysTick ticks of
  each NAME_act_q call over the visited observations (c_runtime/tests/quant/quant_main.c
  -DHC_Q_COUNT, at -Os and -O2, called through a volatile function pointer), converted to
  instructions by a block of 65,536 nops, beside the float32 header's NAME_act on the same
  observations (and the int8 header's NAME_act, whose edges run in soft float).

Targets (issue 12): cartpole >= 99.5 % visited agreement and return >= 850; walker >= 95 % of
the float return; cartpole's gate <= 6 KiB and its whole .rodata <= 8 KiB; an M0 step <= 1/10 of
the float32 step, with min and max within 2 % of each other.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

MODELS = {"cartpole": REPO / "examples" / "cartpole_swingup_hc8.pt",
          "walker": REPO / "examples" / "walker_walk_hc8.pt"}
CALIBRATION_SEEDS = range(1000, 1005)
M0_VECTORS = {"cartpole": 1000, "walker": 300}
NOISE_AMPS = (1e-6, 1e-4)
NOISE_DRAWS = 5


def episodes(policy, seeds, act=None):
    from hcexport.backends import NumpyPolicy
    from hcexport.sim.rollout import rollout, single
    act = act or single(NumpyPolicy(policy))
    return [rollout(policy.env, s, act, policy.observation_keys) for s in seeds]


def rodata_bytes(compiler: list[str], art: Path, work: Path, tag: str) -> int:
    src = work / f"only-{tag}.c"
    src.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n', encoding="ascii")
    obj = work / f"only-{tag}.o"
    subprocess.run([*compiler, "-std=c99", "-Os", "-ffunction-sections", "-fdata-sections", "-I", str(art),
                    "-c", str(src), "-o", str(obj)], check=True, capture_output=True, text=True)
    size = "arm-none-eabi-size" if compiler[0].startswith("arm-") else "size"
    out = subprocess.run([size, "-A", str(obj)], check=True, capture_output=True, text=True).stdout
    return sum(int(m.group(1)) for m in re.finditer(r"^\.rodata\S*\s+(\d+)", out, re.M))


def m0_count(art: Path, vec: Path, work: Path, opt: str, float_step: bool) -> dict[str, float]:
    """Instructions per step on the emulated M0: NAME_act_q, or NAME_act on float observations
    (``float_step``) of the header in ``art``."""
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.build import build_elf, run_qemu
    extra = ("-DHC_Q_COUNT",) + (("-DHC_Q_FLOAT",) if float_step else ())
    elf = build_elf(board("microbit"), [REPO / "c_runtime" / "tests" / "quant" / "quant_main.c"], [art, vec],
                    work / f"count-{art.name}-{'act' if float_step else 'act_q'}{opt}.elf", opt=opt, extra=extra)
    rc, out = run_qemu(board("microbit"), elf, timeout_s=600)
    cal = re.search(r"calibration: 65536 nops (\d+) ticks", out)
    m = re.search(r"count: (\d+) calls, min (\d+), max (\d+), total (\d+) ticks", out)
    if rc != 0 or not cal or not m:
        raise SystemExit(f"the M0 count firmware failed (exit {rc}): {out[-2000:]}")
    per_tick = 65536 / int(cal.group(1))
    n, lo, hi, total = map(int, m.groups())
    return {"per_tick": per_tick, "min": lo * per_tick, "max": hi * per_tick, "mean": total * per_tick / n, "n": n}


def bench(name: str, run_m0: bool, work: Path, seeds: int = 10) -> dict:
    from test_quant import vectors_header

    from hcexport.commands.verify.probe import boundary_pairs
    from hcexport.formats import checkpoint
    from hcexport.quant import calibrate as cal
    from hcexport.quant import scheme
    from hcexport.targets.c_fixed.generate import render

    model = MODELS[name]
    task_seeds = range(seeds)
    policy = checkpoint.to_policy(checkpoint.load(model))
    t0 = time.time()
    float_eps = episodes(policy, task_seeds)
    calib_obs = np.concatenate([e.obs for e in episodes(policy, CALIBRATION_SEEDS)])
    t1 = time.time()
    qp = cal.calibrate(policy, calib_obs)
    t2 = time.time()
    print(f"\n== {name} ({model.name}): calibrated on {len(calib_obs)} visited states of task seeds "
          f"{CALIBRATION_SEEDS.start}-{CALIBRATION_SEEDS.stop - 1} in {t2 - t1:.1f} s; chose rounding "
          f"{qp.calibration['rounding']!r} (scores {qp.calibration['agreement']})")

    rng = np.random.default_rng(0)
    r = policy.ranges
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    random = (lo + rng.random((4000, policy.obs_dim)) * (hi - lo)).astype(np.float32)
    k_random = cal.float_forward(policy, random)[1][-1].argmax(axis=1)
    boundary = boundary_pairs(policy, random.astype(np.float64), k_random, 1000, rng)
    visited = np.concatenate([e.obs for e in float_eps])
    rep = cal.report(policy, qp, {"visited": visited, "random": random, "boundary": boundary})
    print("agreement with the float64 reference (held-out sets), margins, flips against the bound:")
    for s in rep.sets:
        mq, bq = s.margin_quantiles, s.bound_quantiles
        gaps = [f["gap"] for f in s.flip_rows]
        print(f"  {s.name:9s} n={s.count:6d}  same k {100 * s.agreement:8.4f} %  flips {s.flips:4d}, unexplained "
              f"{s.unexplained}, bound violations {s.violations}; float margin min {mq['min']:.3g} p1 {mq['p1']:.3g} "
              f"p10 {mq['p10']:.3g} median {mq['p50']:.3g}; flip bound median {bq['p50']:.3g} p99 {bq['p99']:.3g} "
              f"max {bq['max']:.3g}; at risk (margin <= bound) {s.at_risk}"
              + (f"; flips' float gap max {max(gaps):.3g}" if gaps else ""))
        if s.name == "visited":
            for f in s.flip_rows:
                print(f"      flip: step {f['index']:5d}  k {f['k']} -> {f['k_q']}  float gap {f['gap']:.4g}  "
                      f"bound {f['allowance']:.4g}  {'explained' if f['explained'] else 'UNEXPLAINED'}")
    by = {s.name: s for s in rep.sets}

    def int_act(x):
        a, k = scheme.act(qp, x[None])
        return a[0].astype(np.float64), int(k[0])

    float_ret = np.array([e.ret for e in float_eps])
    q_ret = np.array([e.ret for e in episodes(policy, task_seeds, int_act)])
    print(f"closed-loop return over task seeds {task_seeds.start}-{task_seeds.stop - 1}:")
    print(f"  float   mean {float_ret.mean():7.2f}  {np.round(float_ret, 1).tolist()}")
    print(f"  int8    mean {q_ret.mean():7.2f}  {np.round(q_ret, 1).tolist()}  ({100 * q_ret.mean() / float_ret.mean():.2f} %"
          " of float)")
    # The task's own sensitivity: the float controller with every action perturbed, uniformly in
    # +-amp, over NOISE_DRAWS seeded draws. Where the float controller itself loses the figure
    # under perturbations far below the int8 error, the figure measures chaos, not quantisation.
    for amp in NOISE_AMPS:
        kept = []
        for draw in range(NOISE_DRAWS):
            noise = np.random.default_rng(7 + draw)

            def noisy(x, noise=noise, amp=amp):
                from hcexport import reference
                a, k = reference.act(policy, x[None])
                return (np.clip(a[0] + noise.uniform(-amp, amp, policy.act_dim), policy.action_low, policy.action_high),
                        int(k[0]))

            noisy_ret = np.array([e.ret for e in episodes(policy, task_seeds, noisy)])
            kept.append(noisy_ret.mean() / float_ret.mean())
            print(f"  float, actions +-{amp:g} uniform noise (draw {draw}): mean {noisy_ret.mean():7.2f}  "
                  f"{np.round(noisy_ret, 1).tolist()} ({100 * kept[-1]:.2f} %)")
        print(f"  float, actions +-{amp:g}: {sum(k >= 0.95 for k in kept)} of {NOISE_DRAWS} draws keep >= 95 % "
              f"(min {100 * min(kept):.2f} %, max {100 * max(kept):.2f} %)")
    print(f"max |int8 action - float64 action| on visited steps with the same k: {by['visited'].max_action_error:.3g}")

    art = work / f"{name}-int8"
    art.mkdir()
    for fn, text in render(qp, policy=policy).items():
        (art / fn).write_text(text, encoding="ascii")
    float_art = work / f"{name}-float"
    subprocess.run([str(REPO / ".venv" / "bin" / "hcexport"), "compile", str(model), "-o", str(float_art)],
                   check=True, capture_output=True, text=True)
    gb = qp.gate_bytes()
    sizes = {(kind, cc): rodata_bytes(cmd, folder, work, f"{name}-{kind}-{cc}")
             for kind, folder in (("int8", art), ("float32", float_art))
             for cc, cmd in (("gcc", ["gcc"]), ("m0", ["arm-none-eabi-gcc", "-mcpu=cortex-m0", "-mthumb"]))}
    print(f"bytes: gate {sum(gb.values())} (int8 weights {gb['weights']}, int32 biases {gb['biases']}, Q31 "
          f"multipliers {gb['multipliers']}, shifts {gb['shifts']}); whole .rodata int8 gcc -Os "
          f"{sizes['int8', 'gcc']}, arm-none-eabi-gcc -Os M0 {sizes['int8', 'm0']}; float32 header "
          f"{sizes['float32', 'gcc']} / {sizes['float32', 'm0']}")
    result = {"name": name, "visited": by["visited"].agreement, "random": by["random"].agreement,
              "boundary": by["boundary"].agreement, "unexplained": rep.unexplained,
              "violations": sum(s.violations for s in rep.sets), "ret": q_ret.mean(), "float_ret": float_ret.mean(),
              "gate": sum(gb.values()), "rodata_gcc": sizes["int8", "gcc"], "rodata_m0": sizes["int8", "m0"],
              "da": by["visited"].max_action_error}
    if run_m0:
        n = M0_VECTORS[name]
        obs = visited[np.linspace(0, len(visited) - 1, n).astype(int)]
        vec = work / f"{name}-vec"
        vec.mkdir()
        (vec / "quant_vectors.h").write_text(vectors_header(qp, scheme.quantize_obs(qp, obs), obs), encoding="ascii")
        for opt in ("-Os", "-O2"):
            qi = m0_count(art, vec, work, opt, False)
            qe = m0_count(art, vec, work, opt, True)
            qf = m0_count(float_art, vec, work, opt, True)
            spread = (qi["max"] - qi["min"]) / qi["min"]
            print(f"Cortex-M0 (microbit, {qi['per_tick']:.2f} instructions per SysTick tick), {opt}, {qi['n']} visited "
                  f"observations: int8 act_q min {qi['min']:.0f} max {qi['max']:.0f} mean {qi['mean']:.0f} "
                  f"instructions (max/min - 1 = {100 * spread:.2f} %); float32 act min {qf['min']:.0f} max "
                  f"{qf['max']:.0f} mean {qf['mean']:.0f}; int8/float32 mean {qi['mean'] / qf['mean']:.4f}, "
                  f"int8 max / float32 min {qi['max'] / qf['min']:.4f}; int8 act (float edges, soft-float) mean "
                  f"{qe['mean']:.0f}")
            result[f"m0{opt}"] = (qi, qf, spread)
    print(f"({name}: {time.time() - t0:.0f} s)")
    return result


def summary(results: list[dict]) -> None:
    print("\n== against the issue's figures")
    def line(name, what, value, ok):
        print(f"  {name:8s} {what:58s} {value:>24s}  {'meets' if ok else 'SHORT'}")

    for r in results:
        if r["name"] == "cartpole":
            line(r["name"], "visited agreement >= 99.5 %", f"{100 * r['visited']:.3f} %", r["visited"] >= 0.995)
            line(r["name"], "return >= 850", f"{r['ret']:.1f}", r["ret"] >= 850)
            line(r["name"], "gate <= 6 KiB", f"{r['gate']} B", r["gate"] <= 6144)
            line(r["name"], "whole .rodata <= 8 KiB (gcc -Os / arm M0 -Os)", f"{r['rodata_gcc']} / {r['rodata_m0']} B",
                 max(r["rodata_gcc"], r["rodata_m0"]) <= 8192)
        else:
            line(r["name"], "return >= 95 % of float", f"{100 * r['ret'] / r['float_ret']:.1f} %",
                 r["ret"] >= 0.95 * r["float_ret"])
        line(r["name"], "every flip explained by the bound", f"{r['unexplained']} unexplained", r["unexplained"] == 0)
        for opt in ("-Os", "-O2"):
            if f"m0{opt}" in r:
                qi, qf, spread = r[f"m0{opt}"]
                line(r["name"], f"M0 step <= 1/10 float32 ({opt}, mean)", f"{qi['mean'] / qf['mean']:.4f}",
                     qi["mean"] <= qf["mean"] / 10)
                line(r["name"], f"M0 step min/max within 2 % ({opt})", f"{100 * spread:.2f} %", spread <= 0.02)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", nargs="+", choices=sorted(MODELS), default=["cartpole", "walker"])
    ap.add_argument("--seeds", type=int, default=10, help="task seeds 0 .. N-1 for agreement and return")
    ap.add_argument("--no-m0", action="store_true", help="skip the emulated Cortex-M0 counts")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        results = [bench(name, not args.no_m0, Path(tmp), args.seeds) for name in args.model]
    summary(results)


if __name__ == "__main__":
    main()
