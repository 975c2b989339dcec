"""The C target: exact float literals, safe text and identifiers, Jinja rendering of templates/.

    PiecewiseLinearPolicy --render--> {NAME.h: templates/policy.h.j2, hc_runtime.h: c_runtime/}

NAME.h is data plus thin glue; the arithmetic is in the hand-written c_runtime/hc_runtime.h,
copied verbatim. Three rules make the generated file trustworthy:

* Every float goes through ``c_float_literal``: a C99 hexadecimal literal that is the float32
  bit for bit (subnormals, -0.0 and FLT_MAX included). Decimal with a few digits is not exact
  (``"{:.6f}"`` writes 1.2e-7 as 0).
* Text from a checkpoint (feature, action, task names) is data: in comments and strings it is
  reduced to printable ASCII with comment terminators, trigraphs and backslashes neutralised
  (``comment_text``, ``c_string``), and it never reaches a template as template source.
* NAME, the prefix of every emitted symbol, is checked against a strict pattern (``check_name``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hcexport import __version__, resources
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy

TEXT_LIMIT = 64
"""Longest name text written into a comment or string (longer text is cut, with a marker)."""

# C99 and C11 keywords (C23's bool/true/false/nullptr etc. are reserved too, to be safe).
C_KEYWORDS = frozenset([
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else",
    "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long", "register",
    "restrict", "return", "short", "signed", "sizeof", "static", "struct", "switch", "typedef",
    "union", "unsigned", "void", "volatile", "while", "_Alignas", "_Alignof", "_Atomic",
    "_Bool", "_Complex", "_Generic", "_Imaginary", "_Noreturn", "_Static_assert",
    "_Thread_local", "alignas", "alignof", "bool", "constexpr", "false", "nullptr",
    "static_assert", "thread_local", "true", "typeof", "typeof_unqual", "_BitInt", "_Decimal32",
    "_Decimal64", "_Decimal128",
])

# A NAME.h beside these would shadow them for a build with -I on the output folder.
_STD_HEADERS = frozenset([
    "assert", "complex", "ctype", "errno", "fenv", "float", "inttypes", "iso646", "limits",
    "locale", "math", "setjmp", "signal", "stdalign", "stdarg", "stdatomic", "stdbool",
    "stddef", "stdint", "stdio", "stdlib", "stdnoreturn", "string", "tgmath", "threads", "time",
    "uchar", "wchar", "wctype",
])

_NAME_RE = re.compile(r"[a-z_][a-z0-9_]{0,30}")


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


# -- names ---------------------------------------------------------------------------------

def check_name(name: str) -> str:
    """NAME prefixes every C symbol and names the header file: a short lower-case identifier.

    Rejected beyond the pattern ^[a-z_][a-z0-9_]{0,30}$: C keywords, a leading underscore
    (NAME is also upper-cased for macros, and _X... and __... are reserved to the
    implementation in C), the runtime header's own name, and the names of standard headers
    (a NAME.h beside them would shadow them).
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise BadInput(f"C name {_short_repr(name)} is not valid: expected 1-31 characters of "
                       "a-z, 0-9 and _, not starting with a digit (for example hc_policy)")
    if name in C_KEYWORDS:
        raise BadInput(f"C name {name!r} is a C keyword; choose another (for example hc_policy)")
    if name.startswith("_"):
        raise BadInput(f"C name {name!r} starts with an underscore; such names (and their "
                       "upper-case macros) are reserved in C; choose another (for example hc_policy)")
    if name in runtime_header_names() or f"{name}.h" in runtime_header_names():
        raise BadInput(f"C name {name!r} is the name of the runtime header; choose another")
    if name in _STD_HEADERS:
        raise BadInput(f"C name {name!r} would shadow the standard header <{name}.h>; choose another")
    return name


def _short_repr(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _printable(text: str, limit: int = TEXT_LIMIT) -> str:
    """Printable ASCII only: other characters (and the backslash) become <U+XXXX>.

    Stops before ``limit`` output characters and appends how much was cut, so a 10 kB name
    costs a line, not a page.
    """
    out: list[str] = []
    used = 0
    for i, ch in enumerate(text):
        piece = ch if " " <= ch <= "~" and ch != "\\" else f"<U+{ord(ch):04X}>"
        if used + len(piece) > limit:
            out.append(f"...[{len(text) - i} more chars]")
            break
        out.append(piece)
        used += len(piece)
    return "".join(out)


def _replace_until_stable(text: str, pairs: tuple[tuple[str, str], ...]) -> str:
    changed = True
    while changed:
        changed = False
        for old, new in pairs:
            if old in text:
                text = text.replace(old, new)
                changed = True
    return text


def comment_text(text: str, limit: int = TEXT_LIMIT) -> str:
    """Text safe inside a /* */ comment: printable ASCII, no */ or /*, no ?? (trigraphs)."""
    return _replace_until_stable(_printable(text, limit), (("*/", "* /"), ("/*", "/ *"), ("??", "? ?")))


def c_string(text: str, limit: int = TEXT_LIMIT) -> str:
    """The contents of a C string literal (without the quotes): ``comment_text`` with '"'
    escaped. No other backslash survives ``_printable`` and no "??" survives, so the literal
    holds no escape but \\" and no trigraph; the name reads the same in strings and comments."""
    return comment_text(text, limit).replace('"', '\\"')


def c_identifiers(names: tuple[str, ...] | list[str], limit: int = 24) -> list[str]:
    """Upper-case identifier fragments for names, unique after cleaning.

    Runs of anything but A-Z and 0-9 become one '_'. Names that collide after cleaning get
    their index appended ("_3"); a name carrying its own unique index cannot collide again.
    """
    base = []
    for name in names:
        cleaned = re.sub(r"[^A-Z0-9]+", "_", name.upper()[:256]).strip("_")[:limit].strip("_")
        base.append(cleaned or "X")
    result = list(base)
    suffixed = [False] * len(base)
    while True:
        seen: dict[str, list[int]] = {}
        for i, ident in enumerate(result):
            seen.setdefault(ident, []).append(i)
        clashes = [i for group in seen.values() if len(group) > 1 for i in group if not suffixed[i]]
        if not clashes:
            return result
        for i in clashes:
            result[i] = f"{base[i]}_{i}"
            suffixed[i] = True


# -- rendering -----------------------------------------------------------------------------

def templates_dir() -> Path:
    return resources.templates_dir()


def c_runtime_dir() -> Path:
    return resources.c_runtime_dir()


def runtime_header_names() -> tuple[str, ...]:
    """The hand-written headers copied next to every NAME.h."""
    return ("hc_runtime.h",)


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
    """The action written on any error: mid-range (low + high) / 2, computed in float64
    (exact for float32 inputs) and rounded once to float32. 0 for dm_control's [-1, 1]."""
    mid = (policy.action_low.astype(np.float64) + policy.action_high.astype(np.float64)) / 2.0
    return mid.astype(np.float32)


def _coefficient_table(policy: PiecewiseLinearPolicy, per_block: int = 6) -> list[str]:
    """Comment lines: one row per (sub-policy, action), features as columns, %.6g values.

    Wide observations are split into blocks of ``per_block`` columns, each with its header.
    """
    headers = [comment_text(f, 16) for f in policy.feature_names]
    act_labels = [comment_text(a, 16) for a in policy.action_names]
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


def _context(policy: PiecewiseLinearPolicy, name: str) -> dict:
    layers = []
    for index, layer in enumerate(policy.gate):
        last = index == len(policy.gate) - 1
        layers.append({
            "index": index, "in_dim": layer.in_dim, "out_dim": layer.out_dim, "relu": not last,
            "wt": layer.weight.T.tolist(),  # [in][out]: the axpy order of hc_dense
            "bias": layer.bias.tolist(),
            "src": "obs" if index == 0 else f"scratch[{(index - 1) % 2}]",
            "dst": f"scratch[{index % 2}]",
        })
    max_width = max(layer.out_dim for layer in policy.gate)
    assert policy.scratch_bytes == 2 * 4 * max_width
    features = [{"index": i, "name": n, "ident": ident}
                for i, (n, ident) in enumerate(zip(policy.feature_names, c_identifiers(policy.feature_names)))]
    low, high, safe = policy.action_low, policy.action_high, safe_action(policy)
    actions = [{"index": i, "name": n, "ident": ident, "low": low[i], "high": high[i], "safe": safe[i]}
               for i, (n, ident) in enumerate(zip(policy.action_names, c_identifiers(policy.action_names)))]
    return {
        "name": name, "NAME": name.upper(), "version": __version__, "sha256": policy.source_sha256,
        "env": policy.env, "observation_keys": policy.observation_keys,
        "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "num_subpolicies": policy.num_subpolicies,
        "gate_widths": [policy.obs_dim] + [layer.out_dim for layer in policy.gate],
        "macs": policy.macs_per_step, "weight_bytes": policy.weight_bytes,
        "scratch_bytes": policy.scratch_bytes, "max_width": max_width,
        "layers": layers, "logits_buffer": f"scratch[{(len(layers) - 1) % 2}]",
        "features": features, "actions": actions, "table": _coefficient_table(policy),
        "coefficients": policy.coefficients.tolist(), "bias": policy.bias.tolist(),
        "runtime_headers": runtime_header_names(),
    }


def render(policy: PiecewiseLinearPolicy, name: str = "hc_policy") -> dict[str, str]:
    """Every file of the C target, name -> text: NAME.h and the runtime header(s)."""
    check_name(name)
    if min(policy.obs_dim, policy.act_dim, policy.num_subpolicies) < 1:
        raise BadInput("cannot compile a policy with an empty dimension "
                       f"(obs_dim={policy.obs_dim}, act_dim={policy.act_dim}, d_G={policy.num_subpolicies})")
    files = {f"{name}.h": render_template("policy.h.j2", **_context(policy, name))}
    for header in runtime_header_names():
        files[header] = (c_runtime_dir() / header).read_text(encoding="ascii")
    return files


def render_batch_shim(name: str) -> str:
    """The C file cbuild compiles into a shared library (not part of the artifact)."""
    check_name(name)
    return render_template("batch_shim.c.j2", name=name, NAME=name.upper())


def write_c(policy: PiecewiseLinearPolicy, out_dir: Path, name: str = "hc_policy") -> list[Path]:
    """Write the C target into an existing folder (the caller's staging folder)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise BadInput(f"output folder {out_dir} does not exist")
    written = []
    for file_name, text in render(policy, name).items():
        path = out_dir / file_name
        path.write_text(text, encoding="ascii", newline="\n")
        written.append(path)
    return written
