"""The C generator without running its output much: exact literals, names, hostile text, golden.

Policies here are built from numpy directly (seeded), so values can be planted; the golden file
comes from a seeded random checkpoint (tests/factories.py). Compiled behaviour is in
test_c_build.py; the helpers at the top are shared with it.
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import os
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hcexport import __version__
from hcexport.errors import BadInput
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy, TaskContract
from hcexport.targets.c import generate as cgen
from hcexport.targets.c import names as cnames

from conftest import WARNINGS
from factories import with_task

GOLDEN = Path(__file__).parent / "golden" / "hc_policy_small.h"
# Both compilers are required (scripts/setup.sh --dev installs clang): a missing one fails here.
COMPILERS = ["gcc", "clang"]
for _cc in COMPILERS:
    assert shutil.which(_cc), f"{_cc} is missing: run scripts/setup.sh --dev"
F32_MAX = float(np.finfo(np.float32).max)
PLANTED = [1e-45, -1e-45, 1e-40, -0.0, 0.0, F32_MAX, -F32_MAX, 1.2e-7, float(np.finfo(np.float32).tiny),
           1.0, -1.0, np.pi, 1 / 3, 65504.0, 2.0 ** -126 * 1.5, 2.0 ** -149 * 3]
LITERAL_RE = re.compile(r"-?0x[0-9a-f]+(?:\.[0-9a-f]+)?p[+-]\d+f|-?0\.0f")


# -- shared helpers --------------------------------------------------------------------------

def make_policy(obs_dim: int = 5, act_dim: int = 1, num_subpolicies: int = 8, hidden: tuple[int, ...] = (16,),
                seed: int = 0, **overrides) -> PiecewiseLinearPolicy:
    """A random policy of any shape, seeded; ``overrides`` replace fields (names, bounds...)."""
    rng = np.random.default_rng(seed)
    sizes = [obs_dim, *hidden, num_subpolicies]
    gate = [DenseLayer(rng.standard_normal((o, i)) / np.sqrt(i), rng.standard_normal(o) * 0.3)
            for i, o in itertools.pairwise(sizes)]
    fields = {
        "env": "cartpole_swingup", "observation_keys": ("observations",),
        "feature_names": tuple(f"observations[{i}]" for i in range(obs_dim)),
        "action_names": tuple(f"action[{i}]" for i in range(act_dim)),
        "action_low": -np.ones(act_dim), "action_high": np.ones(act_dim), "gate": gate,
        "coefficients": rng.standard_normal((num_subpolicies, act_dim, obs_dim)) * 0.5,
        "bias": rng.standard_normal(act_dim) * 0.3, "source_sha256": f"{seed:02x}" * 32}
    fields.update(overrides)
    task_keys = ("env", "observation_keys", "feature_names", "action_names", "action_low", "action_high")
    task = TaskContract(**{k: fields.pop(k) for k in task_keys})
    return PiecewiseLinearPolicy(task=task, **fields)


def f32_bits(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).view(np.uint32)


def literal_value(text: str) -> float:
    """The value a C compiler gives a literal this generator writes (hex or +-0.0)."""
    text = text[:-1]  # the f suffix
    return float.fromhex(text) if "0x" in text else float(text)


CXX11_GUARD = "#if defined(__cplusplus) && __cplusplus < 201703L"
DECIMAL_RE = re.compile(r"-?\d+\.\d*(?:e[+-]\d+)?f")


def array_literals(header: str, symbol: str, block: str = "hex") -> list[str]:
    """Every float literal in the initializer of ``symbol`` (comments removed), from the tables
    C and C++17 read ("hex") or from those C++11/14 read ("dec")."""
    start = header.index(CXX11_GUARD)
    middle = header.index("\n#else\n", start)
    part = header[start:middle] if block == "dec" else header[middle:]
    m = re.search(rf"^HC_POLICY_RODATA_ATTR const float {re.escape(symbol)}\[[^\n]*\] = \{{\n(.*?)^\}};", part,
                  re.DOTALL | re.MULTILINE)
    assert m, f"no definition of {symbol} in the header"
    body = re.sub(r"/\*.*?\*/", "", m.group(1), flags=re.DOTALL)
    return (DECIMAL_RE if block == "dec" else LITERAL_RE).findall(body)


def policy_arrays(policy: PiecewiseLinearPolicy, name: str = "hc_policy") -> dict[str, np.ndarray]:
    """symbol -> the float32 values it must hold, in C memory order."""
    out = {f"{name}_coefficients": policy.coefficients, f"{name}_bias": policy.bias,
           f"{name}_action_low": policy.action_low, f"{name}_action_high": policy.action_high,
           f"{name}_safe_action": cgen.safe_action(policy)}
    for i, layer in enumerate(policy.gate):
        out[f"{name}_gate_weight_t{i}"] = cgen.panel_layout(layer.weight)  # hc_dense's panel layout
        out[f"{name}_gate_bias{i}"] = layer.bias
    return {k: np.ascontiguousarray(v, dtype=np.float32).ravel() for k, v in out.items()}


def planted_policy() -> PiecewiseLinearPolicy:
    """A policy whose arrays hold the awkward values (subnormals, -0.0, FLT_MAX, 1.2e-7)."""
    p = make_policy(obs_dim=6, act_dim=3, num_subpolicies=4, hidden=(8,), seed=3)
    coef = p.coefficients.copy().ravel()
    coef[:len(PLANTED)] = PLANTED
    w0 = p.gate[0].weight.copy()
    w0.ravel()[:len(PLANTED)] = PLANTED[::-1]
    gate = (DenseLayer(w0, p.gate[0].bias), p.gate[1])
    p = with_task(p, action_low=np.array([-F32_MAX / 4, -2.0, -1e-40]),
                  action_high=np.array([F32_MAX / 4, 0.5, 1e-40]))
    return dataclasses.replace(p, coefficients=coef.reshape(p.coefficients.shape), gate=gate,
                               bias=np.array([1e-45, -0.0, 1.2e-7]))


def compile_c(compiler: str, source: Path, out: Path, flags: list[str], cwd: Path | None = None) -> None:
    """Compile (with -c in flags) or compile and link with -lm, the only library allowed."""
    libs = [] if "-c" in flags else ["-lm"]
    proc = subprocess.run([compiler, *flags, str(source), "-o", str(out), *libs], capture_output=True, text=True,
                          cwd=cwd, timeout=120, check=False)
    assert proc.returncode == 0, f"{compiler} {' '.join(flags)} failed:\n{proc.stderr[:3000]}"


def run_exe(exe: Path) -> str:
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, f"{exe.name} exited {proc.returncode}:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
    return proc.stdout


# -- exact literals ----------------------------------------------------------------------------

@pytest.mark.parametrize("x", PLANTED)
def test_literal_round_trips_bit_for_bit(x):
    lit = cgen.c_float_literal(x)
    assert lit.endswith("f") and LITERAL_RE.fullmatch(lit), lit
    back = literal_value(lit)
    assert np.float32(back) == back, f"{lit} is not a float32 value"
    assert f32_bits(back) == f32_bits(x), f"{x!r} -> {lit} -> {back!r}"


def test_literal_forms():
    assert cgen.c_float_literal(0.0) == "0.0f"
    assert cgen.c_float_literal(-0.0) == "-0.0f"
    assert cgen.c_float_literal(np.float32(np.pi)) == "0x1.921fb6p+1f"
    assert cgen.c_float_literal(1.0) == "0x1p+0f"
    assert cgen.c_float_literal(1e-45) == "0x1p-149f"
    assert cgen.c_float_literal(F32_MAX) == "0x1.fffffep+127f"


def test_random_bit_patterns_round_trip():
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2 ** 32, 20000, dtype=np.uint64).astype(np.uint32)
    values = bits.view(np.float32)
    values = values[np.isfinite(values)]
    back = np.array([literal_value(cgen.c_float_literal(v)) for v in values], dtype=np.float64)
    assert np.all(back.astype(np.float32).astype(np.float64) == back)
    mismatch = np.flatnonzero(f32_bits(back) != values.view(np.uint32))
    assert mismatch.size == 0, f"{mismatch.size} values changed, first {values[mismatch[0]]!r}"


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf"), 1e39])
def test_non_finite_weight_refused(bad):
    with pytest.raises(BadInput, match="non-finite"):
        cgen.c_float_literal(bad)


def test_policy_with_a_nan_weight_is_not_rendered():
    p = make_policy()
    bias = p.bias.copy()
    bias[0] = np.nan
    object.__setattr__(p, "bias", bias)  # bypass the policy's own check: the generator must refuse too
    with pytest.raises(BadInput, match="non-finite"):
        cgen.render(p)


def test_header_literals_hold_the_policy_arrays_exactly():
    p = planted_policy()
    header = cgen.render(p)["hc_policy.h"]
    for symbol, expected in policy_arrays(p).items():
        lits = array_literals(header, symbol)
        got = np.array([literal_value(t) for t in lits], dtype=np.float64)
        assert got.size == expected.size, f"{symbol}: {got.size} literals, expected {expected.size}"
        assert np.all(got.astype(np.float32).astype(np.float64) == got), f"{symbol}: a literal is not a float32"
        diff = np.flatnonzero(f32_bits(got) != expected.view(np.uint32))
        assert diff.size == 0, f"{symbol}[{diff[0]}]: header {lits[diff[0]]}, policy {expected[diff[0]]!r}"
        # the C++11/14 tables: decimals that round (to nearest, as a compiler does) to the same bits
        dec = array_literals(header, symbol, "dec")
        back = np.array([np.float32(t[:-1]) for t in dec], dtype=np.float32)
        assert back.size == expected.size and np.array_equal(back.view(np.uint32), expected.view(np.uint32)), symbol


@pytest.mark.parametrize("compiler", COMPILERS)
def test_compiled_literals_have_the_exact_bits(tmp_path, compiler):
    """A C program compares each literal with its bit pattern at run time (with -O2 and -O0)."""
    values = np.array(PLANTED + [1.5e-39, -3.0e38, 7.0], dtype=np.float32)
    src = tmp_path / "lit.c"
    src.write_text(
        "#include <stdint.h>\n#include <stdio.h>\n"
        f"static const float v[] = {{{', '.join(cgen.c_float_literal(x) for x in values)}}};\n"
        f"static const uint32_t b[] = {{{', '.join(f'0x{int(u):08x}u' for u in values.view(np.uint32))}}};\n"
        "int main(void) { int bad = 0; unsigned i; for (i = 0; i < sizeof v / sizeof v[0]; ++i) {\n"
        "  union { float f; uint32_t u; } c; c.f = v[i];\n"
        "  if (c.u != b[i]) { printf(\"literal %u: 0x%08lx != 0x%08lx\\n\", i, (unsigned long)c.u,"
        " (unsigned long)b[i]); bad = 1; } }\n  return bad; }\n")
    for opt in ("-O0", "-O2"):
        compile_c(compiler, src, tmp_path / "lit", ["-std=c99", opt, *WARNINGS])
        run_exe(tmp_path / "lit")


# -- names -------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["hc_policy", "a", "cartpole_hc8", "x" * 31, "policy2", "int_", "hc"])
def test_good_names(name):
    assert cnames.check_name(name) == name


@pytest.mark.parametrize("name", ["Hc", "1abc", "int", "a-b", "x" * 32, "_ok", "__x", "", "a b", "hc_runtime",
                                  "math", "while", "_Bool", "bool", "n\u00e4me", "x\n", 3])
def test_bad_names(name):
    with pytest.raises(BadInput) as err:
        cnames.check_name(name)
    assert "\n" not in str(err.value)


def test_render_checks_the_name():
    with pytest.raises(BadInput):
        cgen.render(make_policy(), name="Bad-Name")


# -- hostile text ------------------------------------------------------------------------------

HOSTILE = [
    "x\n#include <stdio.h>",
    "end */ int evil;",
    "nested /* comment",
    "trigraph ??/",
    "trailing backslash \\",
    "line\\\nsplice",
    "bidi \u202e gnp.exe \u202c",
    "nul\x00byte",
    "emoji \U0001F916",
    "{{ 7*7 }} {% if true %}jinja{% endif %} {# c #}",
    "int",
    "\"quoted\" and '?' and ??=",
    "A" * 10000,
    "a b",
    "a-b",
    "a_b",
    "",
]
# Text that must never reach the header unchanged (Jinja delimiters may: they are inert text).
DANGEROUS = [h for h in HOSTILE if len(h) > 3 and h not in ("a b", "a-b", "a_b") and "{{" not in h]


def hostile_policy() -> PiecewiseLinearPolicy:
    base = make_policy(obs_dim=len(HOSTILE), act_dim=3, num_subpolicies=3, hidden=(8,), seed=5)
    return with_task(base, feature_names=tuple(HOSTILE), action_names=("*/ #error x", "\u202e\\", "int"),
                     env="cartpole */\n#error boom ??/", observation_keys=("obs */", "{{ x }}"))


def test_comment_and_string_sanitisers():
    for text in HOSTILE + ["*/*/", "/*/", "???/", "**//"]:
        c, s = cnames.comment_text(text), cnames.c_string(text)
        for out in (c, s):
            assert all(" " <= ch <= "~" for ch in out), repr(out)
            assert len(out) < 120
        assert "*/" not in c and "/*" not in c and "??" not in c and "\\" not in c
        assert re.fullmatch(r'(?:[^"\\]|\\")*', s), s  # the only escape is \", no bare quote
    assert cnames.comment_text("observations[0]") == "observations[0]"
    assert cnames.comment_text("a\u202eb") == "a<U+202E>b"
    assert cnames.comment_text("A" * 10000).endswith("more chars]")


def test_identifiers_are_unique_after_cleaning():
    names = ["a b", "a-b", "a_b", "A_B_1", "", "", "position[0]", "x" * 300, "int"]
    ids = cnames.c_identifiers(names)
    assert len(set(ids)) == len(ids), ids
    assert all(re.fullmatch(r"[A-Z0-9_]{1,40}", i) for i in ids), ids
    assert ids[6] == "POSITION_0" and ids[8] == "INT"


def test_hostile_names_stay_data():
    p = hostile_policy()
    header = cgen.render(p)["hc_policy.h"]
    assert all(ch == "\n" or " " <= ch <= "~" for ch in header), "non-printable text in the header"
    for text in DANGEROUS + ["*/ #error x", "cartpole */\n#error boom ??/", "obs */"]:
        assert text not in header, f"raw hostile text {text[:40]!r} in the header"
    assert "??" not in header and "\\\n" not in header
    assert "{{ 7*7 }}" in header and '"{{ 7*7 }}' in header  # names are data, not template code
    # every comment closes where the generator closed it: code lines never start inside a name
    assert len(re.findall(r"/\*", header)) == len(re.findall(r"\*/", header))
    assert re.findall(r"^#include.*$", header, re.MULTILINE) == [
        "#include <stdint.h>", "#include <stdint.h>", "#include <stddef.h>", '#include "hc_runtime.h"']


def test_header_includes_and_calls_nothing_else():
    """Freestanding with the built-in tanh: no <math.h>, and no name from it (the non-finite
    tests are bit tests); --tanh libm adds <math.h> for tanhf and nothing else."""
    header = cgen.render(make_policy())["hc_policy.h"]
    includes = re.findall(r"^\s*#\s*include\s*(.*)$", header, re.MULTILINE)
    # <stdint.h> for the declarations (uint32_t), then the implementation's own
    assert includes == ["<stdint.h>", "<stdint.h>", "<stddef.h>", '"hc_runtime.h"']
    runtime = cgen.render(make_policy())["hc_runtime.h"]
    assert re.findall(r"^\s*#\s*include\s*(.*)$", runtime, re.MULTILINE) == ["<stdint.h>", "<stddef.h>"]
    for text in (header, runtime):
        code = re.sub(r"/\*.*?\*/", "", text, flags=re.DOTALL)
        for word in ("malloc", "calloc", "free", "printf", "stdio", "isnan", "isfinite", "isinf", "fabs", "tanhf",
                     "INFINITY", "NAN", "HUGE_VAL", "memset", "memcpy", "while", "goto", "volatile"):
            assert not re.search(rf"\b{word}", code), f"{word!r} in the generated C"
    libm = cgen.render(make_policy(), tanh="libm")["hc_policy.h"]
    assert re.findall(r"^\s*#\s*include\s*(.*)$", libm, re.MULTILINE) == [
        "<stdint.h>", "<stdint.h>", "<stddef.h>", "<math.h>", '"hc_runtime.h"']
    assert "hc_action_map(tanhf(pre)" in libm and "#define HC_POLICY_TANH_BUILTIN 0" in libm
    assert "#define HC_POLICY_TANH_BUILTIN 1" in header and "-ffp-contract=off" not in header


def test_header_describes_itself():
    p = make_policy(obs_dim=3, act_dim=2, num_subpolicies=2, hidden=(4, 4))
    header = cgen.render(p)["hc_policy.h"]
    head = header.split("*/", 1)[0]
    for text in (f"hcexport {__version__}", p.source_sha256, "cartpole_swingup", "sub-policies d_G        2",
                 "gate widths             3 -> 4 -> 4 -> 2", f"multiply-adds per step  {p.macs_per_step}",
                 f"weight bytes            {p.weight_bytes}", f"scratch bytes per call  {p.scratch_bytes}",
                 "[0] observations[0]", "[2] observations[2]", "[1] action[1]: [-1, 1], safe 0",
                 "first maximal logit", "strict >", "select_last_index=0", "NaN or +-Inf"):
        assert text in head, f"{text!r} missing from the opening comment"
    rows = [line for line in head.splitlines() if re.match(r"^ \*   \d+  \[\d\] +\|", line)]
    assert len(rows) == p.num_subpolicies * p.act_dim
    assert "[0]" in next(line for line in head.splitlines() if "k  action" in line)
    first = rows[0].split("|")
    assert float(first[1]) == pytest.approx(float(p.bias[0]), rel=1e-5)
    assert [float(v) for v in first[2].split()] == pytest.approx(p.coefficients[0, 0].tolist(), rel=1e-5)
    for macro in ("HC_POLICY_OBS_DIM 3", "HC_POLICY_ACT_DIM 2", "HC_POLICY_NUM_SUBPOLICIES 2",
                  f"HC_POLICY_SCRATCH_BYTES {p.scratch_bytes}", "HC_POLICY_ERR_NONFINITE_INPUT (-1)",
                  "HC_POLICY_ERR_NONFINITE_LOGITS (-2)", "HC_POLICY_ERR_NULL (-3)", "HC_POLICY_ERR_BAD_SUBPOLICY (-4)",
                  f'HC_POLICY_SOURCE_SHA256 "{p.source_sha256}"', f'HC_POLICY_HCEXPORT_VERSION "{__version__}"'):
        assert f"#define {macro}" in header


def test_write_c_writes_every_file(tmp_path):
    paths = cgen.write_c(make_policy(), tmp_path, "ctl")
    assert sorted(p.name for p in paths) == ["ctl.h", "hc_runtime.h"]
    assert (tmp_path / "hc_runtime.h").read_text() == (cgen.c_runtime_dir() / "hc_runtime.h").read_text()
    with pytest.raises(BadInput):
        cgen.write_c(make_policy(), tmp_path / "missing", "ctl")


def test_wide_observations_split_the_table():
    p = make_policy(obs_dim=24, act_dim=6, num_subpolicies=2)
    head = cgen.render(p)["hc_policy.h"].split("*/", 1)[0]
    assert head.count("k  action") == 4
    lines = head.splitlines()[:-1]  # the last is the " " before the closing */
    assert max(len(line) for line in lines) < 140
    assert all(line == line.rstrip() for line in lines)


# -- golden file -------------------------------------------------------------------------------

def golden_policy(tmp_path: Path) -> PiecewiseLinearPolicy:
    import numpy as np

    from hcexport.formats import checkpoint
    from hcexport.formats.checkpoint import to_policy

    from factories import random_checkpoint

    path = random_checkpoint(tmp_path / "small.pt", obs_dim=3, act_dim=2, num_subpolicies=3, gate_hidden=(4,),
                             seed=7)
    ckpt = checkpoint.load(path)
    # Every weight replaced by a multiple of 1/64 drawn from numpy's integer stream: the same
    # on every machine. The orthogonal initialisation's QR (MKL's LAPACK) rounds otherwise on
    # an AMD EPYC than on the machine that first wrote this file, which is not what this
    # test is about.
    rng = np.random.default_rng(7)
    actor = {k: (rng.integers(-64, 65, np.shape(v)) / 64.0).astype(np.float32) for k, v in ckpt.actor.items()}
    checkpoint.save(path, actor, ckpt.arch, ckpt.task, ckpt.training, ckpt.evaluation)
    return to_policy(checkpoint.load(path))


def test_golden_header(tmp_path):
    text = cgen.render(golden_policy(tmp_path))["hc_policy.h"]
    if os.environ.get("HCEXPORT_REGEN_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(text, encoding="ascii")
    expected = GOLDEN.read_text(encoding="ascii")
    if text != expected:
        diff = "".join(difflib.unified_diff(expected.splitlines(True), text.splitlines(True),
                                            str(GOLDEN), "generated now", n=2))
        pytest.fail(f"generated header differs from {GOLDEN.name} (if intended, rerun with "
                    f"HCEXPORT_REGEN_GOLDEN=1):\n{diff[:6000]}")


def test_struct_and_numpy_agree_on_float_bits():
    """The bit comparisons above use numpy's view; struct gives the same bits."""
    for x in PLANTED:
        assert struct.unpack("<I", struct.pack("<f", x))[0] == int(f32_bits(x))


def test_the_coefficient_table_never_cuts_a_name():
    """Columns and rows are labelled by index; every name appears whole in the contracts."""
    names = ["pole_angular_velocity_of_the_long_pole", "cart_position_along_the_rail_in_metres", "c"]
    p = make_policy(obs_dim=3, act_dim=1, num_subpolicies=2, feature_names=tuple(names))
    head = cgen.render(p)["hc_policy.h"].split("*/", 1)[0]
    assert "more chars" not in head
    for i, name in enumerate(names):
        assert f"[{i}] {name}" in head  # the observation contract, in full
    table = head[head.index("k  action"):]
    assert "[0]" in table and "[2]" in table and names[0] not in table


def test_panel_layout_matches_the_runtime():
    """generate.PANEL is hc_runtime.h's HC_PANEL, and the layout holds W's values: panels of
    PANEL outputs, each [in][PANEL], then the tail [in][out % PANEL]; W^T when out <= PANEL."""
    text = (cgen.c_runtime_dir() / "hc_runtime.h").read_text(encoding="ascii")
    assert re.search(rf"^#define HC_PANEL {cgen.PANEL}$", text, re.MULTILINE)
    w = np.arange(35 * 3, dtype=np.float32).reshape(35, 3)  # out 35, in 3
    flat = cgen.panel_layout(w)
    assert flat.size == w.size and sorted(flat.tolist()) == sorted(w.ravel().tolist())
    first = flat[:3 * 16].reshape(3, 16)
    assert np.array_equal(first, w[:16].T) and np.array_equal(flat[3 * 32:].reshape(3, 3), w[32:].T)
    assert np.array_equal(cgen.panel_layout(w[:16]), w[:16].T.ravel())
