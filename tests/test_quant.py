"""The integer controller (hcexport.quant, targets/c_fixed, c_runtime/hc_runtime_q.h).

* The C is the numpy reference bit for bit: k, every int32 logit and every int16 action_q, and
  (through the float edges) every float action bit, under gcc and clang at -O0, -O2, -O3 and
  -O2 -ffast-math, under UBSan (no signed overflow, no bad shift, for any int16 input), and on
  an emulated Cortex-M0 (qemu microbit), on visited, random-in-range, out-of-range
  (saturating), boundary and arbitrary int16 observations.
* NAME_act_q calls no soft-float routine on the M0 (the linked firmware holds none, and its
  call graph in the object file reaches none; the float step's does: the check can fail).
* gemmlowp's primitives, the tanh table, the tie rule (crafted integer ties: the first maximum
  wins), the overflow limits and the bound (every flip explained) each have a check; planted
  faults (a reversed tie rule, a perturbed weight byte, a wrong shift) are caught.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hcexport.backends import NumpyPolicy
from hcexport.errors import BadInput
from hcexport.formats import checkpoint
from hcexport.quant import calibrate as cal
from hcexport.quant import scheme
from hcexport.sim.rollout import rollout, single
from hcexport.targets.c.generate import c_float_literal
from hcexport.targets.c_fixed.generate import render

from conftest import REPO, WARNINGS

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
QUANT_TESTS = REPO / "c_runtime" / "tests" / "quant"
HOST = QUANT_TESTS / "quant_host.c"
PRIMS = QUANT_TESTS / "prims_host.c"
MAIN = QUANT_TESTS / "quant_main.c"
BUILDS = [("gcc", "-O0"), ("gcc", "-O2"), ("gcc", "-O3"), ("gcc", "-O2 -ffast-math"),
          ("clang", "-O0"), ("clang", "-O2"), ("clang", "-O3"), ("clang", "-O2 -ffast-math")]
UBSAN = "-O1 -fsanitize=undefined -fno-sanitize-recover=all"
SOFT_FLOAT = re.compile(r"__(aeabi_(f|d|cf|cd|h2f|u?[il]2[fd])\w*|\w*(sf|df)[0-9]?)\b")
"""An ARM EABI or libgcc soft-float routine (__aeabi_fmul, __aeabi_i2f, __addsf3, __fixsfsi)."""


# -- building and running --------------------------------------------------------------------

def compile_host(compiler: str, flags: str, art: Path, source: Path, exe: Path) -> Path:
    cmd = [compiler, "-std=c99", *flags.split(), *WARNINGS, "-I", str(art), "-I", str(REPO / "c_runtime"),
           str(source), "-o", str(exe)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stderr}"
    return exe


def write_art(qp: scheme.QuantizedPolicy, folder: Path, policy=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in render(qp, policy=policy).items():
        (folder / name).write_text(text, encoding="ascii")
    return folder


def run_q(exe: Path, qp: scheme.QuantizedPolicy, obs_q: np.ndarray) -> np.ndarray:
    """The C's (k, action_q, logits) of int16 observations (quant_host q)."""
    data = np.int32(len(obs_q)).tobytes() + np.ascontiguousarray(obs_q, "<i2").tobytes()
    proc = subprocess.run([str(exe), "q"], input=data, capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    dt = np.dtype([("k", "<i4"), ("a", "<i2", (qp.act_dim,)), ("z", "<i4", (qp.num_subpolicies,))])
    return np.frombuffer(proc.stdout, dt)


def run_f(exe: Path, qp: scheme.QuantizedPolicy, obs: np.ndarray) -> np.ndarray:
    """The C's (k, float action, obs_q) of float32 observations (quant_host f)."""
    data = np.int32(len(obs)).tobytes() + np.ascontiguousarray(obs, "<f4").tobytes()
    proc = subprocess.run([str(exe), "f"], input=data, capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    dt = np.dtype([("k", "<i4"), ("a", "<u4", (qp.act_dim,)), ("q", "<i2", (qp.obs_dim,))])
    return np.frombuffer(proc.stdout, dt)


def run_s(exe: Path, qp: scheme.QuantizedPolicy, k: np.ndarray, obs_q: np.ndarray) -> np.ndarray:
    rows = np.zeros(len(obs_q), np.dtype([("k", "<i4"), ("q", "<i2", (qp.obs_dim,))]))
    rows["k"], rows["q"] = k, obs_q
    proc = subprocess.run([str(exe), "s"], input=np.int32(len(rows)).tobytes() + rows.tobytes(),
                          capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return np.frombuffer(proc.stdout, np.dtype([("k", "<i4"), ("a", "<i2", (qp.act_dim,))]))


def run_w(exe: Path, qp: scheme.QuantizedPolicy, k: np.ndarray, obs32: np.ndarray) -> np.ndarray:
    """The C's act_q32 and act_subpolicy_q32 (forced k) of int32 observations (quant_host w)."""
    rows = np.zeros(len(obs32), np.dtype([("k", "<i4"), ("q", "<i4", (qp.obs_dim,))]))
    rows["k"], rows["q"] = k, obs32
    proc = subprocess.run([str(exe), "w"], input=np.int32(len(rows)).tobytes() + rows.tobytes(),
                          capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return np.frombuffer(proc.stdout, np.dtype([("k", "<i4"), ("a", "<i2", (qp.act_dim,)),
                                                ("fk", "<i4"), ("fa", "<i2", (qp.act_dim,))]))


def differences_q(qp: scheme.QuantizedPolicy, obs_q: np.ndarray, got: np.ndarray) -> list[str]:
    """Where the C's integer results differ from numpy's: row, obs_q, both k, first field."""
    action_q, k = scheme.act_q(qp, obs_q)
    _, logits = scheme.gate_q(qp, obs_q)
    out = []
    bad = (got["k"] != k) | (got["a"] != action_q).any(axis=1) | (got["z"] != logits).any(axis=1)
    for i in np.flatnonzero(bad)[:5]:
        j = int(np.flatnonzero(got["z"][i] != logits[i])[0]) if (got["z"][i] != logits[i]).any() else -1
        out.append(f"row {i} obs_q {obs_q[i].tolist()}: C k {got['k'][i]} numpy k {k[i]}; C action_q "
                   f"{got['a'][i].tolist()} numpy {action_q[i].tolist()}; first differing logit {j}"
                   + (f" C {got['z'][i][j]} numpy {logits[i][j]}" if j >= 0 else ""))
    return out if not bad.any() else out + [f"{int(bad.sum())} of {len(obs_q)} rows differ"]


def differences_f(qp: scheme.QuantizedPolicy, obs: np.ndarray, got: np.ndarray) -> list[str]:
    action, k = scheme.act(qp, obs)
    obs_q = scheme.quantize_obs(qp, obs)
    ok_rows = ~scheme.nonfinite_rows(obs)
    bad = (got["k"] != k) | (got["a"] != action.view(np.uint32)).any(axis=1)
    bad |= ok_rows & (got["q"] != obs_q).any(axis=1)
    return [f"row {i} obs {obs[i].tolist()}: C k {got['k'][i]} numpy {k[i]}; C action bits "
            f"{[hex(v) for v in got['a'][i]]} numpy {[hex(v) for v in action[i].view(np.uint32)]}; C obs_q "
            f"{got['q'][i].tolist()} numpy {obs_q[i].tolist()}" for i in np.flatnonzero(bad)[:5]]


def vectors_header(qp: scheme.QuantizedPolicy, obs_q: np.ndarray, obs: np.ndarray) -> str:
    """quant_vectors.h for quant_main.c: HC_QV_N rows of obs_q and of float obs, with numpy's
    k, action_q and int32 logits (for obs_q) and k and float action bits (for obs)."""
    n = len(obs_q)
    assert len(obs) == n
    action_q, k = scheme.act_q(qp, obs_q)
    action, k_f = scheme.act(qp, obs)
    _, logits = scheme.gate_q(qp, obs_q)

    def table(rows, fmt) -> str:
        return ",\n".join("{" + ", ".join(fmt(v) for v in r) + "}" for r in rows)

    def floats(v) -> str:
        return c_float_literal(v) if np.isfinite(v) else ("(1.0f / 0.0f)" if v > 0 else "(-1.0f / 0.0f)") \
            if np.isinf(v) else "(0.0f / 0.0f)"

    return (f"#define HC_QV_N {n}\n"
            f"const int16_t hc_qv_obs[HC_QV_N][HC_POLICY_OBS_DIM] = {{\n{table(obs_q, str)}}};\n"
            f"const int32_t hc_qv_k[HC_QV_N] = {{{', '.join(map(str, k.tolist()))}}};\n"
            f"const int16_t hc_qv_action[HC_QV_N][HC_POLICY_ACT_DIM] = {{\n{table(action_q, str)}}};\n"
            f"const int32_t hc_qv_logits[HC_QV_N][HC_POLICY_NUM_SUBPOLICIES] = {{\n"
            f"{table(logits, lambda v: str(int(v)) if v > -2**31 else '(-2147483647 - 1)')}}};\n"
            f"const float hc_qv_obs_f[HC_QV_N][HC_POLICY_OBS_DIM] = {{\n{table(obs, floats)}}};\n"
            f"const int32_t hc_qv_k_f[HC_QV_N] = {{{', '.join(map(str, k_f.tolist()))}}};\n"
            f"const uint32_t hc_qv_action_f[HC_QV_N][HC_POLICY_ACT_DIM] = {{\n"
            f"{table(action.view(np.uint32), lambda v: f'0x{int(v):08x}u')}}};\n")


def call_graph(obj: Path) -> dict[str, set[str]]:
    """function -> the symbols its code calls or tail-calls (relocations of an object file
    built with -ffunction-sections, so every call between functions has one)."""
    out = subprocess.run(["arm-none-eabi-objdump", "-dr", str(obj)], capture_output=True, text=True,
                         check=True).stdout
    graph: dict[str, set[str]] = {}
    current = None
    for line in out.splitlines():
        m = re.match(r"^[0-9a-f]+ <([\w.]+)>:$", line)
        if m:
            current = m.group(1)
            graph.setdefault(current, set())
            continue
        m = re.search(r"R_ARM_THM_(?:CALL|JUMP24|JUMP11|PC22)\s+([\w.]+)", line)
        if m and current:
            graph[current].add(m.group(1))
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        f = todo.pop()
        if f not in seen:
            seen.add(f)
            todo += sorted(graph.get(f, ()))
    return seen


# -- fixtures --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def policy():
    return checkpoint.to_policy(checkpoint.load(MODEL))


@pytest.fixture(scope="module")
def episodes(policy):
    """Deterministic float episodes: seed 100 calibrates, seed 0 is held out."""
    def obs(seed, steps):
        return rollout(policy.env, seed, single(NumpyPolicy(policy)), policy.observation_keys, max_steps=steps).obs
    return {"calibration": obs(100, 1000), "visited": obs(0, 1000)}


@pytest.fixture(scope="module")
def qp(policy, episodes):
    return cal.calibrate(policy, episodes["calibration"])


def special_rows(qp: scheme.QuantizedPolicy) -> np.ndarray:
    """Float rows at the edges' corners: rounding ties of the grid (m + 1/2 units, both signs),
    the saturation points and beyond, -0.0, subnormals, the largest float."""
    n = qp.obs_dim
    s = qp.obs_scale.astype(np.float32)
    units = np.array([0.5, 1.5, 2.5, 100.5, 32766.5, 32767.0, 32767.5, 32768.0, 40000.0], np.float32)
    rows = [np.outer(units, s), -np.outer(units, s)]
    rows.append(np.array([[-0.0] * n, [1e-40] * n, [-1e-40] * n, [3.4e38] * n, [-3.4e38] * n, [1e30] * n],
                         np.float32))
    return np.concatenate(rows).astype(np.float32)


@pytest.fixture(scope="module")
def sets(policy, qp, episodes):
    """Float32 observation sets, and int16 ones."""
    from hcexport.commands.verify.probe import boundary_pairs
    rng = np.random.default_rng(12)
    r = policy.ranges
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    random = (lo + rng.random((2000, policy.obs_dim)) * (hi - lo)).astype(np.float32)
    big = np.maximum(np.abs(lo), np.abs(hi))
    saturating = (rng.uniform(-8, 8, (600, policy.obs_dim)) * big).astype(np.float32)
    k_random = cal.float_forward(policy, random)[1][-1].argmax(axis=1)
    boundary = boundary_pairs(policy, random.astype(np.float64), k_random, 400, rng)
    floats = {"visited": episodes["visited"], "random": random, "saturating": saturating, "boundary": boundary,
              "special": special_rows(qp)}
    nonfinite = np.tile(episodes["visited"][:6], (3, 1))
    for i, v in enumerate([np.nan, np.inf, -np.inf] * 6):
        nonfinite[i, i % policy.obs_dim] = v
    int16 = rng.integers(-32768, 32768, (1500, policy.obs_dim)).astype(np.int16)
    extremes = np.array([[-32768] * policy.obs_dim, [32767] * policy.obs_dim, [0] * policy.obs_dim,
                         [(-32768 if i % 2 else 32767) for i in range(policy.obs_dim)]], np.int16)
    obs_q = np.concatenate([scheme.quantize_obs(qp, x) for x in floats.values()] + [int16, extremes])
    int32 = rng.integers(-2**31, 2**31, (1500, policy.obs_dim)).astype(np.int32)
    extremes32 = np.array([[-2**31] * policy.obs_dim, [2**31 - 1] * policy.obs_dim, [32767 * 65536 + 32768] * policy.obs_dim,
                           [-32767 * 65536 - 32768] * policy.obs_dim], np.int32)
    obs32 = np.concatenate([scheme.quantize_obs32(qp, x) for x in floats.values()] + [int32, extremes32])
    return {"floats": floats, "nonfinite": nonfinite, "obs_q": obs_q, "obs32": obs32}


@pytest.fixture(scope="module")
def art(qp, policy, tmp_path_factory):
    return write_art(qp, tmp_path_factory.mktemp("quant_art"), policy)


# -- the scheme's primitives -----------------------------------------------------------------

def gemmlowp_srdhm(a: int, b: int) -> int:
    """gemmlowp's SaturatingRoundingDoublingHighMul, in Python integers."""
    if a == b == -(2**31):
        return 2**31 - 1
    ab = a * b
    nudge = (1 << 30) if ab >= 0 else 1 - (1 << 30)
    q = abs(ab + nudge) >> 31
    return q if ab + nudge >= 0 else -q


def gemmlowp_rdbp(x: int, e: int) -> int:
    mask = (1 << e) - 1
    remainder = x & mask
    threshold = (mask >> 1) + (1 if x < 0 else 0)
    return (x >> e) + (1 if remainder > threshold else 0)


def primitive_inputs(rng) -> dict[str, np.ndarray]:
    edge = np.array([-(2**31), -(2**31) + 1, -(2**30), -3, -2, -1, 0, 1, 2, 3, 2**30, 2**31 - 1], np.int64)
    a = np.concatenate([np.repeat(edge, len(edge)), rng.integers(-(2**31), 2**31, 3000)])
    b = np.concatenate([np.tile(edge, len(edge)), rng.integers(-(2**31), 2**31, 3000)])
    e = np.concatenate([np.arange(len(edge) ** 2) % 32, rng.integers(0, 32, 3000)])
    x64 = np.concatenate([np.repeat(edge, len(edge)) * 2**31 + np.tile(edge, len(edge)),
                          rng.integers(-(2**62), 2**62, 3000)])
    e64 = np.concatenate([np.arange(len(edge) ** 2) % 63, rng.integers(0, 63, 3000)])
    return {"a": a, "b": b, "e": e, "x64": x64, "e64": e64}


def test_primitives_are_gemmlowps_in_numpy_and_c(tmp_path):
    p = primitive_inputs(np.random.default_rng(1))
    a, b, e, x64, e64 = (p[k] for k in ("a", "b", "e", "x64", "e64"))
    srdhm = scheme.saturating_rounding_doubling_high_mul(a, b)
    rdbp = scheme.rounding_divide_by_pot(a, e)
    rdbp64 = scheme.rounding_divide_by_pot(x64, e64)
    for i in range(len(a)):
        assert srdhm[i] == gemmlowp_srdhm(int(a[i]), int(b[i])), (a[i], b[i])
        assert rdbp[i] == gemmlowp_rdbp(int(a[i]), int(e[i])), (a[i], e[i])
        assert rdbp64[i] == gemmlowp_rdbp(int(x64[i]), int(e64[i])), (x64[i], e64[i])
    assert scheme.rounding_divide_by_pot(np.array([-3, -5, 3, 5, -4]), 1).tolist() == [-2, -3, 2, 3, -2]  # ties away
    rows = np.zeros(len(a), np.dtype([("a", "<i4"), ("b", "<i4"), ("e", "<i4"), ("x", "<i8"), ("e64", "<i4")]))
    rows["a"], rows["b"], rows["e"], rows["x"], rows["e64"] = a, b, e, x64, e64
    for compiler, flags in (("gcc", "-O2"), ("clang", "-O2 -ffast-math"), ("gcc", UBSAN)):
        exe = compile_host(compiler, flags, tmp_path, PRIMS, tmp_path / "prims")
        proc = subprocess.run([str(exe), "r"], input=np.int32(len(rows)).tobytes() + rows.tobytes(),
                              capture_output=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        got = np.frombuffer(proc.stdout, np.dtype([("s", "<i4"), ("r", "<i4"), ("q", "<i4"), ("r64", "<i8")]))
        assert (got["s"] == srdhm).all() and (got["r"] == rdbp).all() and (got["r64"] == rdbp64).all(), compiler
        assert (got["q"] == scheme.rounding_divide_by_pot(srdhm, e)).all()


def test_tanh_table_accuracy_and_c(tmp_path):
    table = scheme.tanh_table()
    qp_like = type("T", (), {"tanh": table})()
    u = np.arange(0, (scheme.TANH_LIMIT << scheme.TANH_IN_FRAC) + 1, dtype=np.int64)
    t = scheme.tanh_q15(qp_like, u)  # type: ignore[arg-type]
    err = np.abs(t / 2.0**15 - np.tanh(u / 2.0**scheme.TANH_IN_FRAC))
    # In Q15 units: the table's rounding 1/2, the chord's error max|tanh''| (1/64)^2 / 8 2^15 = 0.77,
    # the interpolation's rounding 1/2: 1.77 units, 5.4e-5 (measured: 4.8e-5).
    assert err.max() < 5.4e-5, err.max()
    assert (np.diff(t) >= 0).all() and t[0] == 0 and t.max() <= 32767
    assert (scheme.tanh_q15(qp_like, -u) == -t).all()  # type: ignore[arg-type]
    sample = np.concatenate([u[::37], -u[::41], u[-5:], [2**23, -(2**23)]]).astype(np.int32)
    exe = compile_host("gcc", "-O2", tmp_path, PRIMS, tmp_path / "prims")
    proc = subprocess.run([str(exe), "t"], input=table.astype("<i2").tobytes() + np.int32(len(sample)).tobytes()
                          + sample.astype("<i4").tobytes(), capture_output=True, timeout=60)
    assert proc.returncode == 0
    assert (np.frombuffer(proc.stdout, "<i2") == scheme.tanh_q15(qp_like, sample)).all()  # type: ignore[arg-type]


# -- the C is the numpy reference ------------------------------------------------------------

@pytest.mark.parametrize("compiler,flags", BUILDS + [("gcc", UBSAN), ("clang", UBSAN)], ids=lambda v: v)
def test_c_matches_numpy_bit_for_bit(qp, art, sets, tmp_path, compiler, flags):
    exe = compile_host(compiler, flags, art, HOST, tmp_path / "host")
    obs_q = sets["obs_q"]
    assert differences_q(qp, obs_q, run_q(exe, qp, obs_q)) == []
    floats = np.concatenate([*sets["floats"].values(), sets["nonfinite"]])
    got = run_f(exe, qp, floats)
    assert differences_f(qp, floats, got) == []
    assert (got["k"][-len(sets["nonfinite"]):] == scheme.ERR_NONFINITE_INPUT).all()
    forced_k = np.arange(len(obs_q)) % qp.num_subpolicies
    got_s = run_s(exe, qp, forced_k, obs_q)
    assert (got_s["k"] == forced_k).all() and (got_s["a"] == scheme.act_subpolicy_q(qp, forced_k, obs_q)).all()
    proc = subprocess.run([str(exe), "n"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and "null: 0 failed" in proc.stdout, proc.stdout
    obs32 = sets["obs32"]
    forced_k = np.arange(len(obs32)) % qp.num_subpolicies
    got_w = run_w(exe, qp, forced_k, obs32)
    action_q, k = scheme.act_q32(qp, obs32)
    assert (got_w["k"] == k).all() and (got_w["a"] == action_q).all()
    assert (got_w["fk"] == forced_k).all() and (got_w["fa"] == scheme.act_subpolicy_q32(qp, forced_k, obs32)).all()


def test_every_set_saturates_and_ties_where_it_should(qp, sets):
    """The sets reach what they are there for: saturated inputs, -32768, exact rounding ties."""
    q = sets["obs_q"]
    assert (q == 32767).any() and (q == -32767).any() and (q == -32768).any()
    special = special_rows(qp)
    got = scheme.quantize_obs(qp, special)
    assert got[0].tolist() == [1] * qp.obs_dim and got[len(special) // 2 - 3].tolist() == [-1] * qp.obs_dim  # ties away
    assert (scheme.quantize_obs(qp, np.full((1, qp.obs_dim), np.float32(-0.0))) == 0).all()


def m0_build(art: Path, vec: Path, out: Path, extra=()) -> Path:
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.build import build_elf
    return build_elf(board("microbit"), [MAIN], [art, vec], out, opt="-O2", extra=tuple(extra))


def m0_run(elf: Path) -> tuple[int, str]:
    from hcexport.targets.firmware.boards import board
    from hcexport.targets.firmware.build import run_qemu
    return run_qemu(board("microbit"), elf, timeout_s=120)


@pytest.fixture(scope="module")
def m0_vectors(qp, sets, tmp_path_factory):
    rng = np.random.default_rng(5)
    obs_q = sets["obs_q"][rng.permutation(len(sets["obs_q"]))[:1500]]
    floats = np.concatenate([*sets["floats"].values(), sets["nonfinite"]])
    floats = floats[np.r_[np.arange(len(floats) - 40, len(floats)), rng.permutation(len(floats) - 40)[:1460]]]
    vec = tmp_path_factory.mktemp("quant_vec")
    (vec / "quant_vectors.h").write_text(vectors_header(qp, obs_q, floats), encoding="ascii")
    return vec


def test_emulated_cortex_m0_matches_numpy(art, m0_vectors, tmp_path):
    for extra in ([], ["-DHC_Q_EDGES"]):
        elf = m0_build(art, m0_vectors, tmp_path / f"quant{''.join(extra)}.elf", extra)
        rc, out = m0_run(elf)
        m = re.search(r"quant: (\d+) vectors, (\d+) differ", out)
        assert m and rc == 0 and (int(m.group(1)), int(m.group(2))) == (1500, 0), out


def test_act_q_calls_no_soft_float_on_cortex_m0(art, m0_vectors, tmp_path):
    elf = m0_build(art, m0_vectors, tmp_path / "plain.elf")
    control = m0_build(art, m0_vectors, tmp_path / "edges.elf", ["-DHC_Q_EDGES"])
    symbols = {p: subprocess.run(["arm-none-eabi-nm", str(p)], capture_output=True, text=True, check=True).stdout
               for p in (elf, control)}
    assert not SOFT_FLOAT.search(symbols[elf]), SOFT_FLOAT.findall(symbols[elf])
    assert SOFT_FLOAT.search(symbols[control]) and "__aeabi_fmul" in symbols[control]  # the check can fail
    disasm = subprocess.run(["arm-none-eabi-objdump", "-d", str(elf)], capture_output=True, text=True).stdout
    assert not SOFT_FLOAT.search(disasm)
    # The function itself, in an object file: nothing it can reach is a float routine.
    src = tmp_path / "only.c"
    src.write_text('#define HC_POLICY_IMPLEMENTATION\n#include "hc_policy.h"\n', encoding="ascii")
    for opt in ("-O2", "-Os"):
        obj = tmp_path / f"only{opt}.o"
        subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m0", "-mthumb", "-mfloat-abi=soft", "-std=c99", opt,
                        "-ffunction-sections", *WARNINGS, "-I", str(art), "-c", str(src), "-o", str(obj)],
                       check=True, capture_output=True, text=True)
        graph = call_graph(obj)
        assert "hc_policy_act_q" in graph
        bad = {f for f in reachable(graph, "hc_policy_act_q") if SOFT_FLOAT.fullmatch(f)}
        assert not bad, (opt, bad)
        assert {f for f in reachable(graph, "hc_policy_act") if SOFT_FLOAT.fullmatch(f)}, opt  # the check can fail


# -- the tie rule ----------------------------------------------------------------------------

def with_tied_rows(qp: scheme.QuantizedPolicy, source: int, copies: list[int]) -> scheme.QuantizedPolicy:
    """The logits of rows ``copies`` made equal to row ``source``'s for every input."""
    last = qp.layers[-1]
    arrays = {name: getattr(last, name).copy() for name in ("weight", "bias", "multiplier", "shift", "acc_scale")}
    for c in copies:
        for a in arrays.values():
            a[c] = a[source]
    layer = dataclasses.replace(last, **arrays)
    return dataclasses.replace(qp, layers=qp.layers[:-1] + (layer,))


def argmax_last(logits: np.ndarray) -> np.ndarray:
    """The planted fault: ties go to the LAST maximum."""
    return logits.shape[1] - 1 - np.argmax(logits[:, ::-1], axis=1)


def tie_failures(qp_tied: scheme.QuantizedPolicy, group: list[int], obs_q: np.ndarray, k: np.ndarray) -> list[str]:
    """Rows where the tied group holds the maximum and k is not its first member."""
    _, logits = scheme.gate_q(qp_tied, obs_q)
    top = logits.max(axis=1)
    in_group = logits[:, group[0]] == top
    wrong = in_group & (k != min(group))
    assert in_group.sum() > 50, "the crafted tie never holds the maximum: the test checks nothing"
    return [f"row {i}: logits {logits[i].tolist()} k {k[i]}" for i in np.flatnonzero(wrong)[:5]]


@pytest.mark.parametrize("planted", [False, True], ids=["first-max", "planted-reversed-tie"])
def test_integer_ties_go_to_the_first_maximum(qp, art, sets, tmp_path, planted):
    obs_q = sets["obs_q"]
    common = int(np.bincount(scheme.act_q(qp, obs_q)[1], minlength=qp.num_subpolicies).argmax())
    group = sorted({common, (common + 3) % qp.num_subpolicies, (common + 5) % qp.num_subpolicies})
    tied = with_tied_rows(qp, common, [g for g in group if g != common])
    everything = with_tied_rows(qp, 0, list(range(1, qp.num_subpolicies)))
    folder = write_art(tied, tmp_path / "tied")
    if planted:
        rt = folder / "hc_runtime_q.h"
        text = rt.read_text(encoding="ascii")
        assert text.count("if (v[i] > v[best])") == 1
        rt.write_text(text.replace("if (v[i] > v[best])", "if (v[i] >= v[best])"), encoding="ascii")
    exe = compile_host("gcc", "-O2", folder, HOST, tmp_path / "tied_host")
    got = run_q(exe, tied, obs_q)
    c_failures = tie_failures(tied, group, obs_q, got["k"].astype(np.int64))
    np_failures = tie_failures(tied, group, obs_q, scheme.act_q(tied, obs_q)[1])
    assert np_failures == []
    _, logits = scheme.gate_q(tied, obs_q)
    assert tie_failures(tied, group, obs_q, argmax_last(logits))  # numpy's planted fault is caught too
    if planted:
        assert c_failures, "a reversed tie rule in the C went unnoticed"
    else:
        assert c_failures == []
        all_tied = write_art(everything, tmp_path / "all")
        got_all = run_q(compile_host("clang", "-O3", all_tied, HOST, tmp_path / "all_host"), everything, obs_q)
        assert (got_all["k"] == 0).all() and (scheme.act_q(everything, obs_q)[1] == 0).all()


def test_natural_integer_ties_are_counted(qp, sets):
    """How often the two largest integer logits are equal on the probe sets (reported, and the
    first-maximum rule decides them)."""
    _, logits = scheme.gate_q(qp, sets["obs_q"])
    top2 = np.sort(logits, axis=1)[:, -2:]
    ties = int((top2[:, 0] == top2[:, 1]).sum())
    print(f"natural top-2 integer ties: {ties} of {len(logits)}")
    assert ties >= 0


# -- planted faults --------------------------------------------------------------------------

def perturb_weight(header: Path, layer: int, row: int, col: int, delta: int) -> None:
    text = header.read_text(encoding="ascii")
    start = text.index(f"const int8_t hc_policy_q_weight{layer}[", text.index("#ifdef HC_POLICY_IMPLEMENTATION"))
    start = text.index("{", start) + 1
    end = text.index("};", start)
    body = text[start:end]
    numbers = list(re.finditer(r"-?\d+(?=,)", re.sub(r"/\*.*?\*/", lambda m: " " * len(m.group(0)), body)))
    in_dim = int(re.search(rf"hc_policy_q_weight{layer}\[\d+ \* (\d+)\]", text).group(1))
    m = numbers[row * in_dim + col]
    value = max(-127, min(127, int(m.group(0)) + delta))
    if value == int(m.group(0)):
        value = int(m.group(0)) - delta
    header.write_text(text[:start + m.start()] + str(value) + text[start + m.end():], encoding="ascii")


def change_shift(header: Path, layer: int, delta: int) -> None:
    text = header.read_text(encoding="ascii")
    start = text.index(f"const int8_t hc_policy_q_shift{layer}[", text.index("#ifdef HC_POLICY_IMPLEMENTATION"))
    start = text.index("{", start) + 1
    m = re.search(r"\d+", text[start:])
    header.write_text(text[:start + m.start()] + str(int(m.group(0)) + delta) + text[start + m.end():],
                      encoding="ascii")


@pytest.mark.parametrize("fault", ["weight byte", "shift"])
def test_planted_faults_in_the_c_are_caught(qp, art, sets, tmp_path, fault):
    bad = tmp_path / "bad"
    shutil.copytree(art, bad)
    obs_q = sets["obs_q"]
    if fault == "weight byte":
        hidden, _ = scheme.gate_q(qp, obs_q)
        row = int(hidden[1].mean(axis=0).argmax())  # the busiest unit of layer 1
        perturb_weight(bad / "hc_policy.h", 1, row, int(np.abs(qp.layers[1].weight[row]).argmin()), 3)
    else:
        change_shift(bad / "hc_policy.h", 1, 1)
    exe = compile_host("gcc", "-O2", bad, HOST, tmp_path / "bad_host")
    assert differences_q(qp, obs_q, run_q(exe, qp, obs_q)), f"a planted {fault} fault went unnoticed"


def test_planted_fault_in_numpy_is_caught(qp, art, sets, tmp_path):
    """The comparison is symmetric: a weight off by one in the reference shows too."""
    exe = compile_host("gcc", "-O2", art, HOST, tmp_path / "host")
    w = qp.layers[0].weight.copy()
    w[0, 0] = w[0, 0] + (1 if w[0, 0] < 127 else -1)
    wrong = dataclasses.replace(qp, layers=(dataclasses.replace(qp.layers[0], weight=w),) + qp.layers[1:])
    assert differences_q(wrong, sets["obs_q"], run_q(exe, qp, sets["obs_q"]))


# -- calibration, the bound and the figures --------------------------------------------------

def test_every_flip_is_explained_by_the_bound(policy, qp, sets):
    floats = {name: sets["floats"][name] for name in ("visited", "random", "boundary", "saturating")}
    rep = cal.report(policy, qp, floats)
    print("\n".join(rep.lines()))
    by = {s.name: s for s in rep.sets}
    for s in rep.sets:
        assert s.violations == 0 and s.unexplained == 0, s.name
    assert by["visited"].agreement >= 0.995, by["visited"].agreement  # held out: calibrated on seed 100
    assert by["boundary"].flips > 0  # near-exact ties: flips must happen there, and be explained
    # The check can fail: a bound 1,000 times narrower leaves flips off the boundary unexplained.
    c = cal.error_bound(policy, qp, np.concatenate([sets["floats"]["random"], sets["floats"]["saturating"]]))
    narrow = dataclasses.replace(c, bound=c.bound * 1e-3)
    assert narrow.violations > 0 and (~narrow.explained).any()


def test_gate_fits_its_budget_and_the_scales_are_macros(qp, art):
    b = qp.gate_bytes()
    assert b["weights"] == 4928 and sum(b.values()) <= 6 * 1024, b
    text = (art / "hc_policy.h").read_text(encoding="ascii")
    for i in range(qp.obs_dim):
        assert f"#define HC_POLICY_OBS_SHIFT_{i} {int(qp.obs_shift[i])}\n" in text
        assert f"#define HC_POLICY_OBS_SCALE_{i} {c_float_literal(qp.obs_scale[i])}\n" in text
    assert f"#define HC_POLICY_ACTION_SCALE_0 {c_float_literal(qp.action_scale[0])}\n" in text
    assert "#define HC_POLICY_ACTION_OFFSET_0 0.0f\n" in text
    runtime = (art / "hc_runtime_q.h").read_text(encoding="ascii")
    kernels = re.sub(r"/\*.*?\*/", "", runtime.split("---- The edges")[0], flags=re.DOTALL)
    assert "float" not in kernels and "double" not in kernels
    assert render(qp) == render(qp)


def test_overflow_limits_hold_for_the_worst_input(qp):
    """The worst int16 input of every layer (each input at +-32768 against its weight's sign, or
    32767 after ReLU) keeps the int32 accumulator inside int32, and the worst int32 obs32 the
    sub-policy's int64."""
    for i, layer in enumerate(qp.layers):
        top = 32768 if i == 0 else 32767
        worst = np.abs(layer.weight.astype(np.int64)).sum(axis=1) * top + np.abs(layer.bias.astype(np.int64))
        assert worst.max() <= 2**31 - 1, i
    worst = np.abs(qp.coefficients.astype(object)).sum(axis=2) * 2**31 + np.abs(qp.bias.astype(object))
    assert max(worst.reshape(-1)) < 2**63
    # a row whose |coefficients| sum past 2^31 - 1 could overflow the int64 accumulator on obs32
    big = qp.coefficients.astype(np.int64).copy()
    big[0, 0, :] = np.where(np.arange(qp.obs_dim) < 2, 2**30 + 1, 0)
    with pytest.raises(BadInput, match="row's sum of"):
        dataclasses.replace(qp, coefficients=big.astype(np.int32))
    layer = qp.layers[0]
    with pytest.raises(BadInput, match="no room in the int32"):
        dataclasses.replace(layer, bias=np.full(layer.out_dim, scheme.bias_limit(layer.in_dim) + 1))


def test_bad_input_is_refused_in_one_line(policy, episodes):
    no_ranges = dataclasses.replace(policy, ranges=None)
    with pytest.raises(BadInput, match="--ranges-from-episodes"):
        cal.calibrate(no_ranges, episodes["calibration"][:10])
    with pytest.raises(BadInput, match="offered: int8"):
        dataclasses.replace(cal.build(policy, episodes["calibration"][:50]), precision="int4")
    r = policy.ranges
    zero = dataclasses.replace(r, min=np.where(np.arange(policy.obs_dim) == 0, 0.0, r.min),
                               max=np.where(np.arange(policy.obs_dim) == 0, 0.0, r.max),
                               p0_1=np.where(np.arange(policy.obs_dim) == 0, 0.0, r.p0_1),
                               p99_9=np.where(np.arange(policy.obs_dim) == 0, 0.0, r.p99_9))
    assert cal.obs_shifts(dataclasses.replace(policy, ranges=zero))[0] == cal.ZERO_RANGE_SHIFT
    with pytest.raises(BadInput, match="gate layer 1 has 600 inputs"):
        cal._layer_scales(np.ones((4, 600)), np.zeros(4), 1)
    with pytest.raises(BadInput, match="obs_q holds values outside int16"):
        scheme.act_q(cal.build(policy, episodes["calibration"][:50]), np.full((1, policy.obs_dim), 40000))


@pytest.mark.parametrize("shape", [dict(gate_hidden=(), num_subpolicies=4), dict(gate_hidden=(16, 32, 8)),
                                   dict(gate_hidden=(8,), num_subpolicies=1)], ids=["no-hidden", "3-hidden", "d_G=1"])
def test_other_shapes_and_bounds_match_bit_for_bit(tmp_path, shape):
    """Gates without a hidden layer and with three, a single sub-policy, 3 features and 2
    actions with bounds [0, 10] and [-3, 0.5] (a non-zero offset, a scale that is no power of
    two): the C is still numpy's, and the bound still explains every flip."""
    from hcexport.sensors import FeatureRanges

    from factories import random_checkpoint, random_observations, with_task
    path = random_checkpoint(tmp_path / "m.pt", obs_dim=3, act_dim=2, **{"num_subpolicies": 8, **shape})
    pol = checkpoint.to_policy(checkpoint.load(path))
    pol = with_task(pol, action_low=np.array([0.0, -3.0]), action_high=np.array([10.0, 0.5]))
    obs = random_observations(3, 3000, seed=3)
    pol = dataclasses.replace(pol, ranges=FeatureRanges.measure(obs, "episodes:1", seed=0))
    qp = cal.calibrate(pol, obs[:1000])
    art = write_art(qp, tmp_path / "art", pol)
    exe = compile_host("gcc", "-O2 -ffast-math", art, HOST, tmp_path / "host")
    rng = np.random.default_rng(0)
    obs_q = np.concatenate([scheme.quantize_obs(qp, obs), rng.integers(-32768, 32768, (500, 3)).astype(np.int16)])
    assert differences_q(qp, obs_q, run_q(exe, qp, obs_q)) == []
    floats = np.concatenate([obs, special_rows(qp)])
    assert differences_f(qp, floats, run_f(exe, qp, floats)) == []
    rep = cal.report(pol, qp, {"random": obs[1000:]})
    assert rep.unexplained == 0 and rep.sets[0].violations == 0
    assert rep.sets[0].agreement > 0.9 and rep.sets[0].max_action_error < 1e-3 * 5.0  # half of [0, 10]
