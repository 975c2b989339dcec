"""A sweep's outputs: results.jsonl (one line per cell, grid order), summary.md, and two plots in
the paper's style: return against d_G per task with the seeds' spread (its Fig. 11), and return
against the number of distinct sub-policies used (its Fig. 4)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.formats.fsutil import atomic_write_bytes

PLOTS = ("return_vs_subpolicies.png", "return_vs_distinct.png")


def write(out: Path, cells: list, results: dict[str, dict[str, Any]], failures: dict[str, str]) -> None:
    rows = [results[c.id] for c in cells if c.id in results]
    atomic_write_bytes(out / "results.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())
    atomic_write_bytes(out / "summary.md", summary(cells, results, failures).encode())
    if rows:
        plot_return_vs_dg(out / PLOTS[0], rows)
        plot_return_vs_distinct(out / PLOTS[1], rows)


def summary(cells: list, results: dict[str, dict[str, Any]], failures: dict[str, str]) -> str:
    lines = ["# Sweep summary", "",
             f"{len(results)} of {len(cells)} cells finished" + (f", {len(failures)} failed" if failures else "") + ".",
             "", "| task | d_G | seeds | return (mean ± std over seeds) | distinct sub-policies | verify | "
             "train wall (s, per cell) | updates/s |", "|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for c in cells:
        if c.id in results:
            groups.setdefault((c.env, c.subpolicies), []).append(results[c.id])
    for (env, d), rs in groups.items():
        means = [r["mean_return"] for r in rs]
        distinct = [r["distinct_subpolicies"] for r in rs]
        ups = [r["updates_per_s"] for r in rs if r.get("updates_per_s")]
        verdicts = sorted({r["verify"][:4] for r in rs})
        lines.append(f"| {env} | {d} | {', '.join(str(r['seed']) for r in rs)} | {np.mean(means):.1f} ± {np.std(means):.1f} | "
                     f"{min(distinct)}-{max(distinct)} | {'/'.join(verdicts)} | "
                     f"{np.mean([r['train_seconds'] for r in rs]):.0f} | {f'{np.median(ups):.0f}' if ups else '-'} |")
    lines += ["", "| cell | return | distinct | verify | resumed | attempts | wall (s) |", "|---|---|---|---|---|---|---|"]
    for c in cells:
        if c.id in results:
            r = results[c.id]
            lines.append(f"| {c.id} | {r['mean_return']:.1f} ± {r['std_return']:.1f} | {r['distinct_subpolicies']} | "
                         f"{_cell(r['verify'], 60)} | {r['resumed']} | {r['attempts']} | {r['wall_seconds']} |")
        elif c.id in failures:
            lines.append(f"| {c.id} | failed: {_cell(failures[c.id], 80)} | | | | | |")
        else:
            lines.append(f"| {c.id} | not finished | | | | | |")
    return "\n".join(lines) + "\n"


def _cell(text: str, limit: int) -> str:
    """Text from an error message as one cell of a Markdown table: printable, no '|', cut to ``limit``."""
    return "".join(ch if ch.isprintable() else " " for ch in text[:limit]).replace("|", "/")


def plot_return_vs_dg(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for env in sorted({r["env"] for r in rows}):
        mine = [r for r in rows if r["env"] == env]
        ds = sorted({r["subpolicies"] for r in mine})
        means = [np.mean([r["mean_return"] for r in mine if r["subpolicies"] == d]) for d in ds]
        stds = [np.std([r["mean_return"] for r in mine if r["subpolicies"] == d]) for d in ds]
        ax.errorbar(ds, means, yerr=stds, marker="o", capsize=3, label=env)
        ax.scatter([r["subpolicies"] for r in mine], [r["mean_return"] for r in mine], s=10, alpha=0.5)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("d_G (sub-policies)")
    ax.set_ylabel("return (dots: seeds; bars: mean ± std)")
    ax.legend(fontsize=8)
    ax.set_title("Return against d_G")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_return_vs_distinct(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for env in sorted({r["env"] for r in rows}):
        mine = [r for r in rows if r["env"] == env]
        ax.scatter([r["distinct_subpolicies"] for r in mine], [r["mean_return"] for r in mine], label=env)
        # Labels of cells at the same count stacked upwards in return order, so that close ones stay legible.
        rank: dict[int, int] = {}
        for r in sorted(mine, key=lambda r: r["mean_return"]):
            i = rank[r["distinct_subpolicies"]] = rank.get(r["distinct_subpolicies"], -1) + 1
            ax.annotate(f"HC{r['subpolicies']} s{r['seed']}", (r["distinct_subpolicies"], r["mean_return"]),
                        xytext=(4, -3 + 7 * i), textcoords="offset points", fontsize=6)
    ax.set_xlabel("distinct sub-policies used in the evaluation episodes")
    ax.set_ylabel("return")
    ax.legend(fontsize=8)
    ax.set_title("Return against sub-policies used")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _save(fig: Any, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())
