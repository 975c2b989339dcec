"""The controllers shipped in examples/: they load, and the cartpole one solves its task."""

import numpy as np

from hcexport.formats import checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.learn.train import evaluate

from conftest import REPO

EXAMPLES = REPO / "examples"


def test_bundled_cartpole_solves_swingup():
    ckpt = checkpoint.load(EXAMPLES / "cartpole_swingup_hc8.pt")
    assert ckpt.task.env == "cartpole_swingup" and ckpt.arch.num_subpolicies == 8
    policy = to_policy(ckpt)
    assert 4 * policy.gate_parameter_count <= 64 * 1024  # all gate weights and biases in float32
    returns, counts = evaluate(checkpoint.build_actor(ckpt), "cartpole_swingup", list(range(10)),
                               ckpt.task.observation_keys)
    # the README's figures: 859.0 +- 0.3 over task seeds 0-9, usage of B1, B3, B4, B5, B7
    assert round(float(np.mean(returns)), 1) == 859.0 and round(float(np.std(returns)), 1) == 0.3, returns
    assert counts.tolist() == [0, 8486, 0, 277, 584, 356, 0, 297]
    assert np.mean(ckpt.evaluation["returns"]) >= 750 and ckpt.evaluation["seeds"] == list(range(10))
    assert (EXAMPLES / "cartpole_swingup_hc8.command.txt").read_text().startswith("hcexport train")
    assert (EXAMPLES / "cartpole_swingup_hc8.train.jsonl").stat().st_size > 0
    assert (EXAMPLES / "cartpole_swingup_hc8.curve.png").read_bytes()[:4] == b"\x89PNG"


def test_bundled_walker_walks_as_the_readme_says():
    ckpt = checkpoint.load(EXAMPLES / "walker_walk_hc8.pt")
    assert ckpt.task.env == "walker_walk"
    assert (ckpt.arch.obs_dim, ckpt.arch.act_dim, ckpt.arch.num_subpolicies) == (24, 6, 8)
    assert len(ckpt.evaluation["returns"]) == 10
    returns, counts = evaluate(checkpoint.build_actor(ckpt), "walker_walk", list(range(10)), ckpt.task.observation_keys)
    # The README's figures: 748.6 +- 48.4 over task seeds 0-9, all 8 sub-policies in use, as
    # measured where it was trained. MKL's float32 matmuls round otherwise on other processors,
    # and 1,000 steps of a walker amplify that: an AMD EPYC gives 747.5 +- 49.9 from the same
    # weights. A broken policy falls far outside (sub-policies 0 and 1 swapped: 52.2).
    assert abs(float(np.mean(returns)) - 748.6) <= 0.01 * 748.6 and abs(float(np.std(returns)) - 48.4) <= 5.0, returns
    assert (counts > 0).all()
    assert ckpt.task.action_names[0] == "right_hip"
    assert (EXAMPLES / "walker_walk_hc8.command.txt").read_text().startswith("hcexport train")


def test_the_sizes_the_readme_quotes_are_counted_by_hand():
    """MACs per step, weight bytes and scratch bytes of the bundled cartpole, from its shape
    alone (5 features, gate 5-64-64-8, 1 action), not from the code that computes them."""
    p = to_policy(checkpoint.load(EXAMPLES / "cartpole_swingup_hc8.pt"))
    assert (p.obs_dim, p.gate_hidden, p.num_subpolicies, p.act_dim) == (5, (64, 64), 8, 1)
    macs = 5 * 64 + 64 * 64 + 64 * 8 + 1 * 5  # three gate layers, then one sub-policy's 1 x 5 product
    gate_params = (5 * 64 + 64) + (64 * 64 + 64) + (64 * 8 + 8)
    # + coefficients, bias, low and high, and the training ranges' min and max of each feature
    weight_bytes = 4 * (gate_params + 8 * 1 * 5 + 1 + 2 * 1 + 2 * 5)
    assert (macs, weight_bytes, 2 * 4 * 64) == (4933, 20468, 512)
    assert (p.macs_per_step, p.weight_bytes, p.scratch_bytes) == (macs, weight_bytes, 512)
    assert 4 * gate_params == 20256  # "[64, 64], 20,256 B of float32" in the README's table
