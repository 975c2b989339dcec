"""The C target: exact float literals and Jinja rendering of templates/ (names: targets.c.names).

    PiecewiseLinearPolicy --render--> {NAME.h: templates/policy.h.j2, hc_runtime.h: c_runtime/}

NAME.h is data plus thin glue; the arithmetic is in the hand-written c_runtime/hc_runtime.h,
copied verbatim. Three rules make the generated file trustworthy:

* Every float goes through ``c_float_literal``: a C99 hexadecimal literal that is the float32
  bit for bit (subnormals, -0.0 and FLT_MAX included). Decimal with a few digits is not exact
  (``"{:.6f}"`` writes 1.2e-7 as 0).
* Text from a checkpoint (feature, action, task names) is data: in comments and strings it is
  reduced to printable ASCII with comment terminators, trigraphs and backslashes neutralised
  (``comment_text``, ``c_string``), and it never reaches a template as template source.
* NAME, the prefix of every emitted symbol, is checked against a strict pattern, and every
  file name made from it comes from one place (hcexport.targets.c.names.CNames).
"""

from __future__ import annotations

import textwrap
import zlib
from pathlib import Path

import numpy as np

from hcexport import __version__, resources
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy, TaskContract
from hcexport.sensors import MAX_TEXT, FeatureRanges, SensorContract
from hcexport.targets.c.names import FMA_RUNTIME_HEADER, RUNTIME_HEADERS, CNames, c_identifiers, c_string, comment_text

# -- exact literals ------------------------------------------------------------------------

def c_float_literal(x: float | np.floating) -> str:
    """The exact C literal of float32(x): ``0x1.921fb6p+1f``, ``0.0f`` or ``-0.0f``.

    A hexadecimal literal states the binary significand and exponent, so the compiler has
    nothing to round: the value is the float32 bit for bit, whatever the compiler's decimal
    conversion. A float32 subnormal (down to 0x1p-149f) is written normalised; C99 allows
    that, and the value is exactly representable, so it is exact too.
    """
    with np.errstate(over="ignore"):
        f = np.float32(x)
    if not np.isfinite(f):
        raise BadInput(f"refusing to compile a non-finite weight ({float(f)!r})")
    if f == 0:
        return "-0.0f" if np.signbit(f) else "0.0f"
    # float -> double is exact; Python writes the double as sign, 0x1.<13 hex digits>p<exp>.
    text = float(f).hex()
    mantissa, exponent = text.split("p")
    mantissa = mantissa.rstrip("0").rstrip(".")
    return f"{mantissa}p{exponent}f"


def c_decimal_literal(x: float | np.floating) -> str:
    """float32(x) as a decimal C literal of 9 significant digits (``0.100000001f``): enough for
    the value to come back bit for bit from any correctly rounding compiler. For C++11/14, which
    have no hexadecimal float literals; ``c_float_literal`` is the exact form everywhere else."""
    with np.errstate(over="ignore"):
        f = np.float32(x)
    if not np.isfinite(f):
        raise BadInput(f"refusing to compile a non-finite weight ({float(f)!r})")
    text = f"{float(f):.9g}"
    if not any(c in text for c in ".e"):
        text += ".0"
    return text + "f"


NONFINITE_LITERALS = {"nan": '__builtin_nanf("")', "inf": "__builtin_inff()", "-inf": "-__builtin_inff()"}
"""GCC's and clang's constant NaN and infinities: the values of <math.h>'s NAN and INFINITY
(a quiet NaN, 0x7fc00000), without <math.h>, so that test vectors build freestanding too."""


def c_value_literal(x: float | np.floating, decimal: bool = False) -> str:
    """``c_float_literal`` (or ``c_decimal_literal``), or a NONFINITE_LITERALS builtin for a
    non-finite value: for test vectors (gcc or clang), never for weights."""
    f = np.float32(x)
    if np.isnan(f):
        return NONFINITE_LITERALS["nan"]
    if np.isinf(f):
        return NONFINITE_LITERALS["-inf" if f < 0 else "inf"]
    return c_decimal_literal(f) if decimal else c_float_literal(f)


# -- rendering -----------------------------------------------------------------------------

def templates_dir() -> Path:
    return resources.templates_dir()


def c_runtime_dir() -> Path:
    return resources.c_runtime_dir()


def _environment():
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates_dir())),
        undefined=jinja2.StrictUndefined,
        autoescape=False,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["cf"] = c_float_literal
    env.filters["comment"] = comment_text
    env.filters["cstring"] = c_string
    return env


def render_template(template: str, **context) -> str:
    """Render one file of templates/ (StrictUndefined: a missing variable is an error)."""
    return _environment().get_template(template).render(**context)


def safe_action(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """The action written on any error (PiecewiseLinearPolicy.safe_action)."""
    return policy.safe_action


def _coefficient_table(policy: PiecewiseLinearPolicy, per_block: int = 6) -> list[str]:
    """Comment lines: one row per (sub-policy, action), features as columns, %.6g values.

    Columns are labelled by feature index, [i], and rows by sub-policy and action index, so no
    name is ever cut short here: the names are listed in full (as comment text) in the header's
    observation and action contracts. Wide observations are split into blocks of ``per_block``
    columns, each with its header.
    """
    headers = [f"[{i}]" for i in range(policy.obs_dim)]
    act_labels = [f"[{a}]" for a in range(policy.act_dim)]
    label_w = max(len("k  action"), *(len(f"{policy.num_subpolicies - 1}  {a}") for a in act_labels))
    lines: list[str] = []
    for start in range(0, policy.obs_dim, per_block):
        cols = range(start, min(start + per_block, policy.obs_dim))
        widths = {i: max(13, len(headers[i])) for i in cols}
        head = "k  action".ljust(label_w) + " | " + f"{'bias':>13}" + " | "
        head += " ".join(f"{headers[i]:>{widths[i]}}" for i in cols)
        lines += [head.rstrip(), "-" * len(head.rstrip())]
        for k in range(policy.num_subpolicies):
            for a in range(policy.act_dim):
                row = f"{k}  {act_labels[a]}".ljust(label_w) + " | " + f"{float(policy.bias[a]):>13.6g}" + " | "
                row += " ".join(f"{float(policy.coefficients[k, a, i]):>{widths[i]}.6g}" for i in cols)
                lines.append(row.rstrip())
        lines.append("")
    return lines[:-1]


TANH = ("builtin", "libm")
"""--tanh: hc_runtime.h's own float32 tanh (the default: no errno, no libm, the same bits
everywhere), or the C library's tanhf."""


PANEL = 16
"""Outputs per panel of the gate weights' layout: HC_PANEL in c_runtime/hc_runtime.h."""


def panel_layout(weight: np.ndarray) -> np.ndarray:
    """A dense layer's weight W [out][in] as hc_dense reads it (c_runtime/hc_runtime.h): the
    outputs in panels of PANEL, each panel [in][PANEL] (W^T's columns j0..j0+PANEL), one after
    the other, then the out % PANEL remaining outputs as [in][out % PANEL]. 1-D, float32, the
    same values as W; for out <= PANEL it is plain W^T, [in][out]."""
    wt = np.asarray(weight, dtype=np.float32).T  # [in][out]
    out = wt.shape[1]
    full = out - out % PANEL
    parts = [wt[:, j:j + PANEL] for j in range(0, full, PANEL)] + ([wt[:, full:]] if full < out else [])
    return np.concatenate([np.ascontiguousarray(p).ravel() for p in parts])


def _panels(weight: np.ndarray) -> list[dict]:
    """The panel layout as the template writes it: per panel, its outputs and one row per input."""
    out, in_dim = weight.shape
    flat, panels, start = panel_layout(weight).tolist(), [], 0
    for j in range(0, out, PANEL):
        width = min(PANEL, out - j)
        rows = [flat[start + i * width:start + (i + 1) * width] for i in range(in_dim)]
        panels.append({"first": j, "last": j + width - 1, "rows": rows})
        start += in_dim * width
    return panels


def tables_crc32(policy: PiecewiseLinearPolicy) -> int:
    """CRC-32 (zlib's) of every constant float table of NAME.h, in the order and layout
    NAME_tables_crc32() reads them: coefficients [k][a][i], bias, low, high, safe action, then
    each gate layer's weight in the panel layout (``panel_layout``) and bias, then (when there are ranges) the
    features' min and max; float32, little-endian."""
    arrays = [policy.coefficients, policy.bias, policy.action_low, policy.action_high, safe_action(policy)]
    if policy.tree is not None:  # a tree gate's one table: its thresholds, by split (tree_context)
        arrays.append(tree_thresholds(policy))
    for layer in (policy.gate if policy.tree is None else ()):
        arrays += [panel_layout(layer.weight), layer.bias]
    if policy.ranges is not None:
        arrays += [policy.ranges.min, policy.ranges.max]
    crc = 0
    for a in arrays:
        crc = zlib.crc32(np.ascontiguousarray(a, dtype="<f4").tobytes(), crc)
    return crc


def tree_thresholds(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """float32 [splits]: a tree gate's thresholds, internal nodes in node order (preorder), the
    table NAME_tree_threshold the generated comparisons read."""
    assert policy.tree is not None
    return policy.tree.threshold[~policy.tree.is_leaf]


def tree_context(policy: PiecewiseLinearPolicy, idents: list[str]) -> dict:
    """A tree gate as the template's recursive macro writes it: nested {"leaf": k} and
    {"feature", "ident", "split" (index into NAME_tree_threshold), "shown", "name", "left",
    "right"} nodes, and the rules as comment lines."""
    tree = policy.tree
    assert tree is not None
    split_of = {int(j): i for i, j in enumerate(np.nonzero(~tree.is_leaf)[0])}

    def node(j: int) -> dict:
        if tree.left[j] < 0:
            return {"leaf": int(tree.leaf[j])}
        f = int(tree.feature[j])
        return {"leaf": None, "feature": f, "ident": idents[f], "split": split_of[j],
                "shown": f"{float(tree.threshold[j]):.6g}", "name": comment_text(policy.feature_names[f], limit=40),
                "left": node(int(tree.left[j])), "right": node(int(tree.right[j]))}

    units = [f.unit for f in policy.sensors.features] if policy.sensors is not None else None
    rules = [comment_text(line, limit=MAX_TEXT) for line in tree.rules(policy.feature_names, units)]
    return {"root": node(0), "depth": tree.depth, "leaves": tree.leaves, "splits": tree.splits,
            "thresholds": tree_thresholds(policy).tolist() or [0.0], "table_size": max(1, tree.splits), "rules": rules}


def contract_context(names: CNames, task: TaskContract, safe: np.ndarray, sensors: SensorContract | None,
                     ranges: FeatureRanges | None, range_guard: bool, sha256: str) -> dict:
    """What templates/_contract.j2 reads, for the float header and the int8 header alike: the
    features (index, name, identifier, unit, source, meaning, training range) and actions (index,
    name, identifier, bounds, safe action, unit, what it drives), the contract and the ranges."""
    features = []
    for i, (n, ident) in enumerate(zip(task.feature_names, _feature_identifiers(task.feature_names))):
        f = {"index": i, "name": n, "ident": ident, "unit": "unknown", "source": ["unknown"], "meaning": ["unknown"],
             "range": None}
        if sensors is not None:
            info = sensors.features[i]
            f.update(unit=_comment_lines(info.unit)[0], source=_comment_lines(info.source),
                     meaning=_comment_lines(info.meaning))
        if ranges is not None:
            f["range"] = {"min": ranges.min[i], "max": ranges.max[i], "p0_1": ranges.p0_1[i], "p99_9": ranges.p99_9[i]}
        features.append(f)
    low, high = task.action_low, task.action_high
    actions = []
    for i, (n, ident) in enumerate(zip(task.action_names, c_identifiers(task.action_names))):
        a = {"index": i, "name": n, "ident": ident, "low": low[i], "high": high[i], "safe": safe[i],
             "unit": "unknown", "drives": ["unknown"]}
        if sensors is not None:
            a.update(unit=_comment_lines(sensors.actions[i].unit)[0], drives=_comment_lines(sensors.actions[i].drives))
        actions.append(a)
    return {
        "name": names.prefix, "NAME": names.macro, "version": __version__, "sha256": sha256,
        "env": task.env, "observation_keys": task.observation_keys,
        "features": features, "actions": actions, "hex": c_float_literal, "dec": c_decimal_literal,
        "sensors": sensors, "ranges": ranges, "range_guard": range_guard,
        "derived_from": None if sensors is None else _comment_lines(sensors.derived_from, 200)[0],
        "range_source": None if ranges is None else _comment_lines(ranges.source)[0],
        "control_period": None if sensors is None else repr(float(sensors.control_period_s)),
        "control_period_literal": None if sensors is None else repr(float(sensors.control_period_s)) + "f",
        "physics_timestep": None if sensors is None else repr(float(sensors.physics_timestep_s)),
    }


def _context(policy: PiecewiseLinearPolicy, names: CNames, tanh: str, fma: bool = False) -> dict:
    layers = []
    for index, layer in enumerate(policy.gate if policy.tree is None else ()):
        last = index == len(policy.gate) - 1
        layers.append({
            "index": index, "in_dim": layer.in_dim, "out_dim": layer.out_dim, "relu": not last,
            "panels": _panels(layer.weight),  # the layout hc_dense reads (panel_layout)
            "bias": layer.bias.tolist(),
            "src": "obs" if index == 0 else f"scratch[{(index - 1) % 2}]",
            "dst": f"scratch[{index % 2}]",
        })
    max_width = max(layer.out_dim for layer in policy.gate) if policy.tree is None else policy.num_subpolicies
    assert policy.scratch_bytes == 2 * 4 * max_width
    contract = contract_context(names, policy.task, safe_action(policy), policy.sensors, policy.ranges,
                                policy.range_guard, policy.source_sha256)
    return {
        **contract,
        "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "num_subpolicies": policy.num_subpolicies,
        "gate_widths": [policy.obs_dim] + [layer.out_dim for layer in policy.gate],
        "macs": policy.macs_per_step, "weight_bytes": policy.weight_bytes,
        "scratch_bytes": policy.scratch_bytes, "max_width": max_width,
        "layers": layers, "logits_buffer": f"scratch[{(len(layers) - 1) % 2}]" if layers else "scratch[0]",
        "tree": None if policy.tree is None else tree_context(policy, [str(f["ident"]) for f in contract["features"]]),
        "table": _coefficient_table(policy),
        "coefficients": policy.coefficients.tolist(), "bias": policy.bias.tolist(),
        "runtime_headers": RUNTIME_HEADERS + ((FMA_RUNTIME_HEADER,) if fma else ()),
        "tables_crc32": f"0x{tables_crc32(policy):08x}u", "tanh": tanh, "fma": fma,
    }


def _comment_lines(text: str, width: int = 84) -> list[str]:
    """Contract text (hcexport.sensors: printable ASCII, at most 400 characters) wrapped into
    comment lines, each made comment-safe and none cut short."""
    return [comment_text(line, limit=MAX_TEXT) for line in textwrap.wrap(text, width)] or [""]


def _feature_identifiers(names: tuple[str, ...]) -> list[str]:
    """c_identifiers, with any X that would clash with another feature's X_MIN or X_MAX (the
    range macros) given its index too."""
    idents = c_identifiers(names)
    taken = {f"{x}_{bound}" for x in idents for bound in ("MIN", "MAX")}
    return [f"{x}_{i}" if x in taken else x for i, x in enumerate(idents)]


def check_tanh(tanh: str) -> str:
    if tanh not in TANH:
        raise BadInput(f"--tanh is {tanh!r}; expected one of {', '.join(TANH)}")
    return tanh


def render(policy: PiecewiseLinearPolicy, name: str = "hc_policy", tanh: str = "builtin",
           fma: bool = False) -> dict[str, str]:
    """Every file of the C target, name -> text: NAME.h and the runtime header(s). ``fma``
    (compile --fma): every multiply-add one explicit fused multiply-add (hc_runtime_fma.h's
    kernels, shipped beside hc_runtime.h); a tree gate has no multiply-add in its gate, but its
    dot product and action map are fused all the same."""
    names = CNames(name)
    check_tanh(tanh)
    if min(policy.obs_dim, policy.act_dim, policy.num_subpolicies) < 1:
        raise BadInput("cannot compile a policy with an empty dimension "
                       f"(obs_dim={policy.obs_dim}, act_dim={policy.act_dim}, d_G={policy.num_subpolicies})")
    if fma is not True and fma is not False:
        raise BadInput(f"fma is {fma!r}; expected True or False")
    context = _context(policy, names, tanh, fma)
    files = {names.header: render_template("policy.h.j2", **context)}
    for header in context["runtime_headers"]:
        files[header] = (c_runtime_dir() / header).read_text(encoding="ascii")
    return files


def render_batch_shim(name: str) -> str:
    """The C file hcexport.targets.c.build compiles into a shared library (not part of the artifact)."""
    names = CNames(name)
    return render_template("batch_shim.c.j2", name=names.prefix, NAME=names.macro)


def write_c(policy: PiecewiseLinearPolicy, out_dir: Path, name: str = "hc_policy", tanh: str = "builtin",
            fma: bool = False) -> list[Path]:
    """Write the C target into an existing folder (the caller's staging folder)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise BadInput(f"output folder {out_dir} does not exist")
    written = []
    for file_name, text in render(policy, name, tanh, fma).items():
        path = out_dir / file_name
        path.write_text(text, encoding="ascii", newline="\n")
        written.append(path)
    return written
