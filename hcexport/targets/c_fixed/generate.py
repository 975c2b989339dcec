"""The fixed-point C target: a QuantizedPolicy rendered into NAME.h (templates/policy_q.h.j2),
beside the hand-written integer kernels (c_runtime/hc_runtime_q.h, copied verbatim).

    QuantizedPolicy --render--> {NAME.h, hc_runtime_q.h}

NAME_act_q is pure integer; NAME_act converts at the edges only (hcexport.quant.scheme
documents both, and is their numpy reference bit for bit). The float literals (the edges'
scales) go through targets.c.generate's exact ``c_float_literal``; names are checked by
targets.c.names.CNames, and checkpoint text reaches the header only through ``comment_text``.
"""

from __future__ import annotations

import numpy as np

from hcexport import __version__, resources
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.targets.c.generate import c_float_literal, render_template
from hcexport.targets.c.names import CNames, comment_text

RUNTIME_HEADER = "hc_runtime_q.h"
TEMPLATE = "policy_q.h.j2"


def _int_rows(values: np.ndarray, per_line: int = 16) -> list[str]:
    """Integer literals, ``per_line`` to a line, each followed by a comma."""
    flat = [int(v) for v in np.asarray(values).reshape(-1)]
    return [" ".join(f"{v}," for v in flat[i:i + per_line]) for i in range(0, len(flat), per_line)]


def _int64_rows(values: np.ndarray, per_line: int = 4) -> list[str]:
    """int64 literals: INT64_C(v) (a plain literal past 2^31 would be long on some targets)."""
    flat = [int(v) for v in np.asarray(values).reshape(-1)]
    return [" ".join(f"INT64_C({v})," for v in flat[i:i + per_line]) for i in range(0, len(flat), per_line)]


def _coefficient_table(qp: QuantizedPolicy, per_block: int = 6) -> list[str]:
    """Comment lines: the real value of every integer coefficient, C_q 2^-P / obs32 scale_i (%.6g), one row
    per (sub-policy, action), features as columns [i], in blocks of ``per_block`` columns."""
    real = qp.coefficients.astype(np.float64) * np.ldexp(1.0, -qp.pre_frac) / qp.obs32_scale[None, None, :]
    bias = qp.bias.astype(np.float64) * np.ldexp(1.0, -qp.pre_frac)
    lines: list[str] = []
    for start in range(0, qp.obs_dim, per_block):
        cols = range(start, min(start + per_block, qp.obs_dim))
        head = "k  action | " + f"{'bias':>13} | " + " ".join(f"{f'[{i}]':>13}" for i in cols)
        lines += [head.rstrip(), "-" * len(head.rstrip())]
        for k in range(qp.num_subpolicies):
            for a in range(qp.act_dim):
                row = f"{k}  [{a}]".ljust(9) + " | " + f"{bias[a]:>13.6g} | "
                row += " ".join(f"{real[k, a, i]:>13.6g}" for i in cols)
                lines.append(row.rstrip())
        lines.append("")
    return lines[:-1]


def _plain(value: object, depth: int = 0) -> str:
    """A calibration record's value as one line of text: a dict as "key value; ...", a dict
    inside it as "(key value, ...)"."""
    if isinstance(value, dict):
        text = ("; " if depth == 0 else ", ").join(f"{k} {_plain(v, depth + 1)}" for k, v in value.items())
        return text if depth == 0 else f"({text})"
    return str(value)


def _context(qp: QuantizedPolicy, names: CNames, policy: PiecewiseLinearPolicy | None) -> dict:
    layers = []
    hidden = [layer.out_dim for layer in qp.layers if layer.relu]
    max_width = max(hidden) if hidden else 1
    for index, layer in enumerate(qp.layers):
        shared = layer.shift_count == 1
        layers.append({
            "index": index, "in_dim": layer.in_dim, "out_dim": layer.out_dim, "relu": layer.relu,
            "weight": [_int_rows(row) for row in layer.weight],
            "bias": _int_rows(layer.bias, 8), "multiplier": _int_rows(layer.multiplier, 6),
            "shift": _int_rows(layer.shift[:1] if shared else layer.shift), "shift_len": 1 if shared else layer.out_dim,
            "shift_stride": 0 if shared else 1,
            "src": "obs_q" if index == 0 else f"h[{(index - 1) % 2}]",
            "dst": "logits" if not layer.relu else f"h[{index % 2}]",
            "acc_scale_max": float(layer.acc_scale.max()), "out_scale_max": float(layer.out_scale.max()),
        })
    feature_names = policy.feature_names if policy is not None else tuple(f"feature {i}" for i in range(qp.obs_dim))
    action_names = policy.action_names if policy is not None else tuple(f"action {a}" for a in range(qp.act_dim))
    features = []
    for i in range(qp.obs_dim):
        s = float(qp.obs_scale[i])
        shift32 = int(qp.obs_shift[i]) + scheme.OBS_FINE_BITS
        features.append({"index": i, "name": comment_text(feature_names[i]), "shift": int(qp.obs_shift[i]),
                         "scale": c_float_literal(s), "shift32": shift32, "scale32": c_float_literal(2.0 ** -shift32),
                         "inv_scale": c_float_literal(2.0 ** shift32),
                         "limit": f"{scheme.OBS_Q_MAX * s:.6g}",
                         "trained": None if policy is None or policy.ranges is None else
                         f"[{float(policy.ranges.min[i]):.6g}, {float(policy.ranges.max[i]):.6g}]"})
    actions = []
    for a in range(qp.act_dim):
        actions.append({"index": a, "name": comment_text(action_names[a]),
                        "offset": c_float_literal(qp.action_mid[a]), "scale": c_float_literal(qp.action_scale[a]),
                        "safe": c_float_literal(qp.safe_action[a]), "safe_q": int(qp.safe_action_q[a])})
    cal = qp.calibration or {}
    bytes_ = qp.gate_bytes()
    guard = qp.range_min is not None and qp.range_max is not None
    if guard:
        assert qp.range_min is not None and qp.range_max is not None
        for i, f in enumerate(features):
            f["guard_min"], f["guard_max"] = c_float_literal(qp.range_min[i]), c_float_literal(qp.range_max[i])
            f["guard_text"] = f"[{float(qp.range_min[i]):.9g}, {float(qp.range_max[i]):.9g}]"
    return {
        "name": names.prefix, "NAME": names.macro, "version": __version__,
        "sha256": comment_text(qp.source_sha256 or "unknown", limit=80), "precision": qp.precision,
        "env": comment_text(policy.env) if policy is not None else "unknown",
        "obs_dim": qp.obs_dim, "act_dim": qp.act_dim, "num_subpolicies": qp.num_subpolicies,
        "gate_widths": [qp.obs_dim] + [layer.out_dim for layer in qp.layers], "max_width": max_width,
        "layers": layers, "features": features, "actions": actions,
        "coefficients": [[_int_rows(row, 8) for row in sub] for sub in qp.coefficients],
        "bias": _int64_rows(qp.bias), "pre_frac": qp.pre_frac, "pre_shift": qp.pre_frac - scheme.TANH_IN_FRAC,
        "tanh": _int_rows(qp.tanh), "tanh_entries": scheme.TANH_ENTRIES,
        "logit_scale": f"{qp.logit_scale:.17g}", "table": _coefficient_table(qp),
        "gate_bytes": bytes_, "gate_bytes_total": sum(bytes_.values()),
        "calibration": [comment_text(f"{k}: {_plain(v)}", limit=200) for k, v in cal.items()],
        "runtime_header": RUNTIME_HEADER, "range_guard": guard,
    }


def render(qp: QuantizedPolicy, name: str = "hc_policy", policy: PiecewiseLinearPolicy | None = None) -> dict[str, str]:
    """Every file of the fixed-point C target, name -> text: NAME.h and hc_runtime_q.h.
    ``policy``, the float policy it was calibrated from, only adds its names and task to the
    header's comments."""
    names = CNames(name)
    if name == RUNTIME_HEADER[:-2]:
        raise BadInput(f"C name {name!r} is the name of the integer runtime header; choose another")
    if policy is not None and (policy.obs_dim, policy.act_dim) != (qp.obs_dim, qp.act_dim):
        raise BadInput("the float policy given for the names does not match the quantised one")
    guard = None if qp.range_min is None or qp.range_max is None else (qp.range_min, qp.range_max)
    if policy is not None and (policy.range_guard != (guard is not None) or (
            guard is not None and policy.ranges is not None and not (
                np.array_equal(policy.ranges.min, guard[0]) and np.array_equal(policy.ranges.max, guard[1])))):
        raise BadInput("the quantised controller's range guard is not the float policy's (attach it with "
                       "hcexport.quant.calibrate.guarded)")
    files = {names.header: render_template(TEMPLATE, **_context(qp, names, policy))}
    files[RUNTIME_HEADER] = (resources.c_runtime_dir() / RUNTIME_HEADER).read_text(encoding="ascii")
    return files
