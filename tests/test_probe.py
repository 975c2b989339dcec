"""Probe observations: they reach sub-policies that neither episodes nor random sampling do."""

from __future__ import annotations

import numpy as np

from hcexport.analysis import probes as probe
from hcexport.pipeline.reachability import reachability
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy, TaskContract
from hcexport.reference import gate_forward


def corner_policy() -> PiecewiseLinearPolicy:
    """Sub-policy 1 wins only where x0 + ... + x4 > 19.5, a corner of [-4, 4]^5 that holds a
    fraction of about 1e-8 of it; sub-policy 2 never wins (its logit is -100)."""
    n = 5
    hidden = DenseLayer(np.eye(n, dtype=np.float32), np.full(n, 10.0, np.float32))  # h = x + 10 > 0 in the box
    w = np.zeros((3, n), np.float32)
    w[1] = 5.0
    logits = DenseLayer(w, np.array([0.0, -347.5, -100.0], np.float32))  # z1 = 5 (sum x + 50) - 347.5
    coef = np.random.default_rng(0).standard_normal((3, 1, n)).astype(np.float32)
    task = TaskContract(env="cartpole_swingup", observation_keys=("position", "velocity"),
                        feature_names=tuple(f"x{i}" for i in range(n)), action_names=("a",),
                        action_low=np.array([-1.0], np.float32), action_high=np.array([1.0], np.float32))
    return PiecewiseLinearPolicy(task=task, gate=(hidden, logits), coefficients=coef, bias=np.zeros(1, np.float32),
                                 source_sha256="0" * 64)


def test_search_reaches_a_corner_that_sampling_misses():
    p = corner_policy()
    pr = probe.probes(p, np.zeros((10, 5), np.float32), seed=0)
    assert 1 not in pr.chosen["random"] and 1 not in pr.chosen["boundary"]
    assert 1 in pr.chosen["searched"]
    x = pr.sets["searched"]
    k = gate_forward(p, x).reference_k
    assert (x[k == 1].astype(np.float64).sum(axis=1) > 19.5).all()
    # the boundary of the corner is probed too: points within rounding of sum(x) = 19.5
    near = np.abs(x.astype(np.float64).sum(axis=1) - 19.5)
    assert (near < 1e-4).any()
    assert pr.unreached == [2]


def test_without_search_the_corner_goes_unexercised(monkeypatch):
    """Control: with the search switched off, sub-policy 1 is never chosen on any probe."""
    p = corner_policy()
    monkeypatch.setattr(probe, "search", lambda policy, k, low, high, rng: (np.zeros((0, 5), np.float32),) * 2)
    pr = probe.probes(p, np.zeros((10, 5), np.float32), seed=0)
    assert pr.unreached == [1, 2]


def test_probes_are_seeded():
    p = corner_policy()
    a, b = probe.probes(p, np.zeros((3, 5)), seed=4), probe.probes(p, np.zeros((3, 5)), seed=4)
    assert all(np.array_equal(a.sets[k], b.sets[k]) for k in a.sets)


def test_the_box_covers_the_visited_range_and_more():
    p = corner_policy()
    visited = np.array([[0, 0, 0, 0, 0], [10, -20, 1, 1, 1]], np.float32)
    pr = probe.probes(p, visited, seed=0)
    assert (pr.box_low <= visited.min(axis=0)).all() and (pr.box_high >= visited.max(axis=0)).all()
    assert pr.box_high[0] == 20 and pr.box_low[1] == -40


def test_reachability_witnesses_join_the_probes_and_a_miss_is_named():
    """The bundled cartpole over its training domain: one witness per sub-policy proven
    reachable, in the probe set "witness"; check_witnesses names a choice that is not its."""
    from hcexport.formats import checkpoint

    from conftest import REPO

    p = checkpoint.to_policy(checkpoint.load(REPO / "examples" / "cartpole_swingup_hc8.pt"))
    w = reachability(p)
    assert w.skipped is None and w.count("reachable") == len(w.k) == 7 and w.count("unreachable") == 1
    assert (gate_forward(p, w.x).reference_k == w.k).all()
    assert (p.out_of_range(w.x) == 0).all()  # inside the training ranges: a range guard never refuses one
    pr = probe.probes(p, np.zeros((3, 5), np.float32), seed=0, witnesses=w)
    assert np.array_equal(pr.sets["witness"], w.x) and pr.chosen["witness"] == sorted(w.k.tolist())
    assert probe.check_witnesses(w, w.k) == {"witnesses": 7, "chosen": 7, "first_miss": None}
    wrong = w.k.copy()
    wrong[3] = (wrong[3] + 1) % 8
    got = probe.check_witnesses(w, wrong)
    assert got["chosen"] == 6 and got["first_miss"] == {"subpolicy": int(w.k[3]), "backend_subpolicy": int(wrong[3]),
                                                        "observation": [float(v) for v in w.x[3]]}


def test_without_ranges_or_a_known_task_there_are_no_witnesses():
    import dataclasses

    p = corner_policy()  # no training ranges
    w = reachability(p)
    assert "needs the training ranges" in w.skipped and not len(w.k)
    assert "witness" not in probe.probes(p, np.zeros((3, 5), np.float32), witnesses=w).sets
    other = dataclasses.replace(p, task=dataclasses.replace(p.task, env="pendulum_spin"))
    assert "not a task hcexport offers" in reachability(other).skipped
