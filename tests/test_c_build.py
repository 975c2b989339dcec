"""The generated C, compiled: warnings, symbols, non-finite inputs, the tie rule, agreement.

Compiles with the real gcc and clang. Builds loaded into this process use cbuild's flags
(never -ffast-math); -ffast-math and -Ofast builds run as separate executables.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_cgen import COMPILERS, WARNINGS, compile_c, f32_bits, make_policy, policy_arrays, run_exe

from hcexport.errors import BadInput, CompileError
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy
from hcexport.reference import action_bound, gate_forward
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.build import CPolicy, build_shared_library

from factories import with_task

# Calls every function and reads every array, so each is compiled (and warned about).
MAIN_C = """\
#define {N}_IMPLEMENTATION
#include "{n}.h"
#include <stdio.h>

static uint32_t bits_of(float f)
{{
    union {{ float f; uint32_t u; }} v;
    v.f = f;
    return v.u;
}}

int main(void)
{{
    float obs[{N}_OBS_DIM], action[{N}_ACT_DIM], logits[{N}_NUM_SUBPOLICIES];
    float contrib[{N}_ACT_DIM * {N}_OBS_DIM];
    uint32_t sum = 0u;
    size_t i;
    int k;
    for (i = 0; i < {N}_OBS_DIM; ++i) {{
        obs[i] = 0.25f * (float)i - 1.0f;
    }}
    k = {n}_act(obs, action);
    k += {n}_logits(obs, logits);
    k += {n}_act_subpolicy(0, obs, action);
    k += {n}_contributions(obs, contrib);
    sum += bits_of({n}_coefficients[0][0][0]) + bits_of({n}_bias[0]) + bits_of({n}_action_low[0]);
    sum += bits_of({n}_action_high[0]) + bits_of({n}_safe_action[0]) + bits_of({n}_gate_weight_t0[0]);
    sum += bits_of({n}_gate_bias0[0]) + bits_of(action[0]) + bits_of(logits[0]) + bits_of(contrib[0]);
    printf("%d %lu %s %s %s %s %s\\n", k, (unsigned long)sum, {n}_feature_names[0], {n}_action_names[0],
           {N}_SOURCE_SHA256, {N}_HCEXPORT_VERSION, {N}_TASK);
    return 0;
}}
"""

# NaN, +Inf, -Inf in each element in turn, a huge finite input, NULL and bad k; prints bits.
NONFINITE_C = """\
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include <stdio.h>

static uint32_t bits_of(float f)
{
    union { float f; uint32_t u; } v;
    v.f = f;
    return v.u;
}

static float from_bits(uint32_t u)
{
    union { float f; uint32_t u; } v;
    v.u = u;
    return v.f;
}

static void print_row(const char *what, int k, const float *x, size_t n)
{
    size_t i;
    printf("%s %d", what, k);
    for (i = 0; i < n; ++i) {
        printf(" %08lx", (unsigned long)bits_of(x[i]));
    }
    printf("\\n");
}

int main(void)
{
    const uint32_t bad[3] = {0x7fc00000u, 0x7f800000u, 0xff800000u};
    float obs[HC_POLICY_OBS_DIM], action[HC_POLICY_ACT_DIM], logits[HC_POLICY_NUM_SUBPOLICIES];
    float contrib[HC_POLICY_ACT_DIM * HC_POLICY_OBS_DIM];
    size_t b, pos, i;
    for (b = 0; b < 3; ++b) {
        for (pos = 0; pos < HC_POLICY_OBS_DIM; ++pos) {
            for (i = 0; i < HC_POLICY_OBS_DIM; ++i) {
                obs[i] = 0.5f;
            }
            obs[pos] = from_bits(bad[b]);
            for (i = 0; i < HC_POLICY_ACT_DIM; ++i) {
                action[i] = 1234.0f;
            }
            print_row("act", hc_policy_act(obs, action), action, HC_POLICY_ACT_DIM);
            print_row("logits", hc_policy_logits(obs, logits), logits, HC_POLICY_NUM_SUBPOLICIES);
            print_row("sub", hc_policy_act_subpolicy(0, obs, action), action, HC_POLICY_ACT_DIM);
            print_row("contrib", hc_policy_contributions(obs, contrib), contrib, HC_POLICY_ACT_DIM * HC_POLICY_OBS_DIM);
        }
    }
    for (i = 0; i < HC_POLICY_OBS_DIM; ++i) {
        obs[i] = (i % 2u) ? -3.0e38f : 3.0e38f;
    }
    print_row("huge", hc_policy_act(obs, action), action, HC_POLICY_ACT_DIM);
    for (i = 0; i < HC_POLICY_OBS_DIM; ++i) {
        obs[i] = 0.5f;
    }
    print_row("badk", hc_policy_act_subpolicy(HC_POLICY_NUM_SUBPOLICIES, obs, action), action, HC_POLICY_ACT_DIM);
    print_row("negk", hc_policy_act_subpolicy(-1, obs, action), action, HC_POLICY_ACT_DIM);
    printf("null %d %d %d %d\\n", hc_policy_act(NULL, action), hc_policy_logits(obs, NULL),
           hc_policy_act_subpolicy(0, NULL, action), hc_policy_contributions(obs, NULL));
    /* a NULL obs with an output: the output is written (the safe action, zero logits) */
    for (i = 0; i < HC_POLICY_ACT_DIM; ++i) {
        action[i] = 123.0f;
    }
    print_row("nullobs", hc_policy_act(NULL, action), action, HC_POLICY_ACT_DIM);
    for (i = 0; i < HC_POLICY_ACT_DIM; ++i) {
        action[i] = 123.0f;
    }
    print_row("nullsub", hc_policy_act_subpolicy(0, NULL, action), action, HC_POLICY_ACT_DIM);
    for (i = 0; i < HC_POLICY_NUM_SUBPOLICIES; ++i) {
        logits[i] = 123.0f;
    }
    print_row("nulllog", hc_policy_logits(NULL, logits), logits, HC_POLICY_NUM_SUBPOLICIES);
    return 0;
}
"""

SHAPES = {
    "1-action-1-hidden": ({"obs_dim": 5, "act_dim": 1, "num_subpolicies": 8, "hidden": (16,)}, "hc_policy"),
    "6-actions-3-hidden-dG1": ({"obs_dim": 17, "act_dim": 6, "num_subpolicies": 1, "hidden": (12, 7, 5)}, "hc"),
    "no-hidden": ({"obs_dim": 3, "act_dim": 2, "num_subpolicies": 3, "hidden": ()}, "ctl"),
}


def write_main(tmp_path: Path, policy: PiecewiseLinearPolicy, name: str, source: str = MAIN_C) -> Path:
    cgen.write_c(policy, tmp_path, name)
    main = tmp_path / "main.c"
    main.write_text(source.format(n=name, N=name.upper()) if source is MAIN_C else source)
    return main


# -- warnings, headers, symbols ----------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_warning_matrix(tmp_path, compiler, shape):
    """-Werror with the project's warnings, C99 and C11, -O0/-O2/-O3/-Os; linked (with -lm only) once."""
    dims, name = SHAPES[shape]
    main = write_main(tmp_path, make_policy(**dims), name)
    for std in ("c99", "c11"):
        for opt in ("-O0", "-O2", "-O3", "-Os"):
            compile_c(compiler, main, tmp_path / "main.o", [f"-std={std}", opt, *WARNINGS, "-c"])
    compile_c(compiler, main, tmp_path / "main", ["-std=c99", "-O2", *WARNINGS], cwd=tmp_path)  # links -lm only
    out = run_exe(tmp_path / "main").split()
    assert out[2:5] == ["observations[0]", "action[0]", make_policy(**dims).source_sha256]


@pytest.mark.parametrize("compiler", COMPILERS)
def test_batch_shim_compiles_warning_free(tmp_path, compiler):
    cgen.write_c(make_policy(), tmp_path, "hc_policy")
    shim = tmp_path / "shim.c"
    shim.write_text(cgen.render_batch_shim("hc_policy"))
    compile_c(compiler, shim, tmp_path / "shim.o", ["-std=c99", "-O2", "-fPIC", *WARNINGS, "-c"])


def symbols(compiler: str, tmp_path: Path, flags: list[str]) -> dict[str, str]:
    main = write_main(tmp_path, make_policy(act_dim=2), "hc_policy")
    obj = tmp_path / "main.o"
    compile_c(compiler, main, obj, ["-std=c99", "-O2", "-c", *flags])
    out = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    return {parts[-1]: parts[-2] for parts in (line.split() for line in out.splitlines())}


@pytest.mark.parametrize("compiler", COMPILERS)
def test_no_mutable_globals(tmp_path, compiler):
    """Reentrant by construction: nothing in .data or .bss, the policy in .rodata."""
    syms = symbols(compiler, tmp_path, ["-fno-pic"])
    writable = {s: t for s, t in syms.items() if t in "BbDdCGgSsVv"}
    assert not writable, f"writable symbols: {writable}"
    for s in ("coefficients", "bias", "action_low", "action_high", "safe_action", "gate_weight_t0", "gate_bias1",
              "feature_names", "action_names"):
        assert syms[f"hc_policy_{s}"] == "R", f"hc_policy_{s} is {syms[f'hc_policy_{s}']!r}, expected R"
    for f in ("act", "logits", "act_subpolicy", "contributions"):
        assert syms[f"hc_policy_{f}"] == "T"
    undefined = sorted(s for s, t in syms.items() if t == "U")
    assert set(undefined) <= {"tanhf", "printf", "puts", "putchar"}, undefined


def test_position_independent_build_only_relocates_the_name_tables(tmp_path):
    """With -fPIC the name tables (arrays of pointers) go to .data.rel.ro: read-only after loading."""
    syms = symbols(COMPILERS[0], tmp_path, ["-fPIC"])
    writable = {s for s, t in syms.items() if t in "BbDdCGgSsVv"}
    assert writable <= {"hc_policy_feature_names", "hc_policy_action_names"}, writable
    table = subprocess.run(["objdump", "-t", str(tmp_path / "main.o")], capture_output=True, text=True,
                           check=True).stdout
    for line in table.splitlines():
        if line.split() and line.split()[-1] in writable:
            assert ".data.rel.ro" in line, line


# -- non-finite input --------------------------------------------------------------------------

def nonfinite_policy() -> PiecewiseLinearPolicy:
    return make_policy(obs_dim=4, act_dim=2, num_subpolicies=3, hidden=(8,), seed=11,
                       action_low=np.array([-1.0, -2.0]), action_high=np.array([1.0, 0.5]))


@pytest.mark.parametrize("flags", [["-O2"], ["-O2", "-ffast-math"], ["-Ofast"], ["-O0"]], ids=" ".join)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_nonfinite_input_gives_the_safe_action(tmp_path, compiler, flags):
    """Runs as its own executable: -ffast-math must not be loaded into this process."""
    p = nonfinite_policy()
    main = write_main(tmp_path, p, "hc_policy", NONFINITE_C)
    compile_c(compiler, main, tmp_path / "nf", ["-std=c99", *flags, *WARNINGS])
    safe = [f"{int(u):08x}" for u in f32_bits(cgen.safe_action(p))]
    assert safe == ["00000000", "bf400000"]  # 0 and -0.75
    rows = [line.split() for line in run_exe(tmp_path / "nf").splitlines()]
    expected_rows = 3 * p.obs_dim * 4 + 4 + 3
    assert len(rows) == expected_rows
    for i, row in enumerate(rows[: 3 * p.obs_dim * 4]):
        what, code, values = row[0], int(row[1]), row[2:]
        where = f"{what} with {['NaN', '+Inf', '-Inf'][i // (4 * p.obs_dim)]} at obs[{(i // 4) % p.obs_dim}]"
        assert code == -1, f"{where}: returned {code}, expected -1"
        want = {"act": safe, "sub": safe, "logits": ["00000000"] * p.num_subpolicies,
                "contrib": ["00000000"] * (p.obs_dim * p.act_dim)}
        assert values == want[what], f"{where}: wrote {values}, expected {want[what]}"
    huge, badk, negk, null, nullobs, nullsub, nulllog = rows[-7:]
    # +-3e38 in turn: a first-layer unit of this policy sums to 1.9 x FLT_MAX in exact arithmetic,
    # so in float32 it overflows whatever the order, and the logits become +-Inf or NaN: the
    # runtime must return -2 (non-finite logits) with the safe action, under every flag set.
    x = np.array([-3.0e38 if i % 2 else 3.0e38 for i in range(p.obs_dim)], np.float32).astype(np.float64)
    first = p.gate[0].weight.astype(np.float64) @ x + p.gate[0].bias
    assert first.max() > 1.5 * float(np.finfo(np.float32).max), "the planted input no longer overflows"
    assert huge[1:] == ["-2", *safe], f"huge input gave {huge}"
    assert badk[1:] == ["-4", *safe] and negk[1:] == ["-4", *safe]
    assert null[1:] == ["-3"] * 4
    # a NULL obs still writes the safe action (a caller that ignores the code sends no stale data)
    assert nullobs[1:] == ["-3", *safe] and nullsub[1:] == ["-3", *safe]
    assert nulllog[1:] == ["-3"] + ["00000000"] * p.num_subpolicies


def test_cpolicy_reports_nonfinite_rows(tmp_path):
    p = nonfinite_policy()
    c = CPolicy.for_policy(p, tmp_path)
    obs = np.full((5, p.obs_dim), 0.5, np.float32)
    obs[1, 0], obs[2, 3], obs[3, 2] = np.nan, np.inf, -np.inf
    actions, k = c.act(obs)
    assert k.tolist()[1:4] == [-1, -1, -1] and k[0] >= 0 and k[4] == k[0]
    assert np.array_equal(f32_bits(actions[1:4]), np.tile(f32_bits(cgen.safe_action(p)), (3, 1)))
    logits, k2 = c.logits_and_k(obs)
    assert np.array_equal(k2, k) and not np.any(logits[1:4]) and np.isfinite(logits).all()


# -- the tie rule -------------------------------------------------------------------------------

def tied_policy() -> PiecewiseLinearPolicy:
    """Last gate layer rows 2 and 4 are identical and dominant: their logits tie exactly."""
    p = make_policy(obs_dim=5, act_dim=2, num_subpolicies=6, hidden=(16,), seed=4)
    w, b = p.gate[-1].weight.copy(), p.gate[-1].bias.copy()
    w[4], b[2] = w[2], 100.0
    b[4] = b[2]
    return dataclasses.replace(p, gate=(p.gate[0], DenseLayer(w, b)))


def first_max_violations(logits: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Rows where k is not numpy's first maximal logit (the rule torch and ONNX follow)."""
    return np.flatnonzero(np.argmax(logits, axis=1) != k)


def test_tie_goes_to_the_lowest_index(tmp_path):
    p = tied_policy()
    c = CPolicy.for_policy(p, tmp_path)
    obs = np.random.default_rng(0).standard_normal((2000, p.obs_dim)).astype(np.float32)
    logits, k = c.logits_and_k(obs)
    assert np.array_equal(f32_bits(logits[:, 2]), f32_bits(logits[:, 4])), "the planted tie is not exact"
    assert np.all(k == 2), f"C chose {np.unique(k).tolist()} on an exact tie of 2 and 4"
    assert first_max_violations(logits, k).size == 0
    assert np.all(c.act(obs)[1] == 2)


def test_a_reversed_tie_rule_would_be_caught(tmp_path):
    """Plant '>=' in a copy of the runtime: the comparison with numpy's argmax must flag it."""
    p = tied_policy()
    c_dir = tmp_path / "c"
    c_dir.mkdir()
    cgen.write_c(p, c_dir, "hc_policy")
    runtime = (c_dir / "hc_runtime.h").read_text()
    (c_dir / "hc_runtime.h").write_text(runtime.replace("if (x[i] > best_value)", "if (x[i] >= best_value)"))
    c = CPolicy.build(c_dir, "hc_policy", p.obs_dim, p.act_dim, p.num_subpolicies, tmp_path / "build")
    obs = np.random.default_rng(0).standard_normal((500, p.obs_dim)).astype(np.float32)
    logits, k = c.logits_and_k(obs)
    assert np.all(k == 4)
    assert first_max_violations(logits, k).size == len(obs)


# -- agreement with a float64 reference ---------------------------------------------------------

def reference_logits(p: PiecewiseLinearPolicy, obs: np.ndarray) -> np.ndarray:
    """The gate in float64 (float32 weights and inputs, exact products, rounded sums)."""
    h = obs.astype(np.float64)
    for i, layer in enumerate(p.gate):
        h = h @ layer.weight.astype(np.float64).T + layer.bias.astype(np.float64)
        if i < len(p.gate) - 1:
            h = np.maximum(h, 0.0)
    return h


def reference_actions(p: PiecewiseLinearPolicy, obs: np.ndarray, k: np.ndarray) -> np.ndarray:
    pre = np.einsum("ban,bn->ba", p.coefficients.astype(np.float64)[k], obs.astype(np.float64))
    pre += p.bias.astype(np.float64)
    low, high = p.action_low.astype(np.float64), p.action_high.astype(np.float64)
    return low + (np.tanh(pre) + 1.0) / 2.0 * (high - low)


def top2_margin(logits: np.ndarray) -> np.ndarray:
    if logits.shape[1] == 1:
        return np.full(len(logits), np.inf)
    top = np.sort(logits, axis=1)
    return top[:, -1] - top[:, -2]


AGREEMENT = {  # n, |A|, d_G, gate hidden
    "n5-A1-dG1": (5, 1, 1, (16,)),
    "n17-A6-dG2": (17, 6, 2, (32, 32)),
    "n24-A1-dG8": (24, 1, 8, (64, 64)),
    "n5-A6-dG64": (5, 6, 64, (24,)),
    "n17-A1-dG8-3hidden": (17, 1, 8, (8, 8, 8)),
}


@pytest.mark.parametrize("shape", AGREEMENT)
def test_agrees_with_the_float64_reference(tmp_path, shape):
    n, a, d, hidden = AGREEMENT[shape]
    p = make_policy(obs_dim=n, act_dim=a, num_subpolicies=d, hidden=hidden, seed=n * 100 + d,
                    action_low=np.linspace(-1.0, -0.5, a), action_high=np.linspace(1.0, 2.0, a))
    c = CPolicy.for_policy(p, tmp_path)
    obs = (np.random.default_rng(d).standard_normal((10_000, n)) * 2.0).astype(np.float32)
    ref = reference_logits(p, obs)
    gf = gate_forward(p, obs)
    np.testing.assert_array_equal(ref, gf.logits)  # this file's plain forward is the package's reference
    logits, k_logits = c.logits_and_k(obs)
    # every C logit lies within the certified bound of the float64 one
    outside = np.argwhere(np.abs(logits - gf.logits) > gf.error_bound)
    assert outside.size == 0, (f"logit {outside[0][1]} of observation {outside[0][0]}: C {logits[tuple(outside[0])]!r}, "
                               f"float64 {gf.logits[tuple(outside[0])]!r}, bound {gf.error_bound[tuple(outside[0])]:.3g}")
    actions, k = c.act(obs)
    assert np.array_equal(k, k_logits)
    k_ref = gf.reference_k
    wrong = np.flatnonzero(~gf.admissible(k))
    assert wrong.size == 0, (f"{wrong.size} observations pick a sub-policy the rounding bound cannot explain; "
                             f"first {wrong[0]}: C k={k[wrong[0]]}, float64 k={k_ref[wrong[0]]}, "
                             f"margin {gf.margin()[wrong[0]]:.3g}, bound {gf.flip_bound()[wrong[0]]:.3g}")
    same = np.flatnonzero(k == k_ref)
    act_err = np.abs(actions[same] - reference_actions(p, obs[same], k[same]))
    # certified: the sub-policy stage's rounding (reference.action_bound), plus 4 ulps of tanhf in
    # the range and one rounding of the result
    low, high = p.action_low.astype(np.float64), p.action_high.astype(np.float64)
    tol = (action_bound(p, obs[same], k[same]) + 4 * 2.0**-24 * (high - low)
           + 2.0**-23 * np.maximum(np.abs(low), np.abs(high)))
    bad = np.argwhere(act_err > tol)
    assert bad.size == 0, (f"action {bad[0][1]} of observation {same[bad[0][0]]}: |delta| "
                           f"{act_err[tuple(bad[0])]:.3g} > certified {tol[tuple(bad[0])]:.3g}")
    assert act_err.max() <= 2e-6  # and small in absolute terms: the worst measured is 1.05e-6
    # contributions are single float32 products: exactly numpy's
    contrib, k_c = c.contributions(obs[:500])
    assert np.array_equal(k_c, k[:500])
    expected = p.coefficients[k[:500]] * obs[:500, None, :]
    assert np.array_equal(f32_bits(contrib), f32_bits(expected))
    # a given sub-policy's action, whatever the gate says
    kk = np.arange(500) % d
    sub, codes = c.act_subpolicy(kk, obs[:500])
    assert np.array_equal(codes, kk)
    assert np.abs(sub - reference_actions(p, obs[:500], kk)).max() <= 1e-5


def test_gcc_and_clang_builds_agree_bit_for_bit(tmp_path):
    """Same operations in the same order (axpy order, -ffp-contract=off): the same bits."""
    p = make_policy(obs_dim=24, act_dim=6, num_subpolicies=8, hidden=(64, 64), seed=9)
    cgen.write_c(p, tmp_path, "hc_policy")
    builds = [CPolicy.build(tmp_path, "hc_policy", p.obs_dim, p.act_dim, p.num_subpolicies, tmp_path / cc,
                            compiler=cc) for cc in COMPILERS]
    obs = (np.random.default_rng(1).standard_normal((5000, p.obs_dim)) * 2.0).astype(np.float32)
    (a0, k0), (a1, k1) = (b.act(obs) for b in builds)
    assert np.array_equal(k0, k1)
    assert np.array_equal(f32_bits(builds[0].logits(obs)), f32_bits(builds[1].logits(obs)))
    assert np.array_equal(f32_bits(a0), f32_bits(a1))


# -- cbuild's own contract ----------------------------------------------------------------------

def test_cpolicy_interface(tmp_path):
    p = make_policy(obs_dim=5, act_dim=2, num_subpolicies=4)
    c = CPolicy.for_policy(p, tmp_path)
    x = np.random.default_rng(0).standard_normal(5).astype(np.float32)
    a1, k1 = c.act(x)
    assert a1.shape == (1, 2) and a1.dtype == np.float32 and k1.shape == (1,) and k1.dtype == np.int64
    a2, k2 = c.act(x[None].astype(np.float64))
    assert np.array_equal(a1, a2) and np.array_equal(k1, k2)
    assert c.logits(x).shape == (1, 4) and c.contributions(x)[0].shape == (1, 2, 5)
    assert c.act(np.zeros((0, 5), np.float32))[0].shape == (0, 2)
    with pytest.raises(BadInput, match=r"expected \[N, 5\]"):
        c.act(np.zeros((3, 4), np.float32))
    with pytest.raises(BadInput, match="built for"):
        CPolicy(c.so_path, "hc_policy", 5, 3, 4)


def test_rebuild_gets_a_new_library(tmp_path):
    """dlopen caches by path: changed sources must give a new file name, same sources the same."""
    p, q = make_policy(seed=1), make_policy(seed=2)
    first = CPolicy.for_policy(p, tmp_path / "b")
    again = build_shared_library(tmp_path / "b" / "c", "hc_policy", tmp_path / "b")
    assert again == first.so_path
    second = CPolicy.for_policy(q, tmp_path / "b")
    assert second.so_path != first.so_path
    obs = np.random.default_rng(0).standard_normal((100, 5)).astype(np.float32)
    assert not np.array_equal(first.logits(obs), second.logits(obs))


def test_fast_math_refused_in_process(tmp_path):
    cgen.write_c(make_policy(), tmp_path, "hc_policy")
    for flag in ("-ffast-math", "-Ofast", "-funsafe-math-optimizations"):
        with pytest.raises(BadInput, match="denormals"):
            build_shared_library(tmp_path, "hc_policy", tmp_path / "b", extra_flags=(flag,))


def test_compiler_errors_are_one_line(tmp_path):
    cgen.write_c(make_policy(), tmp_path, "hc_policy")
    (tmp_path / "hc_policy.h").write_text("this is not C;\n")
    with pytest.raises(CompileError) as err:
        build_shared_library(tmp_path, "hc_policy", tmp_path / "b", compiler=COMPILERS[0])
    assert "error" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(CompileError, match="not found"):
        build_shared_library(tmp_path, "hc_policy", tmp_path / "b", compiler="/nonexistent/cc")
    with pytest.raises(BadInput, match="no generated header"):
        build_shared_library(tmp_path, "other", tmp_path / "b")


def test_hostile_names_compile_and_change_nothing(tmp_path):
    """The same policy with hostile names: warning-free, and the same code after preprocessing
    (string contents aside), so the same behaviour bit for bit."""
    from test_cgen import hostile_policy

    hostile = hostile_policy()
    plain = with_task(hostile, feature_names=tuple(f"f{i}" for i in range(hostile.obs_dim)),
                      action_names=("a", "b", "c"), env="plain", observation_keys=("obs",))
    outputs = []
    for label, p in (("hostile", hostile), ("plain", plain)):
        d = tmp_path / label
        d.mkdir()
        main = write_main(d, p, "hc_policy")
        for cc in COMPILERS:
            compile_c(cc, main, d / "main.o", ["-std=c99", "-O2", *WARNINGS, "-c"])
        pre = subprocess.run([COMPILERS[0], "-E", "-P", "-std=c99", "-DHC_POLICY_IMPLEMENTATION", "-x", "c",
                              str(d / "hc_policy.h")], capture_output=True, text=True, check=True).stdout
        outputs.append(re.sub(r'"(?:[^"\\]|\\.)*"', '""', pre))
        c = CPolicy.for_policy(p, d / "build")
        obs = np.random.default_rng(3).standard_normal((1000, p.obs_dim)).astype(np.float32)
        outputs.append(c.act(obs))
    assert outputs[0] == outputs[2], "hostile names changed the preprocessed code"
    (a0, k0), (a1, k1) = outputs[1], outputs[3]
    assert np.array_equal(k0, k1) and np.array_equal(f32_bits(a0), f32_bits(a1))


def test_compiled_arrays_hold_the_exact_bits(tmp_path):
    """Print every array's bits from C and compare them with the policy (planted values included)."""
    from test_cgen import planted_policy

    p = planted_policy()
    arrays = policy_arrays(p)
    body = "\n".join(f"    dump(\"{s}\", (const float *){s}, sizeof {s} / sizeof(float));" for s in arrays)
    src = ("#define HC_POLICY_IMPLEMENTATION\n#include \"hc_policy.h\"\n#include <stdio.h>\n"
           "static void dump(const char *s, const float *x, size_t n)\n{\n    size_t i;\n    printf(\"%s\", s);\n"
           "    for (i = 0; i < n; ++i) {\n        union { float f; uint32_t u; } v;\n        v.f = x[i];\n"
           "        printf(\" %lx\", (unsigned long)v.u);\n    }\n    printf(\"\\n\");\n}\n"
           f"int main(void)\n{{\n{body}\n    return 0;\n}}\n")
    main = write_main(tmp_path, p, "hc_policy", src)
    compile_c(COMPILERS[-1], main, tmp_path / "dump", ["-std=c99", "-O2"])
    for line in run_exe(tmp_path / "dump").splitlines():
        symbol, *words = line.split()
        got = np.array([int(w, 16) for w in words], dtype=np.uint32)
        assert np.array_equal(got, arrays[symbol].view(np.uint32)), symbol


# -- flash integrity ----------------------------------------------------------------------------

CRC_C = r"""
#include <stdio.h>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
int main(void)
{
    printf("%08lx %08lx\n", (unsigned long)hc_policy_tables_crc32(), (unsigned long)HC_POLICY_TABLES_CRC32);
    return 0;
}
"""


@pytest.mark.parametrize("compiler", COMPILERS)
def test_tables_crc32_matches_the_generator_and_catches_a_flipped_literal(tmp_path, compiler):
    p = make_policy(obs_dim=5, act_dim=2, num_subpolicies=4, hidden=(8,), seed=21)
    main = write_main(tmp_path, p, "hc_policy", CRC_C)
    compile_c(compiler, main, tmp_path / "crc", ["-std=c99", "-O2", *WARNINGS, "-I", str(tmp_path)])
    run, macro = run_exe(tmp_path / "crc").split()
    assert run == macro == f"{cgen.tables_crc32(p):08x}"
    # flip the lowest bit of one literal of the last gate bias: the run-time CRC no longer matches
    header = tmp_path / "hc_policy.h"
    text = header.read_text()
    definition = text.index("const float hc_policy_gate_bias1[", text.index("#ifdef HC_POLICY_IMPLEMENTATION"))
    m = re.compile(r"-?0x[0-9a-f.]+p[+-]\d+f").search(text, definition)
    bits = np.array([float.fromhex(m.group(0)[:-1])], np.float32).view(np.uint32) ^ np.uint32(1)
    header.write_text(text[:m.start()] + cgen.c_float_literal(bits.view(np.float32)[0]) + text[m.end():])
    compile_c(compiler, main, tmp_path / "crc2", ["-std=c99", "-O2", *WARNINGS, "-I", str(tmp_path)])
    run2, macro2 = run_exe(tmp_path / "crc2").split()
    assert macro2 == macro and run2 != macro


def test_rodata_attr_puts_the_tables_in_their_own_section(tmp_path):
    p = make_policy(obs_dim=5, act_dim=2, num_subpolicies=4, hidden=(8,), seed=21)
    cgen.write_c(p, tmp_path, "hc_policy")
    unit = tmp_path / "unit.c"
    unit.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n')
    attr = '-DHC_POLICY_RODATA_ATTR=__attribute__((section(".hc_tables")))'
    compile_c("gcc", unit, tmp_path / "unit.o", ["-std=c99", "-O2", "-c", *WARNINGS, attr, "-I", str(tmp_path)])
    out = subprocess.run(["size", "-A", str(tmp_path / "unit.o")], capture_output=True, text=True, check=True).stdout
    sizes = {line.split()[0]: int(line.split()[1]) for line in out.splitlines() if line.startswith(".")}
    floats = p.coefficients.size + 4 * p.act_dim + sum(layer.weight.size + layer.bias.size for layer in p.gate)
    assert sizes.get(".hc_tables", 0) >= 4 * floats, sizes


# -- per-step explanation ---------------------------------------------------------------------

EXPLAIN_C = r"""
#include <stdio.h>
#include <string.h>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include "obs.h"
static unsigned long bits(float x) { unsigned int u; memcpy(&u, &x, sizeof u); return (unsigned long)u; }
int main(void)
{
    int r, a, i;
    for (r = 0; r < N_OBS; ++r) {
        hc_policy_explanation e;
        float action[HC_POLICY_ACT_DIM], logits[HC_POLICY_NUM_SUBPOLICIES];
        int k = hc_policy_act(OBS[r], action);
        int ret = hc_policy_explain(OBS[r], &e);
        hc_policy_logits(OBS[r], logits);
        printf("%d %d %d %d %08lx", ret, e.k, k, e.runner_up, bits(e.margin));
        for (i = 0; i < HC_POLICY_NUM_SUBPOLICIES; ++i) printf(" %08lx", bits(logits[i]));
        for (a = 0; a < HC_POLICY_ACT_DIM; ++a) printf(" %08lx %08lx %08lx", bits(e.action[a]), bits(action[a]), bits(e.pre[a]));
        for (a = 0; a < HC_POLICY_ACT_DIM; ++a)
            for (i = 0; i < HC_POLICY_OBS_DIM; ++i) printf(" %08lx", bits(e.contributions[a][i]));
        printf("\n");
    }
    {
        hc_policy_explanation e;
        int ret = hc_policy_explain(NULL, &e);
        printf("null %d %d %d\n", ret, e.runner_up, hc_policy_explain(OBS[0], NULL));
    }
    return 0;
}
"""


def test_explain_gives_the_step_and_its_reasons(tmp_path):
    p = make_policy(obs_dim=4, act_dim=2, num_subpolicies=5, hidden=(8,), seed=31)
    obs = np.random.default_rng(3).standard_normal((200, 4)).astype(np.float32) * 2
    obs[-1, 2] = np.nan
    main = write_main(tmp_path, p, "hc_policy", EXPLAIN_C)
    (tmp_path / "obs.h").write_text(f"#define N_OBS {len(obs)}\nstatic const float OBS[N_OBS][4] = {{\n"
                                    + ",\n".join("{" + ", ".join(cgen.c_value_literal(v) for v in row) + "}" for row in obs)
                                    + "};\n")
    compile_c("gcc", main, tmp_path / "ex", ["-std=c99", "-O2", "-ffp-contract=off", *WARNINGS, "-I", str(tmp_path)])
    lines = run_exe(tmp_path / "ex").splitlines()
    assert lines[-1] == "null -3 -1 -3"
    f = lambda h: np.array([int(h, 16)], np.uint32).view(np.float32)[0]  # noqa: E731
    d, a_dim, n = 5, 2, 4
    for r, line in enumerate(lines[:-1]):
        w = line.split()
        ret, k, k_act, runner = (int(v) for v in w[:4])
        logits = np.array([f(h) for h in w[5:5 + d]], np.float32)
        per_action = w[5 + d:5 + d + 3 * a_dim]
        contrib = np.array([f(h) for h in w[5 + d + 3 * a_dim:]], np.float32).reshape(a_dim, n)
        assert ret == k == k_act
        assert [per_action[3 * a] for a in range(a_dim)] == [per_action[3 * a + 1] for a in range(a_dim)], \
            "explain's action is not act's, bit for bit"
        if k < 0:
            assert r == len(obs) - 1 and runner == -1 and f(w[4]) == 0 and not contrib.any()
            continue
        others = np.where(np.arange(d) == k, -np.inf, logits)
        assert runner == int(np.argmax(others)) and f(w[4]) == np.float32(logits[k] - logits[runner]) >= 0
        x = obs[r]
        assert np.array_equal(contrib, p.coefficients[k] * x)  # single float32 products
        for a in range(a_dim):  # hc_dot: sequential float32 sum from 0, then the bias
            s = np.float32(0)
            for i in range(n):
                s = np.float32(s + np.float32(p.coefficients[k, a, i] * x[i]))
            assert f(per_action[3 * a + 2]) == np.float32(s + p.bias[a])


# -- C++ ---------------------------------------------------------------------------------------

CXX_MAIN = r"""
#include <cstdio>
#include <cstring>
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"
int main()
{
    int first = 0;
    float obs[HC_POLICY_OBS_DIM], action[HC_POLICY_ACT_DIM];
    for (int i = 0; i < HC_POLICY_OBS_DIM; ++i) obs[i] = 0.25f * static_cast<float>(i) - 0.5f;
    const int k = hc_policy_act(obs, action);
    unsigned int bits = 0;
    std::memcpy(&bits, &action[0], sizeof bits);
    std::printf("%d %d %d %08x\n", hc_policy_selftest(&first), hc_policy_tables_crc32() == HC_POLICY_TABLES_CRC32,
                k, bits);
    return 0;
}
"""


@pytest.fixture(scope="module")
def bundled_c(tmp_path_factory):
    from hcexport.commands.compile import compile_file

    out = tmp_path_factory.mktemp("cxx") / "art"
    compile_file(Path(__file__).resolve().parent.parent / "examples" / "cartpole_swingup_hc8.pt", out)
    return out


@pytest.mark.parametrize("std", ["c++11", "c++17"])
@pytest.mark.parametrize("compiler", ["g++", "clang++"])
def test_the_header_compiles_as_cplusplus_and_computes_the_same(tmp_path, bundled_c, compiler, std):
    """C++11 reads the tables as 9-digit decimals, C++17 as hexadecimal literals: the self-test
    passes, the tables' CRC matches and the action has the C build's bits, either way."""
    src = tmp_path / "main.cpp"
    src.write_text(CXX_MAIN)
    exe = tmp_path / "cxx"
    proc = subprocess.run([compiler, f"-std={std}", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror",
                           "-pedantic", "-I", str(bundled_c), str(src), "-o", str(exe)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[:3000]
    failed, crc_ok, k, bits = run_exe(exe).split()
    assert (failed, crc_ok) == ("0", "1")
    c = CPolicy.build(bundled_c, "hc_policy", 5, 1, 8, tmp_path / "c")
    obs = (0.25 * np.arange(5) - 0.5).astype(np.float32)
    action, kc = c.act(obs)
    assert int(k) == int(kc[0]) and int(bits, 16) == int(f32_bits(action)[0, 0])
