"""Exact arbitration of flips (hcexport.analysis.exact): the gate in exact rational arithmetic
over the float32 tensors, the true first argmax, and verify's count of who was right."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np

from hcexport.analysis.exact import arbitrate, exact_logits, exact_logits_scaled, true_argmax
from hcexport.cli import main
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy, TaskContract
from hcexport.reference import gate_forward


def policy_of(gate: list[DenseLayer], n: int) -> PiecewiseLinearPolicy:
    d = gate[-1].out_dim
    task = TaskContract(env="cartpole_swingup", observation_keys=("observations",),
                        feature_names=tuple(f"x{i}" for i in range(n)), action_names=("a",),
                        action_low=np.array([-1.0]), action_high=np.array([1.0]))
    return PiecewiseLinearPolicy(task=task, gate=tuple(gate), coefficients=np.zeros((d, 1, n)),
                                 bias=np.zeros(1), source_sha256="0" * 64)


def random_policy(sizes: list[int], seed: int = 0) -> PiecewiseLinearPolicy:
    rng = np.random.default_rng(seed)
    gate = [DenseLayer(rng.standard_normal((o, i)) / np.sqrt(i), rng.normal(0, 0.3, o))
            for i, o in zip(sizes, sizes[1:])]
    return policy_of(gate, sizes[0])


def fraction_logits(policy: PiecewiseLinearPolicy, row: np.ndarray) -> list[Fraction]:
    """The slow reference: every value a Fraction of its float32."""
    h = [Fraction(float(v)) for v in np.asarray(row, np.float32)]
    for i, layer in enumerate(policy.gate):
        w = [[Fraction(float(v)) for v in r] for r in layer.weight]
        b = [Fraction(float(v)) for v in layer.bias]
        h = [sum((wi * hi for wi, hi in zip(r, h)), Fraction(0)) + bi for r, bi in zip(w, b)]
        if i < len(policy.gate) - 1:
            h = [max(v, Fraction(0)) for v in h]
    return h


def float32_k(policy: PiecewiseLinearPolicy, x: np.ndarray) -> np.ndarray:
    """A float32 backend: the gate in float32, the first maximum."""
    h = np.asarray(x, np.float32)
    for i, layer in enumerate(policy.gate):
        h = (h @ layer.weight.T + layer.bias).astype(np.float32)
        if i < len(policy.gate) - 1:
            h = np.maximum(h, np.float32(0))
    return np.argmax(h, axis=1)


def test_exact_logits_match_float64_and_a_fraction_reference():
    policy = random_policy([5, 64, 64, 8], seed=1)
    rng = np.random.default_rng(2)
    x = (rng.standard_normal((300, 5)) * 2).astype(np.float32)
    z64 = gate_forward(policy, x).logits
    exact = np.array([[float(v) for v in exact_logits(policy, r)] for r in x])
    assert np.allclose(exact, z64, rtol=1e-9, atol=1e-12)
    for r in x[:3]:
        assert exact_logits(policy, r) == fraction_logits(policy, r)
    # subnormal and large float32 values are dyadic too
    odd = np.array([[1e-45, -3e38, 2.0 ** -140, 0.0, -0.0]], np.float32)
    small = random_policy([5, 4, 3], seed=4)
    assert exact_logits(small, odd[0]) == fraction_logits(small, odd[0])


def test_a_planted_exact_tie_is_reported_as_a_tie():
    rng = np.random.default_rng(3)
    hidden = DenseLayer(rng.standard_normal((16, 5)), rng.normal(0, 0.3, 16))
    last_w = rng.standard_normal((4, 16))
    last_w[2] = last_w[1]
    last_b = rng.normal(0, 0.3, 4)
    last_b[1] = last_b[2] = 50.0  # 1 and 2 identical and on top
    policy = policy_of([hidden, DenseLayer(last_w, last_b)], 5)
    x = rng.standard_normal((20, 5)).astype(np.float32)
    for r in x:
        assert true_argmax(policy, r) == (1, True)
    assert arbitrate(policy, x[:2], np.array([2, 1]), np.array([1, 2])) == ["exact_tie", "exact_tie"]


def test_a_float32_rounding_flip_is_arbitrated_to_the_true_argmax():
    """logit0 = x0, logit1 = x0 + x1 with x1 = 2**-30: float32 rounds 1 + 2**-30 to 1, a tie it
    gives to sub-policy 0; the exact logits say 1. With x1 = 2**-60 float64 is wrong too."""
    relu_identity = DenseLayer(np.eye(2), np.zeros(2))
    policy = policy_of([relu_identity, DenseLayer(np.array([[1.0, 0.0], [1.0, 1.0]]), np.zeros(2))], 2)
    x = np.array([[1.0, 2.0 ** -30], [1.0, 2.0 ** -60]], np.float32)
    assert float32_k(policy, x).tolist() == [0, 0]
    assert gate_forward(policy, x).reference_k.tolist() == [1, 0]
    for r in x:
        assert true_argmax(policy, r) == (1, False)
    z, s = exact_logits_scaled(policy, x[0])
    assert Fraction(z[1] - z[0], 2 ** s) == Fraction(1, 2 ** 30)
    # the float32 backend against a right torch, then a right backend against a float32 torch
    assert arbitrate(policy, x, float32_k(policy, x), np.array([1, 1])) == ["torch_right", "torch_right"]
    assert arbitrate(policy, x, np.array([1, 1]), float32_k(policy, x)) == ["backend_right", "backend_right"]
    # a third sub-policy on top: neither
    three = policy_of([relu_identity, DenseLayer(np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]]), np.zeros(3))], 2)
    assert arbitrate(three, x[:1], np.array([0]), np.array([1])) == ["neither"]


def test_verify_arbitrates_every_flip_on_the_bundled_cartpole(tmp_path, capsys):
    out = tmp_path / "report.json"
    rc = main(["verify", "--env", "cartpole_swingup", "--episodes", "1", "--max-steps", "100",
               "--backends", "torch,onnx,c", "--json", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    report = json.loads(out.read_text())
    for name, b in report["backends"].items():
        for part in (b, b["probe"]):
            a = part["flips_arbitrated"]
            assert set(a) == {"backend_right", "torch_right", "exact_tie", "neither"}
            assert sum(a.values()) == part["flips_within_bound"] + part["flips_unexplained"]
            assert part["flips_unexplained"] == 0
        assert f"  {name}: " in printed
    assert "flips arbitrated exactly" in printed
    assert printed.count("100 % of the") + printed.count("no flips to arbitrate") == len(report["backends"])
    # the table's column: each backend row holds its episodes' counts
    assert "backend right" in printed and "torch right" in printed and "exact tie" in printed
    for name, b in report["backends"].items():
        a = b["flips_arbitrated"]
        row = next(line for line in printed.splitlines() if line.lstrip("│ ").startswith(name + " "))
        assert f"{a['backend_right']} / {a['torch_right']} / {a['exact_tie']}" in row


def test_the_table_column_counts_who_was_right_and_shows_neither(tmp_path):
    """verify's table, rendered from a report whose episodes hold flips of every kind."""
    import io

    from rich.console import Console

    from hcexport.commands.verify.report import _checks, _table

    out = tmp_path / "report.json"
    assert main(["verify", "--env", "cartpole_swingup", "--episodes", "1", "--max-steps", "20", "--quiet",
                 "--backends", "torch,c", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    c = report["backends"]["c"]
    c["flips_arbitrated"] = {"backend_right": 158, "torch_right": 151, "exact_tie": 3, "neither": 2}
    c["flips_within_bound"] = 314
    c["probe"]["flips_arbitrated"] = dict.fromkeys(c["flips_arbitrated"], 0)
    c["probe"]["flips_within_bound"] = c["probe"]["flips_unexplained"] = 0
    buf = io.StringIO()
    Console(file=buf, width=300, force_terminal=False).print(_table(report))
    text = buf.getvalue()
    assert "flips: backend right / torch right / exact tie" in text
    row = next(line for line in text.splitlines() if line.lstrip("│ ").startswith("c "))
    assert "158 / 151 / 3 / neither 2" in row
    line = next(x for x in _checks(report) if x.startswith("  c: ") and "arbitrated exactly" in x)
    assert "neither 2" in line and "(99.3 % of the 314 flips resolved" in line  # never rounded up to 100
