"""Gymnasium MuJoCo tasks (gym:ID) end to end: the adapter acts as Gymnasium's own environment
(seeds, observations, rewards, terminations, time limit), and hcexport train on
gym:InvertedPendulum-v5, then compile, verify and explain, pass; --resume of a Gymnasium run is
byte-identical to the uninterrupted run.

Small networks and 3,000 steps, so the whole file stays well under a minute on 2 cores.
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import gymnasium
import numpy as np
import pytest

from hcexport.cli import main
from hcexport.formats import checkpoint, snapshot
from hcexport.learn import train as train_module
from hcexport.learn.config import TrainConfig
from hcexport.sim import envs, gymtasks
from hcexport.sim.rollout import rollout, rollouts

ENV = "gym:InvertedPendulum-v5"
STEPS = 3000
ARGS = ["train", "--env", ENV, "--subpolicies", "3", "--steps", str(STEPS), "--seed", "1", "--seed-steps", "500",
        "--eval-every", "1500", "--eval-episodes", "2", "--final-eval-episodes", "3", "--batch-size", "32",
        "--gate-hidden", "16", "--critic-hidden", "32,32", "--logstd-hidden", "16", "--snapshot-every", "1000",
        "--quiet", "-o", "m.pt"]
COMMAND = "hcexport " + shlex.join(ARGS)


def config() -> TrainConfig:
    return TrainConfig(env=ENV, subpolicies=3, steps=STEPS, seed=1, seed_steps=500, eval_every=1500, eval_episodes=2,
                       final_eval_episodes=3, batch_size=32, gate_hidden=[16], critic_hidden=[32, 32],
                       logstd_hidden=[16], snapshot_every=1000)


@pytest.mark.parametrize("gid", ["InvertedPendulum-v5", "Hopper-v5"])
def test_an_episode_is_gymnasiums_own(gid):
    """Task seed s is Gymnasium's reset(seed=s); every step gives Gymnasium's observation, reward and
    termination, bit for bit, until the episode ends where Gymnasium's does."""
    ours = envs.load(f"gym:{gid}", seed=5)
    theirs = gymnasium.make(gid)
    rng = np.random.default_rng(0)
    ts = ours.reset()
    obs, _ = theirs.reset(seed=5)
    assert ts.observation["observation"].tobytes() == obs.tobytes()
    low, high = theirs.action_space.low, theirs.action_space.high
    for t in range(1000):
        a = rng.uniform(low, high)
        ts = ours.step(a)
        obs, r, term, trunc, _ = theirs.step(a)
        assert ts.observation["observation"].tobytes() == obs.tobytes(), t
        assert ts.reward == r, t
        assert ts.last() == (term or trunc) and envs.terminated(ts) == term, t
        if term or trunc:
            break
    assert ts.last()


def test_seeds_are_reproducible_and_rollouts_reseed():
    name = ENV
    push = lambda x: (np.array([0.5]), 0)  # noqa: E731  (a constant push: the pole falls, the episode terminates)
    a, b = rollout(name, 3, push, ("observation",)), rollout(name, 3, push, ("observation",))
    assert a.obs.tobytes() == b.obs.tobytes() and len(a.obs) < 1000  # terminated, not truncated
    both = rollouts(name, 3, [push, push], ("observation",))
    assert all(ep.obs.tobytes() == a.obs.tobytes() for ep in both)
    assert rollout(name, 4, push, ("observation",)).obs.tobytes() != a.obs.tobytes()
    env = envs.load(name, seed=3)
    first = env.reset().observation["observation"]
    second = env.reset().observation["observation"]  # the next episode draws its seed from RandomState(3)
    assert first.tobytes() == gymnasium.make("InvertedPendulum-v5").reset(seed=3)[0].tobytes()
    seed = int(np.random.RandomState(3).randint(0, gymtasks.SEED_DRAW))
    assert second.tobytes() == gymnasium.make("InvertedPendulum-v5").reset(seed=seed)[0].tobytes()


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("gym")
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        assert main(ARGS) == 0
    finally:
        os.chdir(cwd)
    return folder


def test_train_compile_verify_explain(trained, capsys):
    model = trained / "m.pt"
    ckpt = checkpoint.load(model)
    assert ckpt.task.env == ENV and ckpt.task.feature_names == ("slider_position", "hinge_angle", "slider_velocity",
                                                                "hinge_angular_velocity")
    assert ckpt.ranges is not None
    art = trained / "art"
    assert main(["compile", str(model), "-o", str(art)]) == 0
    out = capsys.readouterr().out
    assert "control period 0.04 s (2 physics step(s) of 0.02 s); gymnasium" in out
    assert main(["verify", "--env", ENV, "--model", str(model), "--artifact", str(art), "--episodes", "2", "--quiet",
                 "--json", str(trained / "v.json")]) == 0
    assert "PASS" in capsys.readouterr().out
    assert main(["explain", str(art), "-o", str(trained / "x"), "--episodes", "2"]) == 0
    assert (trained / "x" / "card.html").is_file()
    assert main(["evaluate", str(model), "--episodes", "2"]) == 0
    capsys.readouterr()


def test_terminated_transitions_are_not_bootstrapped(trained):
    """The replay buffer's not-done column is 0 exactly where the pendulum fell (a termination),
    and InvertedPendulum's random-action episodes fall many times in the seed steps."""
    import torch

    data = torch.load(trained / "m.snapshot.pt", weights_only=True)
    rows = data["replay"]["transitions"].numpy()
    not_done = rows[:, -1]
    assert set(np.unique(not_done).tolist()) == {0.0, 1.0}
    angle = rows[:, 4 + 1 + 1 + 1]  # next_obs's hinge angle: obs (4), action (1), reward (1), next_obs[1]
    fell = np.abs(angle) > 0.2
    assert np.array_equal(not_done == 0.0, fell)


@pytest.fixture(scope="module")
def crashed(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("gym_crashed")

    def stop(step: int, row: object) -> None:
        if step == 1700:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_module.train(config(), folder / "m.pt", command=COMMAND, progress=stop)
    assert snapshot.read(folder / "m.snapshot.pt")["step"] == 1000
    return folder


def _resume_copy(crashed: Path, folder: Path) -> bytes:
    (folder / "m.snapshot.pt").write_bytes((crashed / "m.snapshot.pt").read_bytes())
    train_module.train(config(), folder / "m.pt", resume=True)
    return (folder / "m.pt").read_bytes()


def test_resume_is_byte_identical(trained, crashed, tmp_path):
    assert _resume_copy(crashed, tmp_path) == (trained / "m.pt").read_bytes()


def test_resume_without_the_seed_draw_differs(trained, crashed, tmp_path, monkeypatch):
    """Planted: after a restore the next reset uses reset(seed=SEED) again, as a fresh task would."""
    monkeypatch.setattr(envs, "resumed", lambda env: None)
    assert _resume_copy(crashed, tmp_path) != (trained / "m.pt").read_bytes()


def test_the_shipped_controller_balances_as_the_docs_say():
    """examples/gym_inverted_pendulum_hc8.pt: 1000.0 on task seeds 0-9 (docs/training.md), deploying
    sub-policy 0 alone, with its command, log and curve beside it."""
    from hcexport.learn.train import evaluate
    from hcexport.resources import examples_dir

    ckpt = checkpoint.load(examples_dir() / "gym_inverted_pendulum_hc8.pt")
    assert ckpt.task.env == ENV and ckpt.arch.num_subpolicies == 8
    returns, counts = evaluate(checkpoint.build_actor(ckpt), ENV, list(range(10)), ckpt.task.observation_keys)
    assert returns == [1000.0] * 10 and counts.tolist() == [10000, 0, 0, 0, 0, 0, 0, 0]
    assert ckpt.evaluation["returns"] == [1000.0] * 10
    command = (examples_dir() / "gym_inverted_pendulum_hc8.command.txt").read_text().splitlines()
    assert [c.split(" --steps ")[1].split()[0] for c in command] == ["30000", "100000"] and command[1].endswith("--resume")
    assert (examples_dir() / "gym_inverted_pendulum_hc8.curve.png").read_bytes()[:4] == b"\x89PNG"
