"""The fixed-point C target: a QuantizedPolicy rendered into NAME.h (templates/policy_q.h.j2),
beside the hand-written integer kernels (c_runtime/hc_runtime_q.h, copied verbatim).

    QuantizedPolicy --render--> {NAME.h, hc_runtime_q.h}

NAME_act_q is pure integer; NAME_act converts at the edges only (hcexport.quant.scheme
documents both, and is their numpy reference bit for bit). The float literals (the edges'
scales) go through targets.c.generate's exact literals (hexadecimal, and 9-digit decimals for
C++11/14); names are checked by targets.c.names.CNames, and checkpoint text reaches the header
only through ``comment_text``. The sensor contract's pieces are the float header's
(templates/_contract.j2, generate.contract_context).
"""

from __future__ import annotations

import zlib

import numpy as np

from hcexport import resources
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy, TaskContract
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.sensors import FeatureRanges
from hcexport.targets.c.generate import contract_context, render_template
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


def _task(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy | None) -> TaskContract:
    """The float policy's task; without one (a QuantizedPolicy rendered alone, as the unit tests
    do), placeholder names and the bounds the action map implies, the task "unknown"."""
    if policy is not None:
        return policy.task
    mid, half = qp.action_mid.astype(np.float64), qp.action_scale.astype(np.float64) * (1 << scheme.ACTION_FRAC)
    return TaskContract(env="unknown", observation_keys=(), feature_names=tuple(f"feature {i}" for i in range(qp.obs_dim)),
                        action_names=tuple(f"action {a}" for a in range(qp.act_dim)),
                        action_low=(mid - half).astype(np.float32), action_high=(mid + half).astype(np.float32))


def _ranges(qp: QuantizedPolicy, policy: PiecewiseLinearPolicy | None) -> FeatureRanges | None:
    if policy is not None:
        return policy.ranges
    if qp.range_min is not None:
        raise BadInput("an int8 controller with the range guard is rendered with its float policy (its ranges)")
    return None


def tables_crc32(qp: QuantizedPolicy, task: TaskContract, ranges: FeatureRanges | None) -> int:
    """CRC-32 (zlib's) of every constant table of the int8 NAME.h, in the order and as the
    little-endian bytes NAME_tables_crc32() folds them in: each gate layer's int8 weights [out][in],
    int32 bias and multipliers and int8 shift(s), then the int32 coefficients [k][a][i], the int64
    bias, the int16 tanh table and safe action_q, and the float32 edges: the observations' 2^shift,
    the action offset and scale, low, high, the safe action, and (with ranges) min and max."""
    arrays: list[tuple[np.ndarray, str]] = []
    for layer in qp.layers:
        shift = layer.shift[:1] if layer.shift_count == 1 else layer.shift
        arrays += [(layer.weight, "<i1"), (layer.bias, "<i4"), (layer.multiplier, "<i4"), (shift, "<i1")]
    inv = np.ldexp(np.float32(1.0), qp.obs_shift.astype(np.int32) + scheme.OBS_FINE_BITS)
    arrays += [(qp.coefficients, "<i4"), (qp.bias, "<i8"), (qp.tanh, "<i2"), (qp.safe_action_q, "<i2"),
               (inv, "<f4"), (qp.action_mid, "<f4"), (qp.action_scale, "<f4"), (task.action_low, "<f4"),
               (task.action_high, "<f4"), (qp.safe_action, "<f4")]
    if ranges is not None:
        arrays += [(ranges.min, "<f4"), (ranges.max, "<f4")]
    crc = 0
    for values, dtype in arrays:
        crc = zlib.crc32(np.ascontiguousarray(values, dtype=dtype).tobytes(), crc)
    return crc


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
    task, ranges = _task(qp, policy), _ranges(qp, policy)
    guard = qp.range_min is not None and qp.range_max is not None
    contract = contract_context(names, task, qp.safe_action, None if policy is None else policy.sensors, ranges,
                                guard, qp.source_sha256 or (policy.source_sha256 if policy is not None else "unknown"))
    grid = []
    for i in range(qp.obs_dim):
        s = float(qp.obs_scale[i])
        shift32 = int(qp.obs_shift[i]) + scheme.OBS_FINE_BITS
        grid.append({"index": i, "name": comment_text(task.feature_names[i]), "shift": int(qp.obs_shift[i]),
                     "scale": s, "shift32": shift32, "scale32": 2.0 ** -shift32, "inv_scale": 2.0 ** shift32,
                     "limit": f"{scheme.OBS_Q_MAX * s:.6g}"})
    qactions = [{"index": a, "name": comment_text(task.action_names[a]), "offset": qp.action_mid[a],
                 "scale": qp.action_scale[a], "safe": qp.safe_action[a], "safe_q": int(qp.safe_action_q[a])}
                for a in range(qp.act_dim)]
    cal = qp.calibration or {}
    bytes_ = qp.gate_bytes()
    n, a, d = qp.obs_dim, qp.act_dim, qp.num_subpolicies
    gate_macs = sum(layer.in_dim * layer.out_dim for layer in qp.layers)
    return {
        **contract,
        "precision": qp.precision, "obs_dim": n, "act_dim": a, "num_subpolicies": d,
        "gate_widths": [n] + [layer.out_dim for layer in qp.layers], "max_width": max_width,
        # NAME_act's obs32 and action_q, act_q32's obs_q and logits, gate_q's two int16 buffers
        "scratch_bytes": 4 * n + 2 * a + 2 * n + 4 * d + 2 * 2 * max_width,
        "macs": gate_macs + a * n,
        "weight_bytes": sum(bytes_.values()) + 4 * d * a * n + 8 * a + 2 * scheme.TANH_ENTRIES + 2 * a
                        + 4 * (n + 5 * a) + (8 * n if ranges is not None else 0),
        "tables_crc32": f"0x{tables_crc32(qp, task, ranges):08x}u",
        "layers": layers, "grid": grid, "qactions": qactions,
        "coefficients": [[_int_rows(row, 8) for row in sub] for sub in qp.coefficients],
        "bias": _int64_rows(qp.bias), "pre_frac": qp.pre_frac, "pre_shift": qp.pre_frac - scheme.TANH_IN_FRAC,
        "pre_unit": 2.0 ** -qp.pre_frac, "q20_unit": 2.0 ** -scheme.TANH_IN_FRAC,
        "tanh": _int_rows(qp.tanh), "tanh_entries": scheme.TANH_ENTRIES,
        "logit_scale": f"{qp.logit_scale:.17g}", "logit_scale_f": np.float32(qp.logit_scale),
        "table": _coefficient_table(qp),
        "gate_bytes": bytes_, "gate_bytes_total": sum(bytes_.values()),
        "calibration": [comment_text(f"{k}: {_plain(v)}", limit=200) for k, v in cal.items()],
        "runtime_header": RUNTIME_HEADER,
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
