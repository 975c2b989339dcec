"""`hcexport prove`'s printed report: one line per verdict with its time, then the radii."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hcexport.analysis.reach import Verdict
from hcexport.commands.prove.run import ProveOptions, run
from hcexport.formats.fsutil import atomic_write_bytes


def verdict_line(v: dict[str, Any], delta: float, checks: dict[str, list[int]], index: int | None,
                 tree: bool = False) -> str:
    """One sub-policy's verdict, as printed."""
    head = f"  {v['k']:>2}  {v['verdict']:<13} {v['method']:<16} {v['seconds']:>7.2f} s  "
    if tree and v["verdict"] != "reachable":
        return head + (f"no leaf box of it ({v['regions']} leaves choose it) meets the domain" if v["verdict"] ==
                       "unreachable" else "a leaf box only grazes the circle's tolerance; undecided")
    if v["verdict"] == "reachable":
        where = ", ".join(f"{name} {ks[index]}" for name, ks in checks.items()) if index is not None else ""
        return head + f"witness margin {v['witness_margin']:.4g} > delta; chosen there by {where or 'no backend run'}"
    if v["verdict"] == "unreachable":
        return head + (f"max margin <= {_num(v['upper_bound'])} < -delta everywhere ({v['regions']} regions; "
                       f"best seen {_num(v['best_margin'])})")
    if v["verdict"] == "boundary-only":
        return head + f"max margin <= {v['upper_bound']:.4g} (<= delta); ties within rounding at the witness"
    return head + (f"undecided: best margin seen {_num(v['best_margin'])}, proven upper bound "
                   f"{_num(v['upper_bound'])} ({v['regions']} regions)")


def _pct(scale: float) -> str:
    return f"{100 * scale:.3g} %"


def widening_line(v: dict[str, Any], box: str, names: list[str], tree: bool = False) -> str:
    """What one verdict was proved over, and how much wider its box may grow with it holding:
    "unreachable over the training box, and up to 2 % wider; reachable at 2.5 % (witness ...)"."""
    w = v.get("widening")
    head = f"{v['verdict']} over {box}"
    if w is None:
        return head
    if w["kind"] == "monotone":
        return head + ", and so over every wider box (its witness lies in each)"
    if w["kind"] == "not sought":
        return head + " (time limit): no widening margin sought"
    held = w["holds_up_to"]
    out = head + (f", and up to {_pct(held)} wider" if held else " only (proven at no wider scale tried)")
    if w["breaks_at"] is None:
        if w["undecided"]:
            return out + f"; undecided at {_pct(w['undecided'][0])} (time limit)"
        if held >= w["max_scale"]:
            return out + " (the widest box tried)"
        return out + f"; {w['note'] or 'not decided above it'}"
    if w["undecided"]:
        out += f"; undecided at {', '.join(_pct(u) for u in w['undecided'])} (time limit)"
    at = ", ".join(f"{n} {x:.4g}" for n, x in zip(names, w["witness"])) if w["witness"] else "none"
    if w["broken_by"] == "reachable":
        chosen = ", ".join(f"{b} {k}" for b, k in w.get("chosen_by", {}).items()) or "no backend run"
        margin = "" if tree else f"; margin {w['witness_margin']:.4g} > delta {w['delta_at_break']:.4g}"
        return out + f"; reachable at {_pct(w['breaks_at'])} (witness {at}{margin}; chosen there by {chosen})"
    return out + f"; ties within rounding at {_pct(w['breaks_at'])} (at {at})"


def _num(v: float | None) -> str:
    return "none" if v is None else f"{v:.4g}"


def lines(report: dict[str, Any]) -> list[str]:
    d = report["domain"]
    gate = (f"gate: decision tree, depth {report['tree']['depth']}, {report['tree']['leaves']} leaves (distilled from "
            f"the MLP gate {report['gate_hidden']})" if report.get("gate") == "tree" else f"gate {report['gate_hidden']}")
    out = [f"prove {report['source']}: {report['env']}, {report['num_subpolicies']} sub-policies, {gate}",
           f"domain: {d.get('name', 'the box')} (--box {d.get('box', 'training')}): {d['source']}; {len(d['low'])} features"
           + (f", cos/sin pairs {', '.join(f'({a}, {b})' for a, b in d['circles'])} on the unit circle within "
              f"{d['on_circle_tolerance']:g} (every float32 pair prove and verify call physical)" if d["circles"] else ""),
           f"delta (certified float32 rounding bound of two logits over the box): {report['delta']:.6g}",
           "   k  verdict       method              time   evidence"]
    index = 0
    box = d.get("name", "the box")
    names = report.get("feature_names") or [f"x{i}" for i in range(len(d["low"]))]
    for v in report["verdicts"]:
        has = v["verdict"] == "reachable"
        out.append(verdict_line(v, report["delta"], report["witness_backends"], index if has else None,
                                tree=report.get("gate") == "tree"))
        out.append("      " + widening_line(v, box, names, tree=report.get("gate") == "tree"))
        index += has
    for leaf in report.get("tree", {}).get("leaf_verdicts", []):
        w = "" if leaf["witness"] is None else " at " + ", ".join(f"{x:.6g}" for x in leaf["witness"])
        out.append(f"    leaf {leaf['leaf']:>3} -> B{leaf['k']}: {leaf['verdict']}{w}")
    c = report["counts"]
    out.append(f"{len(report['verdicts'])} verdicts over {box} in {report['reachability_seconds']:.2f} s "
               f"(limit {report['time_limit_s']:g} s): reachable {c['reachable']}, unreachable {c['unreachable']}, "
               f"boundary-only {c['boundary-only']}, unknown {c['unknown']}"
               + (f"; widening margins in {report['widening_seconds']:.2f} s" if "widening_seconds" in report else ""))
    if report["witness_backends"]:
        wide = sum("chosen_by" in v.get("widening", {}) for v in report["verdicts"])
        out.append(f"every witness{' (and every widening witness)' if wide else ''} was run on "
                   f"{', '.join(report['witness_backends'])}: each chose its sub-policy")
    out.append("the proof rests on:")
    out += [f"  - {line}" for line in report["rests_on"]]
    r = report.get("radii")
    if r:
        out.append(radii_line(r))
        for e in r["exact_sample"]:
            exact = ("MILP: time limit" if e["status"] == "unknown" else
                     f"MILP: none within {e['exact']:.4g}" if e["status"] == "above" else f"exact (MILP) {e['exact']:.4g}")
            attack = "no flip found by attack" if e["attack"] is None else f"attack flips it at {e['attack']:.4g}"
            out.append(f"  step {e['step']} (k {e['k']}): certified {e['certified']:.4g} <= {exact}; {attack}")
    return out


def radii_line(r: dict[str, Any]) -> str:
    """The radius distribution in one line (also on the explain card)."""
    if not r.get("observations"):
        return "noise radii: no visited states"
    return (f"noise radii over {r['observations']} visited states of {r['episodes']} episodes (fraction of each "
            f"feature's training range, certified): min {r['min']:.3g}, 1% {r['p1']:.3g}, median {r['p50']:.3g}; "
            f"above 0.1%: {100 * r['above_0.1%']:.1f}% of steps, above 1%: {100 * r['above_1%']:.1f}%")


def run_prove(opts: ProveOptions, json_path: Path | None = None, quiet: bool = False) -> int:
    def progress(v: Verdict) -> None:
        if not quiet:
            print(f"  sub-policy {v.k}: {v.verdict} ({v.method}, {v.seconds:.2f} s)", flush=True)

    report = run(opts, json_path=json_path, progress=progress)
    for line in lines(report):
        print(line)
    if json_path is not None:
        atomic_write_bytes(Path(json_path), (json.dumps(report, indent=2) + "\n").encode())
    return 0
