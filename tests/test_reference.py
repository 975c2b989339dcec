"""The float64 reference and its certified bound, at the widest layers the checkpoint reader
accepts (hidden width MAX_WIDTH = 16,384, observation MAX_DIM = 100,000)."""

from __future__ import annotations

import math

import numpy as np

from hcexport import reference
from hcexport.formats.checkpoint import MAX_DIM, MAX_WIDTH
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy, TaskContract


def policy_with(sizes: list[int], seed: int = 0) -> PiecewiseLinearPolicy:
    rng = np.random.default_rng(seed)
    gate = [DenseLayer(rng.standard_normal((o, i)) / np.sqrt(i), rng.normal(0, 0.3, o)) for i, o in zip(sizes, sizes[1:])]
    n, d = sizes[0], sizes[-1]
    task = TaskContract(env="cartpole_swingup", observation_keys=("observations",),
                        feature_names=tuple(f"x{i}" for i in range(n)), action_names=("a",),
                        action_low=np.array([-1.0]), action_high=np.array([1.0]))
    return PiecewiseLinearPolicy(task=task, gate=gate, coefficients=rng.standard_normal((d, 1, n)),
                                 bias=np.zeros(1), source_sha256="0" * 64)


def float32_orders(policy: PiecewiseLinearPolicy, x: np.ndarray) -> dict[str, np.ndarray]:
    """The gate in float32, four ways: BLAS, pairwise (np.sum), sequential, sequential reversed."""
    out = {}
    for order in ("blas", "pairwise", "sequential", "reversed"):
        h = x.astype(np.float32)
        for i, layer in enumerate(policy.gate):
            w, b = layer.weight, layer.bias
            if order == "blas":
                y = h @ w.T + b
            else:
                prods = (h[:, None, :] * w[None, :, :]).astype(np.float32)  # each product rounded to float32
                if order == "reversed":
                    prods = prods[..., ::-1]
                if order == "pairwise":
                    y = prods.sum(axis=2, dtype=np.float32) + b
                else:
                    y = np.cumsum(prods, axis=2, dtype=np.float32)[..., -1] + b
            h = np.maximum(y, np.float32(0)) if i < len(policy.gate) - 1 else y
        out[order] = h.astype(np.float64)
    return out


def test_the_bound_holds_at_the_widest_hidden_layer():
    p = policy_with([8, MAX_WIDTH, 4])
    x = np.random.default_rng(1).standard_normal((16, 8)).astype(np.float32) * 3
    gf = reference.gate_forward(p, x)
    for order, z in float32_orders(p, x).items():
        assert (np.abs(z - gf.logits) <= gf.error_bound).all(), order


def test_the_bound_holds_at_the_widest_observation():
    p = policy_with([MAX_DIM, 4])
    x = np.random.default_rng(2).standard_normal((4, MAX_DIM)).astype(np.float32)
    gf = reference.gate_forward(p, x)
    for order, z in float32_orders(p, x).items():
        assert (np.abs(z - gf.logits) <= gf.error_bound).all(), order


def test_the_reference_is_within_its_own_float64_term_of_the_exact_logits():
    """One layer of length MAX_DIM: float32 x float32 products are exact in float64, so math.fsum
    gives the exact dot product rounded once. The float64 reference must lie within
    gamma64_{m+1} (|W| |x| + |b|) of it; a fixed relative 1e-12 is below that bound here."""
    p = policy_with([MAX_DIM, 3], seed=3)
    x = np.random.default_rng(4).standard_normal((2, MAX_DIM)).astype(np.float32)
    z64 = reference.gate_forward(p, x).logits
    w, b = p.gate[0].weight.astype(np.float64), p.gate[0].bias.astype(np.float64)
    xs = x.astype(np.float64)
    for r in range(len(x)):
        for j in range(3):
            exact = math.fsum([*(w[j] * xs[r]).tolist(), b[j]])
            magnitude = float(np.abs(w[j]) @ np.abs(xs[r]) + abs(b[j]))
            assert abs(z64[r, j] - exact) <= reference.gamma64(MAX_DIM + 1) * magnitude
    assert reference.gamma64(MAX_DIM + 1) > 1e-12 and reference.gamma64(MAX_WIDTH + 1) > 1e-12


def test_the_width_check_can_fail(monkeypatch):
    """Control: without the float32 term the bound no longer holds for these orders."""
    p = policy_with([8, MAX_WIDTH, 4])
    x = np.random.default_rng(1).standard_normal((16, 8)).astype(np.float32) * 3
    monkeypatch.setattr(reference, "gamma", lambda k: 0.0)
    gf = reference.gate_forward(p, x)
    assert any((np.abs(z - gf.logits) > gf.error_bound).any() for z in float32_orders(p, x).values())


def test_the_reference_takes_the_first_maximum():
    """Exact ties (all-zero weights and equal biases): sub-policy 0 wins, in the GateForward
    and in the reference's action alike (a last-maximum reference would pick 3)."""
    p = policy_with([5, 4])
    tied = DenseLayer(np.zeros((4, 5)), np.full(4, 0.25))
    p = PiecewiseLinearPolicy(task=p.task, gate=(tied,), coefficients=np.arange(20.0).reshape(4, 1, 5) / 20,
                              bias=p.bias, source_sha256=p.source_sha256)
    x = np.random.default_rng(0).standard_normal((10, 5)).astype(np.float32)
    assert (reference.gate_forward(p, x).reference_k == 0).all()
    actions, k = reference.act(p, x)
    assert (k == 0).all()
    assert np.array_equal(actions, reference.act_subpolicy(p, 0, x))
    assert not np.array_equal(actions, reference.act_subpolicy(p, 3, x))


def test_ties_among_the_later_logits_go_to_the_lowest_of_them():
    """Logits (0, 1, 1, 0.5): the first maximum is index 1, not 2."""
    p = policy_with([5, 4])
    gate = DenseLayer(np.zeros((4, 5)), np.array([0.0, 1.0, 1.0, 0.5]))
    p = PiecewiseLinearPolicy(task=p.task, gate=(gate,), coefficients=p.coefficients, bias=p.bias,
                              source_sha256=p.source_sha256)
    x = np.zeros((3, 5), np.float32)
    assert (reference.act(p, x)[1] == 1).all()
    assert (reference.gate_forward(p, x).margin() == 0).all()
