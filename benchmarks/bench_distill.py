"""Decision-tree gates of depth 1..8 distilled from an HC policy: fidelity, return, size, cost.

    .venv/bin/python benchmarks/bench_distill.py [--model examples/cartpole_swingup_hc8.pt]
        [--depths 1-8] [--iterations 12] [--episodes 5] [--weighting margin] [--select-episodes 10]
        [--compare-weighting 3,4]
        [--test-episodes 50] [--out benchmarks/out/distill]

For each depth D, ``hcexport distill MODEL --max-depth D --iterations I --weighting W`` (the
library call, the same code) writes out/tree_dD.pt; then:

* fidelity: the share of the tree's own visited states (its closed loop, task seeds 0-9) where it
  picks the neural gate's k; also on the neural policy's visited states;
* return over task seeds 0-9 (they chose nothing: the iterate is chosen on seeds 100-109, the data
  come from seeds 10000 on), and over --test-episodes more held-out seeds from 1000;
* leaves, and the mean number of comparisons per step on those states;
* the C gate's flash and emulated instructions: `hcexport firmware ART --board mps2-an386 --run`
  (Cortex-M4F, arm-none-eabi-gcc -Os, newlib-nano; QEMU -icount, not cycles) of the tree's
  artifact, of the neural policy's (the MLP gate), and of a one-leaf tree (the same controller
  with no gate at all); the gate's cost is each one's controller minus the one-leaf one, measured
  with the same tool, so the tree and the MLP gate are compared like for like.

With --compare-weighting, those depths are also distilled with the other weighting (none vs
margin), and both returns are printed. Writes out/results.json, out/table.md and out/depths.png.
Timings are not measured here (the machine is shared); the figures are deterministic (task seeds,
the learner's random_state).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
BOARD = "mps2-an386"


def firmware(policy, work: Path, tag: str) -> dict:
    """Controller flash, its self-test share, and emulated instructions per step of `hcexport firmware --run`."""
    from hcexport import trusted
    from hcexport.commands.compile import compile_policy
    from hcexport.commands.firmware import run_project
    from hcexport.sim import contract
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.project import Project

    if policy.sensors is None:
        policy = dataclasses.replace(policy, sensors=contract.for_policy(policy))
    art = work / f"art-{tag}"
    compile_policy(policy, art)
    checked = trusted.open_artifact(art)
    b = board(BOARD)
    folder = work / f"fw-{tag}"
    folder.mkdir()
    for name, data in Project(checked.policy, checked.files, "hc_policy", b, "-Os").files().items():
        (folder / name).write_bytes(data)
    r = run_project(folder, b, "hc_policy", timeout_s=300)
    assert r["pass"], f"the firmware of {tag} did not pass its self-test"
    steps = r["steps"]["in_range"]
    return {"flash": r["flash"]["controller"], "selftest_flash": r["flash"]["selftest_symbols"],
            "instructions_median": steps["median"], "instructions_min": steps["min"], "instructions_max": steps["max"],
            "resolution": r.get("timer", {}).get("instructions_per_tick")}


def returns(policy, env: str, seeds) -> list[float]:
    from hcexport.commands.distill.run import episodes

    return [e.ret for e in episodes(policy, env, seeds, None)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "examples" / "cartpole_swingup_hc8.pt")
    ap.add_argument("--depths", default="1-8")
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--weighting", default="margin")
    ap.add_argument("--select-episodes", type=int, default=10, help="held-out seeds from 100 the iterate is chosen on")
    ap.add_argument("--compare-weighting", default="3,4", help="depths also run with the other weighting ('' for none)")
    ap.add_argument("--test-episodes", type=int, default=50)
    ap.add_argument("--test-seed", type=int, default=1000)
    ap.add_argument("--no-firmware", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "distill")
    args = ap.parse_args()

    from hcexport.commands.distill.run import DistillOptions, distill, episodes, fidelity_record, gated
    from hcexport.formats import checkpoint
    from hcexport.tree import from_nested

    a, _, b = args.depths.partition("-")
    depths = list(range(int(a), int(b or a) + 1))
    compare = [int(d) for d in args.compare_weighting.split(",") if d.strip()]
    args.out.mkdir(parents=True, exist_ok=True)
    neural = checkpoint.to_policy(checkpoint.load(args.model))
    env = neural.env
    test_seeds = range(args.test_seed, args.test_seed + args.test_episodes)
    rows, weighting_rows = [], []
    with tempfile.TemporaryDirectory(prefix="bench-distill-") as tmp:
        work = Path(tmp)
        base = {"depth": "MLP", "leaves": None, "return_0_9": float(np.mean(returns(neural, env, range(10)))),
                "return_test": float(np.mean(test := returns(neural, env, test_seeds))), "return_test_min": min(test),
                "fidelity_own": 1.0}
        if not args.no_firmware:
            base["firmware"] = firmware(neural, work, "mlp")
            none = firmware(gated(neural, from_nested(("leaf", 0))), work, "no-gate")
            base["gate_flash"] = base["firmware"]["flash"] - none["flash"]
            base["gate_instructions"] = base["firmware"]["instructions_median"] - none["instructions_median"]
        print(f"neural: return {base['return_0_9']:.1f} (seeds 0-9), {base['return_test']:.1f} (seeds "
              f"{test_seeds[0]}-{test_seeds[-1]})", flush=True)
        runs = [(d, args.weighting) for d in depths] + [(d, "none" if args.weighting == "margin" else "margin")
                                                        for d in compare]
        for d, w in runs:
            out = args.out / f"tree_d{d}{'' if w == args.weighting else '_' + w}.pt"
            command = (f"hcexport distill {args.model.name} --max-depth {d} --iterations {args.iterations} "
                       f"--episodes {args.episodes} --weighting {w} --select-episodes {args.select_episodes} "
                       f"-o {out.name}")
            r = distill(DistillOptions(model=args.model, output=out, max_depth=d, iterations=args.iterations,
                                       episodes=args.episodes, weighting=w, select_episodes=args.select_episodes,
                                       force=True, command=command))
            p = r.policy
            x = np.concatenate([e.obs for e in episodes(p, env, range(10), None)])
            path_len = float(np.mean([len(p.tree.paths()[int(j)]) for j in p.tree.leaf_of(x)]))
            test = returns(p, env, test_seeds)
            row = {"depth": d, "weighting": w, "leaves": p.tree.leaves, "tree_depth": p.tree.depth,
                   "chosen_iteration": r.chosen.iteration, "selection_return": r.chosen.selection_return,
                   "return_0_9": float(np.mean(r.eval_returns)), "return_test": float(np.mean(test)),
                   "return_test_min": min(test), "fidelity_own": r.eval_fidelity, "fidelity_neural": r.neural_fidelity,
                   "fidelity_check": fidelity_record(p, x)["fidelity"], "comparisons_per_step": path_len,
                   "history": [it.selection_return for it in r.history], "command": command}
            if w != args.weighting:
                weighting_rows.append(row)
            else:
                if not args.no_firmware:
                    row["firmware"] = fw = firmware(p, work, f"d{d}")
                    row["gate_flash"] = fw["flash"] - none["flash"]
                    row["gate_instructions"] = fw["instructions_median"] - none["instructions_median"]
                rows.append(row)
            print(f"depth {d} ({w}): {row['leaves']} leaves, return {row['return_0_9']:.1f} (0-9) "
                  f"{row['return_test']:.1f} (test, min {row['return_test_min']:.1f}), fidelity "
                  f"{100 * row['fidelity_own']:.1f} %" + (f", gate {row['gate_flash']} B flash, "
                                                         f"{row['gate_instructions']} instructions" if "gate_flash" in row
                                                         else ""), flush=True)
    lines = ["| depth | leaves | fidelity (own states, seeds 0-9) | return seeds 0-9 | return seeds "
             f"{test_seeds[0]}-{test_seeds[-1]} (min) | comparisons/step | C gate flash B | C gate instructions/step |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['depth']} | {r['leaves']} | {100 * r['fidelity_own']:.1f} % | {r['return_0_9']:.1f} | "
                     f"{r['return_test']:.1f} ({r['return_test_min']:.1f}) | {r['comparisons_per_step']:.2f} | "
                     f"{r.get('gate_flash', '-')} | {r.get('gate_instructions', '-')} |")
    lines.append(f"| MLP {list(neural.gate_hidden)} | - | 100 % | {base['return_0_9']:.1f} | {base['return_test']:.1f} "
                 f"({base['return_test_min']:.1f}) | - | {base.get('gate_flash', '-')} | {base.get('gate_instructions', '-')} |")
    if weighting_rows:
        lines += ["", "| depth | weighting | return seeds 0-9 | return test | fidelity |", "|---|---|---|---|---|"]
        for r in sorted(rows + weighting_rows, key=lambda r: (r["depth"], r["weighting"])):
            if r["depth"] in compare:
                lines.append(f"| {r['depth']} | {r['weighting']} | {r['return_0_9']:.1f} | {r['return_test']:.1f} | "
                             f"{100 * r['fidelity_own']:.1f} % |")
    table = "\n".join(lines)
    print(table)
    (args.out / "table.md").write_text(table + "\n")
    (args.out / "results.json").write_text(json.dumps({"model": str(args.model), "neural": base, "rows": rows,
                                                       "weighting": weighting_rows}, indent=2) + "\n")
    plot(rows, base, args.out / "depths.png")


def plot(rows: list[dict], base: dict, path: Path) -> None:
    from matplotlib.figure import Figure

    d = [r["depth"] for r in rows]
    fig = Figure(figsize=(10, 3.6))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(d, [r["return_0_9"] for r in rows], "o-", label="return, seeds 0-9")
    ax.plot(d, [r["return_test"] for r in rows], "s--", label="return, held-out test seeds")
    ax.axhline(base["return_0_9"], color="gray", lw=1, label="neural HC (MLP gate)")
    ax.axhline(0.95 * base["return_0_9"], color="gray", lw=1, ls=":", label="95 % of it")
    ax.set_xlabel("max depth")
    ax.set_ylabel("return")
    ax2 = ax.twinx()
    ax2.plot(d, [100 * r["fidelity_own"] for r in rows], "^-", color="tab:green", label="fidelity %")
    ax2.set_ylabel("fidelity to the neural gate (%)")
    ax.legend(fontsize=7, loc="lower right")
    bx = fig.add_subplot(1, 2, 2)
    if all("gate_flash" in r for r in rows) and "gate_flash" in base:
        bx.semilogy(d, [max(r["gate_flash"], 1) for r in rows], "o-", label="tree gate flash (B)")
        bx.semilogy(d, [max(r["gate_instructions"], 1) for r in rows], "s-", label="tree gate instructions/step")
        bx.axhline(base["gate_flash"], color="tab:blue", ls=":", label="MLP gate flash")
        bx.axhline(base["gate_instructions"], color="tab:orange", ls=":", label="MLP gate instructions")
    bx.plot(d, [r["leaves"] for r in rows], "^-", color="tab:green", label="leaves")
    bx.set_xlabel("max depth")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
