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
    assert np.mean(returns) >= 750, returns
    assert np.mean(ckpt.evaluation["returns"]) >= 750 and ckpt.evaluation["seeds"] == list(range(10))
    assert (EXAMPLES / "cartpole_swingup_hc8.command.txt").read_text().startswith("hcexport train")
    assert (EXAMPLES / "cartpole_swingup_hc8.train.jsonl").stat().st_size > 0
    assert (EXAMPLES / "cartpole_swingup_hc8.curve.png").read_bytes()[:4] == b"\x89PNG"


def test_bundled_walker_has_six_actions_and_a_recorded_return():
    ckpt = checkpoint.load(EXAMPLES / "walker_walk_hc8.pt")
    assert ckpt.task.env == "walker_walk"
    assert (ckpt.arch.obs_dim, ckpt.arch.act_dim, ckpt.arch.num_subpolicies) == (24, 6, 8)
    assert len(ckpt.evaluation["returns"]) == 10
    assert ckpt.task.action_names[0] == "right_hip"
    assert (EXAMPLES / "walker_walk_hc8.command.txt").read_text().startswith("hcexport train")
