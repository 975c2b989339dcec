"""`hcexport distill`'s printed report: one line per DAgger iteration, the kept tree's figures,
and its rules with each leaf's share of steps and fidelity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hcexport.commands.distill.run import DistillOptions, DistillResult, distill
from hcexport.formats.fsutil import atomic_write_bytes, check_json_path


def lines(r: DistillResult) -> list[str]:
    o, rec = r.options, r.record
    p = r.policy
    assert p.tree is not None
    out = [f"distill {o.model} -> {o.output}: {rec['env']}, {p.num_subpolicies} sub-policies, max depth {o.max_depth}, "
           f"{o.iterations} iterations x {o.episodes} episodes (data seeds {rec['data_seeds'][0]}-{rec['data_seeds'][1]}), "
           f"weighting {o.weighting}",
           "  iter  samples  depth  leaves  return (selection seeds "
           f"{rec['selection_seeds'][0]}-{rec['selection_seeds'][1]})  fidelity"]
    for it in r.history:
        mark = "  <- kept" if it is r.chosen else ""
        out.append(f"  {it.iteration:>4}  {it.samples:>7}  {it.tree.depth:>5}  {it.tree.leaves:>6}  "
                   f"{it.selection_return:>10.1f}{'':>26}{100 * it.selection_fidelity:>6.1f} %{mark}")
    ev, nev = rec["eval_return"], rec["neural_eval_return"]
    seeds = f"task seeds {rec['eval_seeds'][0]}-{rec['eval_seeds'][1]}"
    out.append(f"kept iteration {r.chosen.iteration}: depth {p.tree.depth}, {p.tree.leaves} leaves; return {ev:.1f} on {seeds} "
               f"(held out: chose nothing), {100 * ev / nev:.1f} % of the neural policy's {nev:.1f}"
               if nev else f"kept iteration {r.chosen.iteration}: return {ev:.1f} on {seeds}")
    out.append(f"fidelity (tree picks the neural gate's k): {100 * r.eval_fidelity:.2f} % of the tree's own visited states, "
               f"{100 * r.neural_fidelity:.2f} % of the neural policy's ({seeds})")
    total = sum(r.leaf_usage.values()) or 1
    units = [f.unit for f in p.sensors.features] if p.sensors is not None else None

    def note(j: int) -> str:
        n = r.leaf_usage.get(j, 0)
        f = r.leaf_fidelity.get(j, float("nan"))
        return f"{100 * n / total:5.1f} % of steps, fidelity " + ("  n/a" if np.isnan(f) else f"{100 * f:.1f} %")

    out.append("rules (x[feature] <= threshold goes left, float32; coefficients and bias unchanged):")
    out += ["  " + line for line in p.tree.rules(p.feature_names, units, note)]
    out.append(f"{r.seconds:.1f} s")
    return out


def run_distill(o: DistillOptions, json_path: Path | None = None, quiet: bool = False) -> int:
    check_json_path(json_path)
    r = distill(o, progress=None if quiet else lambda text: print("  " + text, flush=True))
    for line in lines(r):
        print(line)
    if json_path is not None:
        data = {**r.record, "tree": r.policy.tree.to_dict() if r.policy.tree is not None else None,
                "output": str(o.output), "seconds": r.seconds}
        atomic_write_bytes(json_path, (json.dumps(data, indent=2, allow_nan=False) + "\n").encode())
    return 0
