"""analysis.radii's bisection and summary, by behaviour on stubbed and planted bounds (issue 26: the
survivors of radii.py's mutation run): with the CROWN test stubbed to hold exactly up to a known
radius, the radius returned holds and one TOL beyond does not; an observation that holds at 0 but
not at the first step gets 0, one that holds over the whole range R_MAX exactly; every chunk of
more than CHUNK observations is computed; float64 observations are the float32 ones; one
sub-policy is R_MAX everywhere, two are computed; the summary counts strictly above its lines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hcexport.analysis import radii
from hcexport.formats import checkpoint
from hcexport.policy import DenseLayer

from conftest import REPO
from factories import random_checkpoint

CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"


@pytest.fixture(scope="module")
def cartpole():
    return checkpoint.to_policy(checkpoint.load(CARTPOLE))


def stub_holds(monkeypatch, true_radius):
    """_holds answers r <= true_radius[row], rows told apart by their first feature (their index)."""
    def holds(policy, gate, x, k, w, r):
        return r <= true_radius[x[:, 0].astype(int)]
    monkeypatch.setattr(radii, "_holds", holds)


def test_the_bisection_returns_a_radius_that_holds_within_tol_of_one_that_does_not(cartpole, monkeypatch):
    true = np.array([0.0123, 0.5, 1e-6, 0.0, 2e-9, radii.R_MAX, 0.9999])
    true[3] = -1.0  # fails even at 0: a tie
    n = len(true)
    x = np.zeros((n, cartpole.obs_dim), np.float32)
    x[:, 0] = np.arange(n)
    stub_holds(monkeypatch, true)
    r = radii.certified_radii(cartpole, x, np.ones(cartpole.obs_dim)).radius
    assert r[3] == 0.0 and r[5] == radii.R_MAX
    for i in (0, 1, 2, 4, 6):
        assert r[i] <= true[i] < r[i] * (1 + radii.TOL) * (1 + 1e-12), (i, r[i], true[i])


def test_holding_at_0_but_not_at_the_first_step_is_radius_0(cartpole, monkeypatch):
    true = np.array([0.0, 5e-10])  # holds at r = 0 exactly, not at 1e-9
    x = np.zeros((2, cartpole.obs_dim), np.float32)
    x[:, 0] = [0, 1]
    stub_holds(monkeypatch, true)
    assert list(radii.certified_radii(cartpole, x, np.ones(cartpole.obs_dim)).radius) == [0.0, 0.0]


def test_every_chunk_is_computed(cartpole, monkeypatch):
    n = 2 * radii.CHUNK + 7
    true = np.linspace(0.001, 0.9, n)
    x = np.zeros((n, cartpole.obs_dim), np.float32)
    x[:, 0] = np.arange(n)
    stub_holds(monkeypatch, true)
    r = radii.certified_radii(cartpole, x, np.ones(cartpole.obs_dim)).radius
    assert np.all(r <= true) and np.all(true < r * (1 + radii.TOL) * (1 + 1e-12))


def test_float64_observations_are_their_float32_ones(cartpole):
    rng = np.random.default_rng(0)
    lo, hi = cartpole.ranges.min.astype(np.float64), cartpole.ranges.max.astype(np.float64)
    x = rng.uniform(lo, hi, (8, cartpole.obs_dim)) + 1e-9  # not float32 values
    w = radii.training_widths(cartpole)
    a, b = radii.certified_radii(cartpole, x, w), radii.certified_radii(cartpole, x.astype(np.float32), w)
    assert np.array_equal(a.radius, b.radius) and np.array_equal(a.k, b.k)


def test_one_sub_policy_is_the_whole_range_and_two_are_computed(tmp_path):
    x = np.random.default_rng(1).standard_normal((5, 5)).astype(np.float32)
    w = np.full(5, 2.0)
    one = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "1.pt", obs_dim=5, act_dim=1,
                                                                 num_subpolicies=1, gate_hidden=(8,), seed=1)))
    r = radii.certified_radii(one, x, w)
    assert np.array_equal(r.radius, np.full(5, radii.R_MAX)) and not r.k.any() and np.array_equal(r.width, w)
    two = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "2.pt", obs_dim=5, act_dim=1,
                                                                 num_subpolicies=2, gate_hidden=(8,), seed=1)))
    r2 = radii.certified_radii(two, x, w)
    assert np.all(r2.radius < radii.R_MAX) and np.all(r2.radius >= 0)
    # sub-policy 1 lifted by 1000 over 0: it wins over the whole range, radius R_MAX exactly
    last = two.gate[-1]
    b = last.bias.copy()
    b[1] += np.float32(1000.0)
    lifted = dataclasses.replace(two, gate=(*two.gate[:-1], DenseLayer(last.weight, b)))
    r3 = radii.certified_radii(lifted, x, w)
    assert np.array_equal(r3.radius, np.full(5, radii.R_MAX)) and np.all(r3.k == 1)


def test_the_summary_counts_strictly_above_its_lines():
    empty = radii.Radii(np.zeros(0), np.zeros(0, int), np.ones(2))
    assert empty.summary() == {"observations": 0}
    r = radii.Radii(np.array([1e-3, 1e-2, 0.5, 0.0]), np.zeros(4, int), np.ones(2))
    s = r.summary()
    assert (s["observations"], s["min"], s["above_0.1%"], s["above_1%"]) == (4, 0.0, 0.5, 0.25)
    assert s["p50"] == float(np.percentile(r.radius, 50)) and s["p1"] == float(np.percentile(r.radius, 1))
