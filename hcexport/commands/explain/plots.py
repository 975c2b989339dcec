"""The pictures of ``hcexport explain`` (paper Fig. 2, 5 and 14), drawn with matplotlib's Agg.

Every function takes plain arrays, writes one PNG and returns what it drew ({"panels": ...}).
Figures are made with ``matplotlib.figure.Figure`` directly, never through pyplot, so nothing
changes the process-wide backend and no figure outlives its function.

Sub-policy i is labelled ``B{i}`` (as in the paper) and has the same qualitative colour
(tab10, tab20, then tab20b/tab20c) in every picture. Names from a checkpoint are data: they
reach matplotlib only through ``plot_label`` (no mathtext, no control characters, bounded).
"""

from __future__ import annotations

import unicodedata
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.colors import TwoSlopeNorm, to_hex
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

DPI = 110
SEQUENCE_STEPS = 300
"""How many steps of the first episode the sub-policy sequence shows."""
NAME_TEXT = {"parse_math": False}
_PNG_META = {"Software": None}  # no tool version in the bytes: same inputs, same file


def subpolicy_colors(d: int) -> list[str]:
    """One qualitative colour per sub-policy, the same in every picture and on the card."""
    if d <= 10:
        cols = [matplotlib.colormaps["tab10"](i) for i in range(10)]
    else:
        cols = [matplotlib.colormaps[name](i) for name in ("tab20", "tab20b", "tab20c") for i in range(20)]
    return [to_hex(cols[i % len(cols)]) for i in range(d)]


def labels(d: int) -> list[str]:
    return [f"B{i}" for i in range(d)]


def plot_label(name: str, limit: int = 28) -> str:
    """A name as matplotlib may show it: control/format characters (bidi overrides included)
    and characters outside the BMP become '?', long names are cut. Every text drawn from a
    name is also given ``parse_math=False`` (NAME_TEXT), so '$' never starts mathtext."""
    text = "".join("?" if ord(ch) > 0xFFFF or unicodedata.category(ch)[0] == "C" or
                   unicodedata.category(ch) in ("Zl", "Zp") else ch for ch in str(name))
    return text if len(text) <= limit else text[: limit - 1] + "\u2026"


def coefficient_label(v: float) -> str:
    """A heatmap cell's label: 3 significant digits, so that a small coefficient (1e-2, 1e-5)
    never reads as 0.00; only an exact zero is "0"."""
    return "0" if v == 0 else f"{v:.3g}"


def _pct(share: float) -> str:
    return "unused" if share == 0 else "<1%" if share < 0.01 else f"{100 * share:.0f}%"


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI, metadata=_PNG_META)


def coefficients_heatmap(path: Path, coefficients: np.ndarray, bias: np.ndarray, feature_names, action_names,
                         share: np.ndarray) -> dict:
    """Fig. 2 (right): every sub-policy's coefficient per feature, one panel per action.

    Rows are features, columns sub-policies (tick labels carry each one's share of steps).
    One colour scale, centred on 0, is shared by all panels so that they can be compared; cells
    are labelled with 3 significant digits (coefficient_label).
    """
    d, a, n = coefficients.shape
    ncols = min(a, 3 if d <= 16 else 1)
    nrows = -(-a // ncols)
    lim = float(np.max(np.abs(coefficients))) or 1.0
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
    annotate = d * n <= 120
    panel_w, panel_h = min(max(2.6, 0.42 * d + 0.6), 16.0), min(max(1.6, 0.27 * n + 0.9), 14.0)
    fig = Figure(figsize=(1.9 + ncols * panel_w + 1.0, 0.9 + nrows * panel_h), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=True)
    colors = subpolicy_colors(d)
    im = None
    for j, ax in enumerate(axes.flat):
        if j >= a:
            ax.set_visible(False)
            continue
        m = coefficients[:, j, :].T.astype(np.float64)  # [n, d]
        im = ax.imshow(m, cmap="RdBu_r", norm=norm, aspect="auto", interpolation="nearest")
        ax.set_title(f"{plot_label(action_names[j], 40)}   (shared bias {float(bias[j]):+.3g})", fontsize=9,
                     **NAME_TEXT)
        ax.set_xticks(range(d), [f"B{i}\n{_pct(share[i])}" for i in range(d)] if d <= 24 else
                      [f"B{i}" for i in range(d)], fontsize=7 if d <= 16 else 5)
        for i, t in enumerate(ax.get_xticklabels()):
            t.set_color(colors[i])
            t.set_fontweight("bold")
        ax.set_yticks(range(n), [plot_label(f) for f in feature_names], fontsize=8 if n <= 30 else 6, **NAME_TEXT)
        ax.tick_params(length=0)
        if annotate:
            for r in range(n):
                for c in range(d):
                    v = m[r, c]
                    ax.text(c, r, coefficient_label(v), ha="center", va="center", fontsize=6,
                            color="white" if abs(v) > 0.6 * lim else "black")
    assert im is not None
    fig.colorbar(im, ax=axes, shrink=0.8, label="coefficient")
    fig.suptitle("Sub-policy coefficients per feature (share of steps under each label)", fontsize=10)
    _save(fig, path)
    return {"panels": a, "annotated": annotate}


def subpolicy_profiles(path: Path, coefficients: np.ndarray, feature_names, action_names, share: np.ndarray) -> dict:
    """Fig. 14 (left): each sub-policy's coefficient profile over the features, per action.

    Sub-policies never chosen in the episodes are drawn dashed and faint.
    """
    d, a, n = coefficients.shape
    colors = subpolicy_colors(d)
    fig = Figure(figsize=(max(8.0, 0.42 * n + 4.0), 1.2 + 2.3 * a), layout="constrained")
    axes = fig.subplots(a, 1, squeeze=False, sharex=True)[:, 0]
    x = np.arange(n)
    for j, ax in enumerate(axes):
        ax.axhline(0.0, color="0.6", lw=0.8)
        for i in range(d):
            used = share[i] > 0
            ax.plot(x, coefficients[i, j, :], marker="o", ms=4 if used else 3, lw=1.4 if used else 0.9,
                    ls="-" if used else "--", alpha=1.0 if used else 0.45, color=colors[i],
                    label=f"B{i} ({100 * share[i]:.1f}%)" if used else f"B{i} (unused)")
        ax.set_ylabel(plot_label(action_names[j], 18), fontsize=8, **NAME_TEXT)
        ax.grid(axis="x", color="0.92")
        ax.tick_params(labelsize=7)
    names = [plot_label(f) for f in feature_names]
    fits = max(map(len, names)) * 4.9 < fig.get_figwidth() * 0.8 * 72 / n  # ~4.9 pt per 8-pt character
    axes[-1].set_xticks(x, names, fontsize=8, **NAME_TEXT,
                        **({"rotation": 0} if fits else {"rotation": 90} if n > 6 else
                           {"rotation": 30, "ha": "right", "rotation_mode": "anchor"}))
    if d <= 24:
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False,
                       title="sub-policy (share)", title_fontsize=7)
    fig.suptitle("Coefficient profile of each sub-policy", fontsize=10)
    _save(fig, path)
    return {"panels": a}


def _runs(k: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, length, value) of each maximal run of equal values."""
    if len(k) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    ends = np.r_[starts[1:], len(k)]
    return [(int(s), int(e - s), int(k[s])) for s, e in zip(starts, ends)]


def sequence(path: Path, ks: list[np.ndarray], d: int, steps: int = SEQUENCE_STEPS) -> dict:
    """Fig. 2 (left) and Fig. 5: the chosen sub-policy over the first steps of episode 0, and
    the cumulative number of distinct sub-policies used, for every episode."""
    colors = subpolicy_colors(d)
    fig = Figure(figsize=(11, 2.2 + 0.22 * min(d, 32) + 2.6), layout="constrained")
    top, bottom = fig.subplots(2, 1, height_ratios=[0.8 + 0.22 * min(d, 32), 2.4])
    k0 = ks[0][:steps]
    for s, length, v in _runs(k0):
        top.broken_barh([(s - 0.5, length)], (v - 0.4, 0.8), color=colors[v], lw=0)
    top.set_ylim(d - 0.5, -0.5)
    top.set_yticks(range(d), labels(d), fontsize=7 if d <= 16 else 5)
    for i, t in enumerate(top.get_yticklabels()):
        t.set_color(colors[i])
    top.set_xlim(-0.5, max(len(k0), 1) - 0.5)
    top.set_xlabel("step", fontsize=8)
    top.set_title(f"Chosen sub-policy, episode 0, first {len(k0)} steps", fontsize=9, loc="left")
    top.grid(axis="x", color="0.9")
    top.set_axisbelow(True)
    for e, k in enumerate(ks):
        seen = np.zeros(d, bool)
        distinct = np.empty(len(k), int)
        for t, v in enumerate(k):
            seen[v] = True
            distinct[t] = seen.sum()
        # Episodes in greys (black: the one shown above), so no line is read as a sub-policy colour.
        bottom.step(np.arange(1, len(k) + 1), distinct, where="post", lw=1.8 if e == 0 else 1.0, zorder=3 - (e > 0),
                    color="black" if e == 0 else "0.6", label="episode 0 (above)" if e == 0 else
                    ("other episodes" if e == 1 else None))
    bottom.axhline(d, color="0.3", ls="--", lw=1)
    bottom.text(0.995, d, f"cap d_G = {d}", ha="right", va="bottom", fontsize=8, transform=bottom.get_yaxis_transform())
    bottom.set_ylim(0, d * 1.12 + 0.5)
    bottom.set_xlabel("step", fontsize=8)
    bottom.set_ylabel("distinct sub-policies so far", fontsize=8)
    bottom.set_title("Cumulative number of distinct sub-policies used", fontsize=9, loc="left")
    bottom.legend(fontsize=7, loc="lower right", frameon=False)
    for ax in (top, bottom):
        ax.tick_params(labelsize=7)
    _save(fig, path)
    return {"panels": 2, "steps_shown": len(k0)}


def transitions(path: Path, counts: np.ndarray) -> dict:
    """Sub-policy transitions t -> t+1 (row = from, column = to), row-normalised colour,
    annotated with counts. Left: every step, self-transitions boxed. Right: switches only."""
    d = counts.shape[0]
    colors = subpolicy_colors(d)
    counts = counts.astype(np.float64)
    switches = counts.copy()
    np.fill_diagonal(switches, 0.0)
    size = min(13.0, max(4.2, 0.48 * d + 1.6))
    fig = Figure(figsize=(2 * size + 1.0, size + 0.6), layout="constrained")
    axes = fig.subplots(1, 2)
    cmap = matplotlib.colormaps["Blues"].with_extremes(bad="0.88")
    annotate = d <= 16
    for ax, m, title in ((axes[0], counts, "all steps (self-transitions boxed)"),
                         (axes[1], switches, "switches only (diagonal excluded)")):
        rows = m.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            p = np.where(rows > 0, m / rows, np.nan)
        if m is switches:
            p[np.eye(d, dtype=bool)] = np.nan
        im = ax.imshow(np.ma.masked_invalid(p), cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
        if annotate:
            for r in range(d):
                for c in range(d):
                    if m[r, c] > 0:
                        ax.text(c, r, f"{int(m[r, c])}", ha="center", va="center", fontsize=7,
                                color="white" if p[r, c] > 0.55 else "black")
        if m is counts:
            for i in range(d):
                ax.add_patch(Rectangle((i - 0.5, i - 0.5), 1, 1, fill=False, ec="black", lw=1.6 if d <= 16 else 0.6))
        ax.set_xticks(range(d), labels(d), fontsize=7 if d <= 16 else 5, rotation=90 if d > 16 else 0)
        ax.set_yticks(range(d), labels(d), fontsize=7 if d <= 16 else 5)
        for tl in (ax.get_xticklabels(), ax.get_yticklabels()):
            for i, t in enumerate(tl):
                t.set_color(colors[i])
        ax.set_xlabel("to (next step)", fontsize=8)
        ax.set_ylabel("from", fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.8, label="share of the row (grey: no such step)")
    fig.suptitle(f"Sub-policy transitions ({int(counts.sum())} steps; numbers are counts)", fontsize=10)
    _save(fig, path)
    return {"panels": 2, "annotated": annotate}


def _pca2(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project standardised states on their first two principal axes (numpy SVD)."""
    x = x.astype(np.float64)
    sd = x.std(axis=0)
    z = (x - x.mean(axis=0)) / np.where(sd > 1e-12, sd, 1.0)
    _, s, vt = np.linalg.svd(z, full_matrices=False)
    var = s**2 / max(float(np.sum(s**2)), 1e-300)
    proj = z @ vt[:2].T
    if proj.shape[1] < 2:  # a one-feature policy: nothing to show on the second axis
        proj = np.c_[proj, np.zeros(len(proj))]
        var = np.r_[var, 0.0]
    return proj, var[:2]


@dataclass(frozen=True)
class PhaseAxes:
    """One phase portrait: the angle atan2(obs[sin], obs[cos]) against obs[velocity]."""

    cos: int
    sin: int
    velocity: int
    body: str
    """What turns (a body's name from the sensor contract), for the labels."""
    upright: bool
    """Angle 0 is upright (cos is the body's z-z rotation entry)."""


def states(path: Path, obs: np.ndarray, k: np.ndarray, feature_names, d: int,
           phases: Sequence[PhaseAxes] = ()) -> dict:
    """Visited states coloured by chosen sub-policy: for cartpole the phase portraits of the
    pole (angle = atan2(sin, cos) against angular velocity) and of the cart; for another task
    with ``phases`` (a cos/sin pair and its angular velocity, from its contract) one portrait
    each; otherwise a PCA projection of the standardised states."""
    colors = np.array(subpolicy_colors(d))
    names = list(feature_names)
    cart = {"pole_angle_sin", "pole_angle_cos", "pole_angular_velocity"} <= set(names)
    upright = True
    if not cart and phases:
        pairs = [(np.arctan2(obs[:, a.sin], obs[:, a.cos]), obs[:, a.velocity],
                  f"{plot_label(a.body, 24)} angle atan2(sin, cos) [rad]",
                  f"{plot_label(names[a.velocity], 24)} [rad/s]", f"Phase portrait of {plot_label(a.body, 24)}")
                 for a in phases]
        upright = phases[0].upright
        mode = "phase"
    elif cart:
        idx = {f: names.index(f) for f in names}
        angle = np.arctan2(obs[:, idx["pole_angle_sin"]], obs[:, idx["pole_angle_cos"]])
        pairs = [(angle, obs[:, idx["pole_angular_velocity"]], "pole angle atan2(sin, cos) [rad]",
                  "pole angular velocity", "Pole phase portrait")]
        if {"cart_position", "cart_velocity"} <= set(names):
            pairs.append((obs[:, idx["cart_position"]], obs[:, idx["cart_velocity"]], "cart position",
                          "cart velocity", "Cart phase portrait"))
        mode = "phase"
    else:
        proj, var = _pca2(obs)
        pairs = [(proj[:, 0], proj[:, 1], f"PC1 ({100 * var[0]:.0f}% of variance)",
                  f"PC2 ({100 * var[1]:.0f}% of variance)", "Visited states, PCA of standardised features")]
        mode = "pca"
    fig = Figure(figsize=(5.2 * len(pairs) + 1.6, 5.0), layout="constrained")
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    for ax, (x, y, xl, yl, title) in zip(axes, pairs):
        ax.scatter(x, y, c=colors[k], s=5, lw=0, zorder=2)
        ax.set_xlabel(xl, fontsize=8, **NAME_TEXT)
        ax.set_ylabel(yl, fontsize=8, **NAME_TEXT)
        ax.set_title(title, fontsize=9, **NAME_TEXT)
        ax.tick_params(labelsize=7)
        if mode == "phase" and (ax is axes[0] or (phases and not cart)):
            ax.set_xticks(np.pi * np.array([-1, -0.5, 0, 0.5, 1]),
                          ["-\u03c0", "-\u03c0/2", "0 (up)" if upright else "0", "\u03c0/2", "\u03c0"])
    used = [i for i in range(d) if np.any(k == i)]
    if len(used) <= 24:
        handles = [Patch(color=colors[i], label=f"B{i}") for i in used]
        fig.legend(handles=handles, loc="outside right upper", fontsize=7, frameon=False, title="sub-policy",
                   title_fontsize=7)
    _save(fig, path)
    return {"panels": len(pairs), "mode": mode, "titles": [title for *_, title in pairs]}


def tree_diagram(path: Path, tree, feature_names, units, leaf_rows: dict[int, dict], d: int) -> dict:
    """The decision-tree gate drawn top down: each split "feature <= threshold [unit]" (yes to the
    left), each leaf its sub-policy in its colour with its share of steps and fidelity. Leaves are
    spread evenly in the order the rules list them; a split sits above the middle of its leaves."""
    colors = subpolicy_colors(d)
    order: list[int] = []
    depth: dict[int, int] = {0: 0}
    stack = [0]
    while stack:  # preorder: left subtree first, so leaves come in reading order
        j = stack.pop()
        if tree.left[j] < 0:
            order.append(j)
            continue
        for c in (int(tree.right[j]), int(tree.left[j])):
            depth[c] = depth[j] + 1
            stack.append(c)
    xpos: dict[int, float] = {j: float(i) for i, j in enumerate(order)}

    def place(j: int) -> float:
        if j not in xpos:
            xpos[j] = (place(int(tree.left[j])) + place(int(tree.right[j]))) / 2
        return xpos[j]

    place(0)
    n_leaves, levels = len(order), tree.depth + 1
    fig = Figure(figsize=(min(2.0 + 1.55 * n_leaves, 40.0), 1.2 + 1.1 * levels))
    ax = fig.add_subplot(1, 1, 1)
    ax.set_axis_off()
    for j in range(tree.nodes):
        if tree.left[j] >= 0:
            for c, label in ((int(tree.left[j]), "yes"), (int(tree.right[j]), "no")):
                ax.plot([xpos[j], xpos[c]], [-depth[j], -depth[c]], color="#888888", lw=1, zorder=1)
                ax.text((xpos[j] + xpos[c]) / 2, -(depth[j] + depth[c]) / 2, label, fontsize=7, color="#666666",
                        ha="center", va="center", backgroundcolor="white", zorder=2)
    for j in range(tree.nodes):
        if tree.left[j] >= 0:
            f = int(tree.feature[j])
            unit = units[f] if units is not None else ""
            unit = f" {plot_label(unit, 12)}" if unit and unit not in ("unknown", "1") else ""
            text = f"{plot_label(feature_names[f], 24)}\n<= {float(tree.threshold[j]):.4g}{unit}"
            ax.text(xpos[j], -depth[j], text, ha="center", va="center", fontsize=8, zorder=3, parse_math=False,
                    bbox={"boxstyle": "round,pad=0.3", "fc": "#f4f4f4", "ec": "#999999"})
        else:
            k = int(tree.leaf[j])
            row = leaf_rows.get(j, {})
            share, fid = row.get("share", 0.0), row.get("fidelity")
            text = f"B{k}\n{_pct(share)}" + ("" if fid is None else f"\nfid {100 * fid:.0f}%")
            ax.text(xpos[j], -depth[j], text, ha="center", va="center", fontsize=8, zorder=3, color="black",
                    bbox={"boxstyle": "round,pad=0.35", "fc": colors[k], "ec": "black", "alpha": 0.85})
    ax.set_xlim(-0.8, n_leaves - 0.2)
    ax.set_ylim(-tree.depth - 0.6, 0.6)
    ax.set_title("The gate: a decision tree (x <= threshold goes left, float32); leaves: sub-policy, share of "
                 "steps, fidelity to the neural gate", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    return {"panels": [{"leaves": n_leaves, "depth": tree.depth, "splits": tree.splits}]}
