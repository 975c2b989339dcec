"""Presentation of a verify run: progress bar, rich table, JSON report, plots."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from hcexport import __version__
from hcexport.commands.verify.run import VerifyOptions, failure_summary, run
from hcexport.errors import BadInput
from hcexport.formats.fsutil import atomic_write_bytes, check_json_path


def _table(report: dict[str, Any]):
    from rich.table import Table

    title = (f"hcexport verify {report['env']}: {report['episodes']} episodes, {report['steps']} steps "
             f"({report.get('reference_backend', 'torch')} return {_mean_std(report['reference_returns'])}; "
             "sub-policies visited: "
             f"{len(report['subpolicies_visited'])} of {report['num_subpolicies']})")
    caption = ("flips: the episodes', arbitrated exactly (the probes' are below); closed loop: each backend drives "
               "its own episode; a divergence after the states have drifted apart is chaos, not a policy difference")
    t = Table(title=title, caption=caption)
    pil = any("pil" in b for b in report["backends"].values())
    for col in ("backend", "steps", "same sub-policy", "flips in bound", "flips unexplained",
                "flips: backend right / torch right / exact tie", "max |delta action|", "closed-loop return",
                "first divergence",
                *(["emulated instructions/step min/med/max"] if pil else [])):
        if col == "backend":
            t.add_column(col, justify="left", no_wrap=True)
        elif col.startswith("emulated"):
            t.add_column(col, justify="right", no_wrap=True, min_width=17)
        else:
            t.add_column(col, justify="right")
    for name, b in report["backends"].items():
        div = [d for d in b["first_divergence"] if d]
        first = (f"ep {b['first_divergence'].index(div[0])} step {div[0]['step']} (margin {div[0]['margin']:.2g}, "
                 f"state drift {div[0]['observation_drift']:.1g})" if div else "none")
        ok = b["passed"]
        t.add_row(f"[{'green' if ok else 'red'}]{name}[/]", str(b["steps"]), f"{100 * b['subpolicy_agreement']:.3f}%",
                  str(b["flips_within_bound"]), str(b["flips_unexplained"]), _arbitrated(b["flips_arbitrated"]),
                  f"{b['max_abs_action_diff']:.2e}",
                  _mean_std(b["returns"]), first, *([_instructions(b, short=True)] if pil else []))
    return t


def _arbitrated(a: dict[str, int]) -> str:
    """backend right / torch right / exact tie, and neither in red where a third sub-policy was right."""
    cell = f"{a['backend_right']} / {a['torch_right']} / {a['exact_tie']}"
    return cell + (f" [red]/ neither {a['neither']}[/]" if a["neither"] else "")


def _count(n: float) -> str:
    """3 significant digits with k or M: 32,280 -> 32.3k."""
    for scale, unit in ((1e6, "M"), (1e3, "k")):
        if n >= scale:
            return f"{n / scale:.3g}{unit}"
    return f"{n:.0f}"


def _instructions(b: dict[str, Any], short: bool = False) -> str:
    if "pil" not in b or not b["pil"]["instructions_per_step"]["steps"]:
        return "-"
    i = b["pil"]["instructions_per_step"]
    if short:
        return "/".join(_count(i[k]) for k in ("min", "median", "max"))
    return f"{i['min']:,} / {i['median']:,.0f} / {i['max']:,}"


def _pil_lines(name: str, p: dict[str, Any]) -> list[str]:
    """A PIL backend's bit-identity, tables CRC, instruction counts and wall time."""
    bi = p["bit_identity"]
    ph = {k: v for k, v in bi["by_phase"].items()}
    ep = [ph[k] for k in ("open_loop", "closed_loop") if k in ph]
    n, same = sum(v["steps"] for v in ep), sum(v["identical"] for v in ep)
    parts = [f"{v['identical']} of {v['steps']} {k.replace('_', ' ')}" for k, v in ph.items()]
    crc = p["tables_crc32"]
    i = p["instructions_per_step"]
    w = p["wall"]
    required = "" if bi["required"] else f" (not required with --tanh {bi['tanh']}: the C libraries' tanhf may differ)"
    host = "c-int8 (the host's int8 C)" if p.get("host") == "c-int8" else "the host C"
    return [f"{name}: {same} of {n} episode steps bit-identical to {host} built from the same header "
            f"({'; '.join(parts)}){required}",
            f"  {name} ({p['core']}, {p['transport']}): tables CRC-32 {crc['computed']} "
            + ("as generated" if crc["ok"] else f"[red]differs from the header's {crc['expected']}[/]")
            + f"; emulated instructions per step {_instructions({'pil': p})} over {i['steps']} steps "
            f"(QEMU -icount, resolution {i['resolution']:g}); wall {w['exchange_us_per_frame']} µs per frame "
            f"over {w['frames']} frames, qemu start {w['qemu_start_s']:.2f} s, firmware build {w['firmware_build_s']:.2f} s"]


def _arbitration_line(name: str, v: dict[str, Any]) -> str:
    """Episodes and probes together: who chose the exact first argmax at each flip."""
    a = {key: v["flips_arbitrated"][key] + v["probe"]["flips_arbitrated"][key] for key in v["flips_arbitrated"]}
    in_bound = v["flips_within_bound"] + v["probe"]["flips_within_bound"]
    flips = in_bound + v["flips_unexplained"] + v["probe"]["flips_unexplained"]
    resolved = a["backend_right"] + a["torch_right"] + a["exact_tie"]  # "neither": who was right is no one
    if not flips:
        return f"  {name}: no flips to arbitrate"
    return (f"  {name}: {in_bound} flips in bound, arbitrated exactly: backend right {a['backend_right']}, "
            f"torch right {a['torch_right']}, exact tie {a['exact_tie']}, neither {a['neither']} "
            f"({_percent(resolved, flips)} % of the {flips} flips resolved, "
            f"{v['arbitration_seconds'] + v['probe']['arbitration_seconds']:.2f} s)")


def _percent(part: int, whole: int) -> str:
    """100 only when all are: 999 of 1000 is 99.9, not a rounded 100."""
    if part == whole:
        return "100"
    return f"{math.floor(1000 * part / whole) / 10:g}"


def _checks(report: dict[str, Any]) -> list[str]:
    """The lines under the table: the artifact, the self-test, the probes and the coverage."""
    b = report["backends"]
    ac = report["artifact_check"]
    lines = [("artifact: compiled in memory from the checkpoint" if ac["compiled_in_memory"] else
              f"artifact: its {len(ac['files'])} files are what hcexport {__version__} generates from its arrays, "
              "byte for byte, and every tensor equals the checkpoint's bit for bit")]
    lines.append(f"sensor contract: {ac['sensor_contract']}; training ranges: {ac['training_ranges']}; "
                 f"range guard {ac['range_guard']}")
    guarded = {k: v for k, v in b.items() if v["guard_refusals"] or v["probe"]["guard_refusals"]}
    lines += [f"  {k}: refused {v['guard_refusals'] + v['probe']['guard_refusals']} observations outside the ranges "
              f"({v['guard_mismatches'] + v['probe']['guard_mismatches']} not refused as NAME_ERR_OUT_OF_RANGE with "
              "the safe action)" for k, v in guarded.items()]
    st = report["selftest"]
    if st:
        lines.append(f"self-test {st['header']} ({st['compiler']} {' '.join(st['flags'])}, run in a subprocess): "
                     f"{st['failed']} of {st['vectors']} vectors failed")
    for k, v in b.items():
        if "pil" in v:
            lines += _pil_lines(k, v["pil"])
    cov = report["coverage"]
    counts = cov["probes"]["counts"]
    reach = report.get("reachability")
    witness = ("" if not reach or reach["skipped"] else
               f", {counts.get('witness', 0)} reachability witnesses (hcexport.analysis.reach, {reach['seconds']:.2f} s)")
    lines.append(f"probe observations: {counts['random']} random, {counts['boundary']} on sub-policy boundaries "
                 f"(near-exact ties: flips in bound are expected there), {counts['searched']} found by search"
                 + witness)
    lines += [f"  {k}: {100 * v['probe']['subpolicy_agreement']:.3f}% same sub-policy, {v['probe']['flips_within_bound']}"
              f" flips in bound, {v['probe']['flips_unexplained']} unexplained, max |delta action| "
              f"{v['probe']['max_abs_action_diff']:.2e}; forced sub-policies: max |delta action| "
              f"{v['forced']['max_abs_action_diff']:.2e}" for k, v in b.items()]
    lines.append("flips arbitrated exactly (episodes and probes; the gate in exact rational arithmetic over the "
                 "float32 tensors, first maximum wins):")
    lines += [_arbitration_line(k, v) for k, v in b.items()]
    d = cov["num_subpolicies"]
    lines.append(f"sub-policies exercised: {cov['exercised']} of {d} (chosen by the gate: "
                 f"{len(cov['visited_in_episodes'])} in the episodes, {_probe_choices(cov)}; {len(cov['forced'])} of {d} "
                 f"forced through act_subpolicy on {cov['probes']['forced_observations']} observations"
                 + (_reachability(reach) if reach else "") + ")")
    lines.append("gate rounding actually met: max |logit - float64 logit| "
                 + ", ".join(f"{v['max_abs_logit_diff']:.1e} ({k})" for k, v in b.items())
                 + f"; certified flip bound up to {max(v['max_flip_bound'] for v in b.values()):.1e}")
    return lines


def _probe_choices(cov: dict[str, Any]) -> str:
    """The coverage line's probe part, physical probe points apart from the others: a verdict over
    the training domain speaks of the physical ones only."""
    everywhere = f"{len(cov['chosen'])} with the probes"
    p = cov["probes"]
    inside = p.get("in_domain")
    if inside is None or cov.get("chosen_on_physical_probes") is None:
        return everywhere
    total = sum(p["counts"].values())
    n_in = sum(inside.values())
    return (f"{len(cov['chosen_on_physical_probes'])} at the {n_in} physical probe points (in the training domain: "
            f"the box, each cos/sin pair on the circle), {len(cov['chosen'])} with all {total} probe points and the "
            f"episodes ({total - n_in} points outside that domain)")


def _reachability(r: dict[str, Any]) -> str:
    """The coverage line's reachability part: the verdicts, and whether every backend chose each
    reachable sub-policy at its witness."""
    if r["skipped"]:
        return f"; reachability not decided: {r['skipped']}"
    c = r["counts"]
    verdicts = f"; proven reachable {c['reachable']}, unreachable {c['unreachable']}" + "".join(
        f", {v} {c[v]}" for v in ("boundary-only", "unknown") if c[v])
    if c["unknown"]:
        verdicts += f" (time limit {r['time_limit']:g} s)"
    at = r["backends"]
    n = len(r["required"])
    if not n:
        return verdicts + "; no witness to require"
    missed = [f"{name} at {a['witnesses'] - a['chosen']} of {n}" for name, a in at.items()
              if a["required"] and a["chosen"] < n]
    if missed:
        return verdicts + f"; [red]witness not chosen by {', '.join(missed)}[/]"
    floats = [name for name, a in at.items() if a["required"]]
    if len(floats) == len(at):
        return verdicts + "; every reachable one chosen by every backend at its witness"
    other = ", ".join(f"{name} chose {a['chosen']} of {n} (not required)" for name, a in at.items()
                      if not a["required"])
    return verdicts + f"; every reachable one chosen by every float32 backend at its witness; {other}"


def fidelity_lines(report: dict[str, Any]) -> list[str]:
    """A tree-gated policy's fidelity to the neural gate it was distilled from (reported, not judged)."""
    f = report.get("fidelity")
    if not f or f["fidelity"] is None:
        return []
    out = [f"tree gate: fidelity to the neural gate it was distilled from {100 * f['fidelity']:.2f} % of the "
           f"{f['states']} visited states (the tree drives; reported, not a pass/fail check)"]
    for r in f["leaves"]:
        if r["steps"]:
            out.append(f"  leaf {r['leaf']} -> B{r['k']}: {100 * r['share']:.1f} % of steps, fidelity "
                       f"{100 * r['fidelity']:.1f} %")
    return out


def _mean_std(xs: list[float]) -> str:
    import numpy as np

    return f"{np.mean(xs):.1f} ± {np.std(xs):.1f}" if xs else "-"


def check_outputs(json_path: Path | None, plots_dir: Path | None) -> None:
    """Refuse unusable output paths before the run, not after it."""
    check_json_path(json_path)
    if plots_dir is not None and Path(plots_dir).exists() and not Path(plots_dir).is_dir():
        raise BadInput(f"--plots {str(plots_dir)!r} exists and is not a folder")


def run_verify(opts: VerifyOptions, json_path: Path | None, plots_dir: Path | None, show_progress: bool) -> int:
    from rich.console import Console
    from rich.progress import Progress

    check_outputs(json_path, plots_dir)
    console = Console(width=None if sys.stdout.isatty() else 132)
    with Progress(console=console, disable=not (show_progress and console.is_terminal), transient=True) as progress:
        task = progress.add_task(f"verify {opts.env}", total=opts.episodes)
        result = run(opts, progress=lambda done, total: progress.update(task, completed=done))
    report = result.report
    if plots_dir:
        from hcexport.commands.verify.plots import write_plots

        for p in write_plots(opts.env, result.episodes, plots_dir, report["action_names"]):
            console.print(f"wrote {p}")
    console.print(_table(report))
    for line in _checks(report) + fidelity_lines(report):
        console.print(line, highlight=False, soft_wrap=True)
    summary = failure_summary(report)
    if json_path:
        report["summary"] = summary
        atomic_write_bytes(Path(json_path), (json.dumps(report, indent=2) + "\n").encode())
    if report["passed"]:
        ref = report.get("reference_backend", "torch")
        what = "the numpy tree reference (exactly: a tree gate only compares)" if ref == "numpy" else "torch"
        console.print(f"[bold green]PASS[/]: every backend acts like {what} on {opts.env}")
        return 0
    console.print(f"[bold red]FAIL[/]: {summary}")
    return 1
