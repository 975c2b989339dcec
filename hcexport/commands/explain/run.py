"""`hcexport explain`: the two levels of interpretability of an HC policy (paper Sec. 3.2).

    MODEL.pt | ARTIFACT/ --> PiecewiseLinearPolicy --> low level:  coefficients.csv / .md / .png,
                         |                                         subpolicies.png
                         +-> backend --> N deterministic episodes --> high level: sequence.png,
                                         (torch | onnx | c)           transitions.png, states.png
                                                                      usage.json, episodes.npz
                                                                      card.html (all of it, one page)

Low level: the exact float32 coefficients of every sub-policy (pre = coefficients[k] @ obs + bias).
High level: which sub-policy the gate chose at each step of N episodes, and how often, for how
long and after which other one. A checkpoint is explained through torch, an artifact through
what it deploys (its C when it holds C, else its ONNX gate; an int8 artifact through its
fixed-point C, backend c-int8, or numpy-int8, which is bit-identical to it). An int8 artifact's
card and usage.json also hold the integer controller beside the float one (``quant_summary``):
the integer coefficient table with its formats and the real value of every integer, the
agreement and return kept that compile measured, and the float controller's usage on the same
task seeds; coefficients_q.csv holds that table exactly. Everything is written into a
staging folder renamed into place at the end, so an error leaves no output folder behind.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import re
import tempfile
import time
import unicodedata
from pathlib import Path
from typing import Any

import numpy as np
from jinja2 import Environment, FileSystemLoader, StrictUndefined
from matplotlib import colormaps
from matplotlib.colors import to_hex

from hcexport import __version__, resources, trusted
from hcexport.analysis import radii, reach, tree_reach
from hcexport.analysis.domain import ON_CIRCLE
from hcexport.analysis.fidelity import fidelity_record
from hcexport.backends import NumpyPolicy, Policy
from hcexport.commands.explain import plots
from hcexport.errors import BadInput, VerificationFailed
from hcexport.formats.fsutil import atomic_dir
from hcexport.pipeline.reachability import decide, task_domain
from hcexport.policy import PiecewiseLinearPolicy, pre_activation
from hcexport.quant.scheme import ACTION_FRAC, OBS_FINE_BITS, QuantizedPolicy
from hcexport.sim import contract, envs
from hcexport.sim.envs import check_seeds
from hcexport.sim.rollout import Episode, rollout, single

BACKENDS = trusted.BACKENDS
SATURATION = 3.0
"""|pre-activation| above which tanh is saturated (tanh(3) = 0.995: the action is at a bound)."""
PICTURES = ("coefficients.png", "subpolicies.png", "sequence.png", "transitions.png", "states.png")
TREE_PICTURE = "tree.png"
"""A tree-gated policy's card also draws its gate (plots.tree_diagram) and prints its rules (rules.txt)."""
"""In card order; their titles and captions are in templates/card.html.j2."""


def check_env(policy: PiecewiseLinearPolicy, env: str) -> None:
    """The task must give the observations the policy reads and take the actions it gives."""
    envs.check_contract(env, policy.obs_dim, policy.act_dim, policy.observation_keys)


def _check_paths(source: Path, out_dir: Path, force: bool) -> None:
    if out_dir.exists() and not force:
        raise BadInput(f"output {str(out_dir)!r} already exists; pass --force to replace it")
    s, o = source.resolve(), out_dir.resolve()
    if s == o or s in o.parents or o in s.parents:
        raise BadInput(f"output {str(out_dir)!r} and source {str(source)!r} overlap; write the explanation elsewhere")


def make_backend(src: trusted.Source, name: str | None, workdir: Path) -> tuple[str, Policy]:
    """The policy that drives the episodes: torch for a checkpoint; for an artifact, its C if it
    holds C (an int8 artifact's fixed-point C: c-int8), else onnxruntime on gate.onnx, built from
    the checked bytes (hcexport.trusted). A checkpoint explained through onnx or c is compiled in
    memory first; c-int8 and numpy-int8 need an int8 artifact."""
    if name is None and src.policy.tree is not None:  # torch would be the neural actor it was distilled from
        name = "numpy" if src.kind == "checkpoint" else "c" if (src.art and src.art.c_name) else "onnx"
    if name is None:
        name = ("torch" if src.kind == "checkpoint" else "c-int8" if (src.art and src.art.quant is not None)
                else "c" if (src.art and src.art.c_name) else "onnx")
    if name not in BACKENDS:
        raise BadInput(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")
    if name == "torch" and src.ckpt is None:
        raise BadInput(f"{src.path} is an artifact: it holds no torch actor; use --backend onnx or c")
    art = src.art or trusted.from_policy(src.policy, "c")
    if name == "c" and art.c_name is None:
        raise BadInput(f"artifact {src.path} holds no C; compile it with --target c or use --backend onnx")
    return name, trusted.make_backend(name, art, workdir, ckpt=src.ckpt)


# ----------------------------------------------------------------------------- usage figures

def run_lengths(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value, length) of each maximal run of one sub-policy held on consecutive steps."""
    k = np.asarray(k)
    if len(k) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    return k[starts], np.diff(np.r_[starts, len(k)])


def saturated(policy: PiecewiseLinearPolicy, obs: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Per step: is |coefficients[k] @ obs + bias| > SATURATION for any action (float64)?"""
    pre = pre_activation(policy.coefficients.astype(np.float64), policy.bias.astype(np.float64), k,
                         obs.astype(np.float64))
    return np.abs(pre).max(axis=1) > SATURATION


def usage(policy: PiecewiseLinearPolicy, episodes: list[Episode]) -> dict[str, Any]:
    """Share of steps, runs, transitions and saturation of every sub-policy over the episodes.
    Runs and transitions never cross an episode boundary."""
    d = policy.num_subpolicies
    steps, runs, run_steps, sat = np.zeros(d, int), np.zeros(d, int), np.zeros(d, int), np.zeros(d, int)
    trans = np.zeros((d, d), int)
    for ep in episodes:
        k = ep.k.astype(int)
        if len(k) and (k.min() < 0 or k.max() >= d):
            raise VerificationFailed(f"the backend chose sub-policy {int(k.max() if k.max() >= d else k.min())}; "
                                     f"the policy has {d} (0 to {d - 1})")
        steps += np.bincount(k, minlength=d)
        vals, lens = run_lengths(k)
        runs += np.bincount(vals, minlength=d)
        run_steps += np.bincount(vals, weights=lens, minlength=d).astype(int)
        sat += np.bincount(k[saturated(policy, ep.obs, k)], minlength=d)
        np.add.at(trans, (k[:-1], k[1:]), 1)
    total = int(steps.sum())
    share = steps / max(total, 1)
    returns = [ep.ret for ep in episodes]
    subs = [{"index": i, "label": f"B{i}", "steps": int(steps[i]), "share": float(share[i]), "runs": int(runs[i]),
             "mean_run_length": float(run_steps[i] / runs[i]) if runs[i] else None,
             "saturated_share": float(sat[i] / steps[i]) if steps[i] else None} for i in range(d)]
    return {
        "num_subpolicies": d, "steps": total, "episode_steps": [len(ep.k) for ep in episodes],
        "returns": returns, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
        "steps_per_subpolicy": [int(v) for v in steps], "share_per_subpolicy": [float(v) for v in share],
        "dead_subpolicies": [i for i in range(d) if steps[i] == 0],
        "distinct_subpolicies": int((steps > 0).sum()),
        "runs": int(runs.sum()), "mean_run_length": float(total / max(int(runs.sum()), 1)),
        "saturation_threshold": SATURATION, "saturated_share": float(sat.sum() / max(total, 1)),
        "subpolicies": subs, "transitions": trans.tolist(),
    }


# ----------------------------------------------------------------------------- tables

def _exact(x: float) -> str:
    """A float32 as the shortest decimal of its exact double value: parsed as float64 or as
    float32 it gives back the same bits (-0.0 included)."""
    return repr(float(np.float32(x)))


def table_rows(policy: PiecewiseLinearPolicy) -> list[tuple[int, int]]:
    """(sub-policy, action) of every table row, sub-policy major."""
    return [(i, j) for i in range(policy.num_subpolicies) for j in range(policy.act_dim)]


FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
"""A spreadsheet reads a cell that starts with one of these as a formula (OWASP, CSV injection)."""


def csv_text(name: str) -> str:
    """A name as an inert spreadsheet cell: one that would start a formula gets a leading
    apostrophe, as OWASP advises. Only names pass through here, never numbers, so a
    coefficient such as -0.5 is written as it is."""
    return "'" + name if name.startswith(FORMULA_START) else name


def coefficients_csv(policy: PiecewiseLinearPolicy, share: list[float]) -> bytes:
    """Columns by position: subpolicy, action, one per feature (in observation order), bias,
    step_share. One row per (sub-policy, action). Names are made inert (``csv_text``)."""
    buf = io.StringIO()
    # CRLF (RFC 4180): the writer then quotes any name holding a CR or LF, which would otherwise
    # split its row
    w = csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL)
    w.writerow(["subpolicy", "action", *(csv_text(f) for f in policy.feature_names), "bias", "step_share"])
    for i, j in table_rows(policy):
        w.writerow([f"B{i}", csv_text(policy.action_names[j]), *(_exact(v) for v in policy.coefficients[i, j]),
                    _exact(policy.bias[j]), repr(float(share[i]))])
    return buf.getvalue().encode("utf-8")


def visible(name: str) -> str:
    """Control and format characters (newlines, NUL, bidi overrides) shown by code point: a
    right-to-left override as [U+202E]."""
    return "".join(f"[U+{ord(c):04X}]" if unicodedata.category(c)[0] == "C" or unicodedata.category(c) in ("Zl", "Zp")
                   else c for c in str(name))


def _md(name: str) -> str:
    """A name as inert Markdown table text: no HTML (entities), no emphasis, links or cell breaks."""
    ents = {"<": "&lt;", ">": "&gt;", "&": "&amp;"}
    return "".join(ents.get(c) or ("\\" + c if c in "\\`*_[]|~$#!" else c) for c in visible(name))


def coefficients_md(policy: PiecewiseLinearPolicy, share: list[float]) -> bytes:
    head = ["sub-policy", "action", *(_md(f) for f in policy.feature_names), "bias", "share of steps"]
    lines = ["# Sub-policy coefficients", "",
             ("pre = coefficients[k] @ obs + bias; action = low + (tanh(pre) + 1) / 2 * (high - low). "
             "float32 values, 9 significant digits (exact); coefficients.csv holds the same values."), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, j in table_rows(policy):
        cells = [f"B{i}", _md(policy.action_names[j]), *(f"{float(v):.9g}" for v in policy.coefficients[i, j]),
                 f"{float(policy.bias[j]):.9g}", f"{100 * share[i]:.2f}%"]
        lines.append("| " + " | ".join(cells) + " |")
    return ("\n".join(lines) + "\n").encode("utf-8")


# ----------------------------------------------------------------------------- the int8 controller

CALIBRATION_RECORD = ("agreement_", "return_", "measured_by")
"""The keys of an int8 artifact's calibration record (quant.json) that explain shows: the
agreement and the closed-loop return compile measured, and the command that measured them."""


def quant_table(qp: QuantizedPolicy) -> dict[str, Any]:
    """The integer sub-policy table and what each integer stands for: coefficient C_q[k][a][i]
    is C_q 2^e_i with e_i = f_i + 16 - P (per unit of obs32[i], whose unit is 2^-(f_i + 16));
    bias B_q[a] is B_q 2^-P. The real coefficients are exact in float64 (int32 times a power
    of two); a bias is the nearest float64 (|B_q| may exceed 2^53)."""
    exps = [int(f) + OBS_FINE_BITS - qp.pre_frac for f in qp.obs_shift]
    real = qp.coefficients.astype(np.float64) * np.ldexp(1.0, np.asarray(exps, np.int64))[None, None, :]
    bias_real = qp.bias.astype(np.float64) * np.ldexp(1.0, -qp.pre_frac)
    return {"coefficient_unit_exponent": exps, "bias_unit_exponent": -qp.pre_frac,
            "coefficients_q": qp.coefficients.tolist(), "bias_q": qp.bias.tolist(),
            "coefficients_real": real.tolist(), "bias_real": bias_real.tolist()}


def quant_summary(p: PiecewiseLinearPolicy, qp: QuantizedPolicy, backend: str, eps: list[Episode],
                  float_eps: list[Episode]) -> dict[str, Any]:
    """usage.json's and the card's "quant": the integer controller beside the float one. Its
    table (``quant_table``) with the largest |real - float32| coefficient difference, its formats,
    the calibration record compile wrote (agreement, return kept, the command), the float
    controller's usage on the same task seeds (the numpy float64 reference driving its own
    episodes), and how often the float gate chooses the int8 controller's k on the int8
    episodes' own observations."""
    table = quant_table(qp)
    real = np.asarray(table["coefficients_real"])
    float_use = usage(p, float_eps)
    obs = np.concatenate([ep.obs for ep in eps])
    k = np.concatenate([ep.k for ep in eps]).astype(np.int64)
    k_float = np.argmax(NumpyPolicy(p).logits(obs), axis=1)
    same = int((k_float == k).sum())
    record = {key: v for key, v in (qp.calibration or {}).items() if key.startswith(CALIBRATION_RECORD)}
    return {
        "precision": qp.precision, "backend": backend,
        "formats": {"obs_shift": [int(f) for f in qp.obs_shift], "obs_fine_bits": OBS_FINE_BITS,
                    "pre_frac": qp.pre_frac, "logit_scale": qp.logit_scale, "action_frac": ACTION_FRAC,
                    "gate_bytes": qp.gate_bytes(),
                    "coefficient": "C_q[k][a][i] * 2^(f_i + 16 - P): per unit of obs32[i] = obs[i] * 2^(f_i + 16)",
                    "bias": "B_q[a] * 2^-P"},
        **table,
        "max_abs_coefficient_error": float(np.max(np.abs(real - p.coefficients.astype(np.float64)))),
        "calibration": record,
        "float_usage": {"backend": "numpy", **{key: float_use[key] for key in
                        ("steps", "returns", "return_mean", "steps_per_subpolicy", "share_per_subpolicy",
                         "dead_subpolicies", "distinct_subpolicies")}},
        "same_k_as_float": {"steps": len(k), "same": same, "share": same / max(len(k), 1),
                            "float": "argmax of the numpy float64 gate on the int8 episodes' observations"},
    }


def coefficients_q_csv(p: PiecewiseLinearPolicy, q: dict[str, Any]) -> bytes:
    """One row per (sub-policy, action, term), term a feature or "bias": the integer, the
    exponent e of its unit (it stands for integer * 2^e), that real value (shortest exact
    float64 text) and the float32 value it was quantised from. Names are made inert."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL)
    w.writerow(["subpolicy", "action", "term", "integer", "unit_exponent", "real", "float32"])
    for i, j in table_rows(p):
        for f, name in enumerate(p.feature_names):
            w.writerow([f"B{i}", csv_text(p.action_names[j]), csv_text(name), q["coefficients_q"][i][j][f],
                        q["coefficient_unit_exponent"][f], repr(q["coefficients_real"][i][j][f]),
                        _exact(p.coefficients[i, j, f])])
        w.writerow([f"B{i}", csv_text(p.action_names[j]), "bias", q["bias_q"][j], q["bias_unit_exponent"],
                    repr(q["bias_real"][j]), _exact(p.bias[j])])
    return buf.getvalue().encode("utf-8")


def _quant_card(p: PiecewiseLinearPolicy, q: dict[str, Any], use: dict, fmt: str) -> dict[str, Any]:
    """What the card's int8 sections show, formatted."""
    d = p.num_subpolicies
    rows = [{"label": f"B{i}", "action": _short(visible(p.action_names[j]), 32),
             "dead": use["steps_per_subpolicy"][i] == 0,
             "cells": [(str(q["coefficients_q"][i][j][f]), fmt.format(q["coefficients_real"][i][j][f]),
                        f"{q['coefficients_q'][i][j][f]} x 2^{q['coefficient_unit_exponent'][f]} = "
                        f"{q['coefficients_real'][i][j][f]!r} (float32 {_exact(p.coefficients[i, j, f])})")
                       for f in range(p.obs_dim)],
             "bias": (str(q["bias_q"][j]), fmt.format(q["bias_real"][j]))} for i, j in table_rows(p)]
    fu = q["float_usage"]
    usage_rows = [{"label": f"B{i}", "steps": use["steps_per_subpolicy"][i],
                   "share": f"{100 * use['share_per_subpolicy'][i]:.1f}%", "float_steps": fu["steps_per_subpolicy"][i],
                   "float_share": f"{100 * fu['share_per_subpolicy'][i]:.1f}%"} for i in range(d)]
    record = [(visible(key), visible(str(v))) for key, v in q["calibration"].items() if key != "measured_by"]
    return {"rows": rows, "units": [f"2^{e}" for e in q["coefficient_unit_exponent"]],
            "bias_unit": f"2^{q['bias_unit_exponent']}", "usage": usage_rows, "record": record,
            "measured_by": visible(str(q["calibration"].get("measured_by", "not recorded"))),
            "same": q["same_k_as_float"], "float_return": fu["return_mean"], "precision": q["precision"],
            "backend": q["backend"], "pre_frac": q["formats"]["pre_frac"],
            "max_error": f"{q['max_abs_coefficient_error']:.3g}",
            "gate_bytes": sum(q["formats"]["gate_bytes"].values()),
            "obs": [{"name": _short(visible(name)), "shift": q["formats"]["obs_shift"][i],
                     "fine": q["formats"]["obs_shift"][i] + OBS_FINE_BITS} for i, name in enumerate(p.feature_names)]}


# ----------------------------------------------------------------------------- card

def _short(text: str, limit: int = 48) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "\u2026"


def _cell_color(v: float, lim: float) -> str:
    rgb = np.array(colormaps["RdBu_r"](0.5 + 0.5 * v / lim)[:3])
    r, g, b = (float(c) for c in 0.35 * rgb + 0.65)  # pale, so the number stays readable
    return to_hex((r, g, b))


def _provenance(src: trusted.Source, env: str, backend: str, use: dict, seed: int,
                max_steps: int | None) -> list[tuple[str, str]]:
    p, prov = src.policy, src.policy.provenance or {}
    train, ev = prov.get("training") or {}, prov.get("evaluation") or {}
    made_by = (f"checkpoint written by {prov.get('checkpoint_hcexport_version', '?')}" if src.ckpt else
               f"artifact compiled by {__version__}" if src.art else "")
    backend_text = {"torch": "torch (the checkpoint's actor)", "numpy": "numpy float64 reference",
                    "onnx": "onnxruntime on gate.onnx", "c": "the generated C, compiled and called through ctypes",
                    "c-int8": "the fixed-point C (the int8 artifact's header), compiled and called through ctypes",
                    "numpy-int8": "the numpy integer reference, bit-identical to the fixed-point C"}
    if src.art is not None and src.art.quant is not None and backend == "c":
        backend_text["c"] = "the float C of the int8 artifact's checked float arrays (not what it deploys)"
    rows = [("Source", f"{src.kind} {src.path.name}"), ("Source sha256", p.source_sha256),
            ("Task trained on", p.env), ("Task explained", env),
            ("Observation", f"{p.obs_dim} features from {', '.join(p.observation_keys)}"),
            ("Actions", f"{p.act_dim}: " + ", ".join(_short(a, 32) for a in p.action_names)),
            ("Sub-policies (d_G)", str(p.num_subpolicies)),
            ("Gate", " \u2192 ".join(map(str, (p.obs_dim, *p.gate_hidden, p.num_subpolicies))) +
             f" (ReLU, first argmax); {p.macs_per_step} multiply-adds per step") if p.tree is None else
            ("Gate", f"a decision tree: depth {p.tree.depth}, {p.tree.leaves} leaves, {p.tree.splits} float32 comparisons "
             "(at most " + str(p.tree.depth) + " per step), distilled by hcexport distill from the neural gate " +
             " \u2192 ".join(map(str, (p.obs_dim, *p.gate_hidden, p.num_subpolicies))) +
             f"; {p.macs_per_step} multiply-adds per step (the sub-policy alone)"),
            ("hcexport", f"{__version__} (this card); {made_by}"), ("Backend explained", backend_text[backend])]
    qp = src.art.quant if src.art is not None else None
    if qp is not None:
        rows.insert(8, ("Precision", f"{qp.precision} gate (int16 activations, int32 logits), fixed-point sub-policy "
                        f"stage (Q{qp.pre_frac} coefficients per unit of obs32, int16 Q15 actions); gate constants "
                        f"{sum(qp.gate_bytes().values())} bytes"))
    imitation = imitation_rows(train.get("imitation")) if train else []
    if train:
        if "steps" in train or not imitation:
            rows.append(("Training", f"{train.get('steps', '?')} steps, seed {train.get('seed', '?')}"))
        if train.get("command"):
            rows.append(("Training command", str(train["command"])))
    rows.extend(imitation)
    if ev.get("returns"):
        r = np.asarray(ev["returns"], float)
        rows.append(("Training evaluation returns", f"{r.mean():.1f} \u00b1 {r.std():.1f} over {len(r)} episodes: "
                     + ", ".join(f"{v:.1f}" for v in r)))
    e = len(use["returns"])
    seeds = f"task seed {seed}" if e == 1 else f"task seeds {seed} to {seed + e - 1}"
    rows.append(("Episodes explained", f"{e} deterministic episode{'s' * (e > 1)} (first-argmax gate), {seeds}"
                 + (f", at most {max_steps} steps each" if max_steps else "")))
    return [(key, visible(value)) for key, value in rows]


def imitation_rows(rec: Any) -> list[tuple[str, str]]:
    """The card's rows for a policy that ``hcexport imitate`` made (its checkpoint's
    training.imitation): the teacher, and its return beside the student's on the same held-out
    seeds, as imitate measured them; fine-tuning when there was any. Plain data from the file:
    whatever is missing or not a number is left out, never guessed."""
    if not isinstance(rec, dict):
        return []
    teacher, ev = rec.get("teacher"), rec.get("eval")
    teacher, ev = teacher if isinstance(teacher, dict) else {}, ev if isinstance(ev, dict) else {}

    def mean(key: str) -> float | None:
        v = ev.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                       for x in v):
            return None
        return float(np.mean(v))

    its = rec.get("iterations")
    rows = [("Imitated from", f"{teacher.get('kind', '?')} teacher {teacher.get('source', '?')}, by hcexport imitate "
             f"(DAgger, {len(its) if isinstance(its, list) else '?'} iterations)")]
    if isinstance(teacher.get("sha256"), str):
        rows.append(("Teacher sha256", teacher["sha256"]))
    s, t, seeds = mean("student_returns"), mean("teacher_returns"), ev.get("eval_seeds")
    if s is not None and t is not None:
        where = (f" on task seeds {seeds[0]} to {seeds[-1]} (held out)" if isinstance(seeds, list) and seeds else "")
        share = f", {100 * s / t:.1f} % of the teacher's" if t > 0 else ""
        rows.append(("Return: student / teacher", f"{s:.1f} / {t:.1f}{where}{share} (at imitation's end)"))
    ft = rec.get("finetune")
    if isinstance(ft, dict):
        rows.append(("Fine-tuned", f"{ft.get('steps', '?')} SAC steps from the imitated actor (the returns above are "
                     "before it; the training evaluation's after)"))
    return rows


def feature_units(p: PiecewiseLinearPolicy) -> list[str] | None:
    """Each feature's unit, from the policy's sensor contract or (a checkpoint's) its task's, as the card shows."""
    s = p.sensors or contract.for_policy(p)
    return [f.unit for f in s.features] if s is not None else None


MAX_PHASE_PORTRAITS = 2
"""A task with more cos/sin pairs (walker's seven bodies) is shown by its PCA instead."""


def phase_axes(p: PiecewiseLinearPolicy) -> list[plots.PhaseAxes]:
    """The angle/velocity axes of the states picture: each cos/sin pair of the task's observation
    (sim.contract.circles) with the angular velocity (unit rad/s) of the same body, from the
    sensor contract. The element that is the body's z-z rotation entry is the cosine, so that
    angle 0 is upright; the only rad/s feature goes with the only pair. [] when the policy has
    no contract, no pair has a velocity, or there are more than MAX_PHASE_PORTRAITS pairs."""
    s = p.sensors or contract.for_policy(p)
    if s is None or p.env not in envs.TASKS:
        return []
    pairs = contract.circles(p.env)
    if not pairs or len(pairs) > MAX_PHASE_PORTRAITS:
        return []
    feats = s.features
    rates = [i for i, f in enumerate(feats) if f.unit == "rad/s"]
    out: list[plots.PhaseAxes] = []
    for i, j in pairs:
        found = re.match(r"xmat\[body '([^']*)'\]", feats[i].source) if feats[i].source else None
        body = found.group(1) if found else None
        mine = [r for r in rates if body is not None and f"'{body}'" in feats[r].meaning]
        if not mine and len(pairs) == 1 and len(rates) == 1:
            mine = rates
        if len(mine) != 1:
            continue
        zz = [e for e in (i, j) if feats[e].source.endswith("(zz)")]
        cos, sin = (zz[0], j if zz[0] == i else i) if len(zz) == 1 else (i, j)
        out.append(plots.PhaseAxes(cos=cos, sin=sin, velocity=mine[0], body=body or p.feature_names[i],
                                   upright=len(zz) == 1))
    return out


def tree_summary(p: PiecewiseLinearPolicy, obs: np.ndarray) -> dict[str, Any]:
    """usage.json's and the card's "tree": the rules (if/else, thresholds in the features' units),
    each leaf's sub-policy, share of the visited steps and fidelity to the neural gate it was
    distilled from (analysis.fidelity.fidelity_record), and the tree's node arrays."""

    assert p.tree is not None
    fid = fidelity_record(p, obs)
    rows = {r["leaf"]: r for r in fid["leaves"]}
    units = feature_units(p)

    def note(j: int) -> str:
        r = rows[j]
        f = "n/a" if r["fidelity"] is None else f"{100 * r['fidelity']:.1f} %"
        return f"{100 * r['share']:.1f} % of steps, fidelity {f}"

    return {"depth": p.tree.depth, "leaves": p.tree.leaves, "splits": p.tree.splits, "fidelity": fid["fidelity"],
            "states": fid["states"], "leaf_rows": fid["leaves"],
            "rules": [visible(line) for line in p.tree.rules(p.feature_names, units, note)],
            "nodes": p.tree.to_dict(), "distillation": (p.provenance or {}).get("tree")}


def render_card(src: trusted.Source, env: str, backend: str, use: dict, stage: Path, seed: int, max_steps: int | None,
                proof: dict, quant: dict | None = None, tree: dict | None = None) -> bytes:
    p = src.policy
    lim = float(np.max(np.abs(p.coefficients))) or 1.0
    colors = plots.subpolicy_colors(p.num_subpolicies)
    wide = p.obs_dim > 12  # a wide table fits the page with 2 decimals
    fmt, rounding = ("{:.2f}", "2 decimals") if wide else ("{:.3g}", "3 significant digits")
    rows = [{"label": f"B{i}", "color": colors[i], "action": _short(visible(p.action_names[j]), 32),
             "dead": use["steps_per_subpolicy"][i] == 0,
             "cells": [(fmt.format(float(v)), _exact(v), _cell_color(float(v), lim)) for v in p.coefficients[i, j]],
             "bias": fmt.format(float(p.bias[j])), "share": f"{100 * use['share_per_subpolicy'][i]:.1f}%"}
            for i, j in table_rows(p)]
    images = {f: "data:image/png;base64," + base64.b64encode((stage / f).read_bytes()).decode("ascii")
              for f in PICTURES}
    tree_image = ("data:image/png;base64," + base64.b64encode((stage / TREE_PICTURE).read_bytes()).decode("ascii")
                  if tree is not None else None)
    jenv = Environment(loader=FileSystemLoader(str(resources.templates_dir())), autoescape=True, undefined=StrictUndefined)
    html = jenv.get_template("card.html.j2").render(
        title=f"HC policy card: {_short(visible(p.env), 60)}", provenance=_provenance(src, env, backend, use, seed, max_steps),
        features=[{"full": visible(f), "short": _short(visible(f))} for f in p.feature_names],
        rows=rows, subs=[dict(s, color=colors[s["index"]]) for s in use["subpolicies"]], use=use, images=images,
        threshold=SATURATION, d=p.num_subpolicies, rounding=rounding, wide=wide, contract=contract_rows(p),
        proof=proof, quant=_quant_card(p, quant, use, fmt) if quant is not None else None,
        tree=tree, tree_image=tree_image)
    return html.encode("utf-8")


def contract_rows(p: PiecewiseLinearPolicy) -> dict[str, Any]:
    """The card's sensor contract (a checkpoint's derived from its task, as compile does): one
    row per feature and per action, and the timing."""
    s, r = p.sensors or contract.for_policy(p), p.ranges
    features = []
    for i, name in enumerate(p.feature_names):
        f = s.features[i] if s is not None else None
        features.append({
            "index": i, "name": visible(name), "unit": f.unit if f else "unknown", "source": f.source if f else "unknown",
            "meaning": f.meaning if f else "unknown",
            "range": (f"[{float(r.min[i]):.4g}, {float(r.max[i]):.4g}]" if r is not None else "not recorded"),
            "percentiles": (f"[{float(r.p0_1[i]):.4g}, {float(r.p99_9[i]):.4g}]" if r is not None else ""),
        })
    actions = [{"index": i, "name": visible(name), "low": f"{float(p.action_low[i]):g}", "high": f"{float(p.action_high[i]):g}",
                "unit": s.actions[i].unit if s else "unknown", "drives": s.actions[i].drives if s else "unknown"}
               for i, name in enumerate(p.action_names)]
    timing = (f"{s.control_period_s:g} s per control step ({s.physics_steps_per_control} physics step(s) of "
              f"{s.physics_timestep_s:g} s); derived from {s.derived_from}" if s is not None else
              "unknown: hcexport derives the contract only for the dm_control tasks it offers")
    ranges = (f"{r.count} observations, source {r.source}" + (f", task seeds from {r.seed}" if r.seed is not None else "")
              if r is not None else "not recorded (compile with --ranges-from-episodes N)")
    return {"features": features, "actions": actions, "timing": timing, "ranges": ranges,
            "guard": "safe" if p.range_guard else "off"}


REACH_TIME_LIMIT = 30.0
"""Seconds explain gives the reachability verdicts (hcexport prove gives more)."""
WIDEN_TIME_LIMIT = 10.0
"""Seconds explain gives the widening margins of the verdicts together (prove gives them what its
--time-limit leaves); a scale left undecided in them never counts as holding."""
WIDEN_SAMPLES = 20_000
"""Random physical observations per grown box (prove: --samples)."""


def widening_text(w: reach.Widening) -> str:
    """A verdict's widening margin in a few words, for the card."""
    def pct(s: float) -> str:
        return f"{100 * s:.3g} %"

    if w.kind == "monotone":
        return "every wider box"
    if w.kind == "not sought" or w.holds_up_to is None:
        return "not sought"
    held = f"up to {pct(w.holds_up_to)} wider" if w.holds_up_to else "the box only"
    if w.breaks_at is None:
        if w.undecided:
            return f"{held}; undecided at {pct(w.undecided[0])} (time limit)"
        return f"{held} (the widest box tried)" if w.holds_up_to >= w.max_scale else f"{held}; {w.note}"
    gap = f"; undecided at {pct(w.undecided[0])}" if w.undecided else ""
    what = "reachable" if w.broken_by == "reachable" else "ties within rounding"
    return f"{held}{gap}; {what} at {pct(w.breaks_at)}"


def prove_summary(p: PiecewiseLinearPolicy, obs: np.ndarray) -> dict[str, Any]:
    """usage.json's and the card's "reachability" (a verdict per sub-policy over the training box,
    analysis.reach) and "noise_radii" (certified radii of the visited states, analysis.radii), or
    the reason each is absent (no training ranges, a range 0 wide)."""
    out: dict[str, Any] = {}
    try:
        widths = radii.training_widths(p)
    except BadInput as e:
        return {"reachability": {"absent": str(e)}, "noise_radii": {"absent": str(e)}}
    domain = task_domain(p)
    result = decide(p, domain, REACH_TIME_LIMIT)  # a tree's exactly, by leaf boxes (hcexport.analysis.tree_reach)
    t = time.monotonic()
    wide = reach.widen_all(p, domain, result, WIDEN_TIME_LIMIT, samples=WIDEN_SAMPLES,
                           exact=None if p.tree is None else lambda d: tree_reach.decide(p, d)[0])
    out["reachability"] = {"verdicts": [v.verdict for v in result.verdicts], "methods": [v.method for v in result.verdicts],
                           "delta": result.delta, "seconds": round(result.seconds, 3),
                           "counts": {name: result.count(name) for name in reach.VERDICTS},
                           "circles": [[c.cos, c.sin] for c in result.domain.circles],
                           "on_circle_tolerance": ON_CIRCLE,
                           "widening": [w.to_dict() for w in wide], "widening_text": [widening_text(w) for w in wide],
                           "widening_time_limit": WIDEN_TIME_LIMIT, "widening_seconds": round(time.monotonic() - t, 3)}
    r = radii.certified_radii(p, obs, widths) if p.tree is None else tree_reach.exact_radii(p, obs, widths)
    summary = r.summary()
    per_k = {}
    for k in range(p.num_subpolicies):
        mine = r.radius[r.k == k]
        per_k[str(k)] = None if not len(mine) else float(np.min(mine))
    out["noise_radii"] = {**summary, "min_per_subpolicy": per_k,
                          "noise_model": "independent bounded error per feature, r x (max - min) of its training range"}
    return out


# ----------------------------------------------------------------------------- entry point

def run(source: Path, out_dir: Path, env: str | None = None, episodes: int = 5, seed: int = 0, force: bool = False,
        backend: str | None = None, max_steps: int | None = None) -> dict[str, Any]:
    """Explain ``source`` (a checkpoint or an artifact folder) into the new folder ``out_dir``.

    Returns {"out_dir", "files", "env", "backend", "source", "source_sha256", "figures", "usage"}:
    usage is what usage.json holds (share of steps per sub-policy, dead ones, mean run length,
    saturated share, returns, transitions), figures what each picture drew (its panels).
    ``backend`` overrides the choice of make_backend; ``max_steps`` truncates each episode.
    """
    source, out_dir = Path(source), Path(out_dir)
    check_seeds(seed, episodes)
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 2):
        raise BadInput(f"--max-steps is {max_steps!r}, expected an integer >= 2")
    if backend is not None and backend not in BACKENDS:
        raise BadInput(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    _check_paths(source, out_dir, force)
    src = trusted.open_source(source)
    env = env or src.policy.env
    check_env(src.policy, env)
    p = src.policy
    with tempfile.TemporaryDirectory(prefix="hcexport-explain-") as tmp, atomic_dir(out_dir, force) as stage:
        backend, actor = make_backend(src, backend, Path(tmp))
        eps = [rollout(env, seed + e, single(actor), p.observation_keys, max_steps) for e in range(episodes)]
        use = usage(p, eps)
        proof = prove_summary(p, np.concatenate([ep.obs for ep in eps]))
        share = use["share_per_subpolicy"]
        (stage / "coefficients.csv").write_bytes(coefficients_csv(p, share))
        (stage / "coefficients.md").write_bytes(coefficients_md(p, share))
        quant = None
        if src.art is not None and src.art.quant is not None:
            float_eps = [rollout(env, seed + e, single(NumpyPolicy(p)), p.observation_keys, max_steps)
                         for e in range(episodes)]
            quant = quant_summary(p, src.art.quant, backend, eps, float_eps)
            (stage / "coefficients_q.csv").write_bytes(coefficients_q_csv(p, quant))
        share_a = np.asarray(share)
        figures = {
            "coefficients.png": plots.coefficients_heatmap(stage / "coefficients.png", p.coefficients, p.bias,
                                                           p.feature_names, p.action_names, share_a),
            "subpolicies.png": plots.subpolicy_profiles(stage / "subpolicies.png", p.coefficients, p.feature_names,
                                                        p.action_names, share_a),
            "sequence.png": plots.sequence(stage / "sequence.png", [ep.k for ep in eps], p.num_subpolicies),
            "transitions.png": plots.transitions(stage / "transitions.png", np.asarray(use["transitions"])),
            "states.png": plots.states(stage / "states.png", np.concatenate([ep.obs for ep in eps]),
                                       np.concatenate([ep.k for ep in eps]).astype(int), p.feature_names,
                                       p.num_subpolicies, phase_axes(p)),
        }
        arrays = {"seeds": np.arange(seed, seed + episodes)}
        for e, ep in enumerate(eps):
            arrays.update({f"obs_{e}": ep.obs, f"k_{e}": ep.k.astype(np.int64), f"actions_{e}": ep.actions,
                           f"rewards_{e}": ep.rewards})
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]  # numpy's stub types the first kwarg as a bool
        (stage / "episodes.npz").write_bytes(buf.getvalue())
        meta = {"env": env, "backend": backend, "source": str(source), "source_kind": src.kind,
                "source_sha256": p.source_sha256, "hcexport_version": __version__, "seeds": arrays["seeds"].tolist(),
                "max_steps": max_steps, "figures": figures}
        extra: dict[str, Any] = {"quant": quant} if quant is not None else {}
        tree = None
        if p.tree is not None:
            tree = tree_summary(p, np.concatenate([ep.obs for ep in eps]))
            units = feature_units(p)
            figures[TREE_PICTURE] = plots.tree_diagram(stage / TREE_PICTURE, p.tree, p.feature_names, units,
                                                       {r["leaf"]: r for r in tree["leaf_rows"]}, p.num_subpolicies)
            (stage / "rules.txt").write_text("\n".join(tree["rules"]) + "\n", "utf-8")
            extra["tree"] = tree
        (stage / "usage.json").write_text(json.dumps({**meta, **use, **proof, **extra}, indent=2, allow_nan=False)
                                          + "\n", "utf-8")
        (stage / "card.html").write_bytes(render_card(src, env, backend, use, stage, seed, max_steps, proof, quant,
                                                      tree))
        files = sorted(f.name for f in stage.iterdir())
    return {"out_dir": str(out_dir), "files": files, "env": env, "backend": backend, "source": str(source),
            "source_sha256": p.source_sha256, "figures": figures, "usage": use, **extra}
