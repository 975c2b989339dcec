"""imitate --finetune-steps N (issue 30, item 3): after DAgger, hcexport's own SAC (learn/train)
from the imitated actor, with the imitation's record kept in the checkpoint.

Planted (in learn/train.SAC.__init__, seen failing here, restored): the init_actor not loaded
(SAC from a fresh actor) fails both tests: the actor at fine-tuning's start is not the imitated one.
"""

from __future__ import annotations

import numpy as np
import pytest

import hcexport
from hcexport.errors import BadInput
from hcexport.formats import checkpoint
from hcexport.learn import imitate as learn_imitate
from hcexport.learn.config import TrainConfig

ENV = "cartpole_swingup"
SHORT = dict(iterations=1, episodes=1, epochs=5, eval_episodes=1, max_steps=30, seed=3)


def teacher(x: np.ndarray) -> np.ndarray:
    return np.tanh(np.array([0.8, -1.2]) @ np.maximum(np.array([[0.0, 0.3, -1.2, 0.4, 0.6],
                                                                [-0.5, 0.0, 0.8, -0.3, 0.2]]) @ x, 0.0) - 0.1)[None]


def actor(path) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in checkpoint.load(path).actor.items()}


@pytest.fixture(scope="module")
def imitated(tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "imitated.pt"
    hcexport.imitate(teacher, env=ENV, subpolicies=2, out=out, **SHORT)
    return actor(out)


def test_finetuning_starts_from_the_imitated_actor(imitated, tmp_path):
    """N steps within fine-tuning's random seed steps make no SAC update: the checkpoint's actor is
    the imitated one bit for bit (the actor at step 0), and the checkpoint is train's, with the
    imitation's record beside its config."""
    out = tmp_path / "ft.pt"
    r = hcexport.imitate(teacher, env=ENV, subpolicies=2, out=out, finetune_steps=50, **SHORT)
    got = actor(out)
    assert set(got) == set(imitated)
    differ = [k for k in got if got[k].tobytes() != imitated[k].tobytes()]
    assert not differ, f"the fine-tuned actor at step 0 is not the imitated one: {differ}"
    ck = checkpoint.load(out)
    assert ck.training["steps"] == 50 and ck.training["config"]["steps"] == 50
    ft = ck.training["imitation"]["finetune"]
    assert ft["steps"] == 50 and ft["seed_steps"] == 50 and ft["init"] == "the imitated actor"
    assert ft["returns_before"] == ck.training["imitation"]["eval"]["student_returns"]
    assert r.report()["finetune"]["returns"] == ck.evaluation["returns"]
    assert (tmp_path / "ft.train.jsonl").is_file() and (tmp_path / "ft.snapshot.pt").is_file()


def test_finetuning_updates_move_the_imitated_actor_by_small_steps(imitated, tmp_path, monkeypatch):
    """20 SAC updates after 20 seed steps: the actor has changed, but by no more than Adam's 20
    steps of about lr each move it from the imitated weights. Measured (2026-12-24): 0.0061 (20 lr
    is 0.006); SAC from a fresh actor (the plant) ends 0.019 away, though that actor is the same
    seed's initialisation that imitation began from (5 epochs of fitting moved it that far)."""
    monkeypatch.setattr(learn_imitate, "FINETUNE_SEED_STEPS", 20)
    out = tmp_path / "ft.pt"
    hcexport.imitate(teacher, env=ENV, subpolicies=2, out=out, finetune_steps=40, **SHORT)
    got = actor(out)
    moved = max(float(np.abs(got[k] - imitated[k]).max()) for k in got if not k.startswith("logstd_net."))
    assert 0 < moved < 1.5 * 20 * TrainConfig().lr, moved


def test_finetune_steps_is_checked(tmp_path, monkeypatch):
    """Bad fine-tuning options are refused before any episode runs (train's rules too: its --seed
    range is narrower than imitate's); planted: train's rules left to fine-tuning's start (an
    episode ran)."""
    def no_episode(*a, **k):
        raise AssertionError("an episode ran before the options were checked")

    monkeypatch.setattr(learn_imitate, "rollout", no_episode)
    with pytest.raises(BadInput, match="--finetune-steps is -1"):
        hcexport.imitate(teacher, env=ENV, subpolicies=2, out=tmp_path / "s.pt", finetune_steps=-1)
    with pytest.raises(BadInput, match="ends in '.train.jsonl'"):
        hcexport.imitate(teacher, env=ENV, subpolicies=2, out=tmp_path / "s.train.jsonl", finetune_steps=5)
    with pytest.raises(BadInput, match="--seed is 4294967296, expected an integer 0 .. 4294967295"):
        hcexport.imitate(teacher, env=ENV, subpolicies=2, out=tmp_path / "s.pt", finetune_steps=5, seed=2**32)
    assert not list(tmp_path.iterdir())
