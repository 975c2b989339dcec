"""A short real training run writes a checkpoint that loads, with its logs beside it."""

import json

from hcexport.cli import main
from hcexport.formats import checkpoint


def test_short_training_run_writes_a_loadable_checkpoint(tmp_path):
    out = tmp_path / "m.pt"
    rc = main(["train", "--env", "cartpole_swingup", "--subpolicies", "4", "--steps", "400", "--seed", "1",
               "--seed-steps", "200", "--eval-every", "200", "--eval-episodes", "1", "--batch-size", "32",
               "--gate-hidden", "16,16", "--critic-hidden", "32,32", "--logstd-hidden", "32", "--quiet",
               "-o", str(out)])
    assert rc == 0
    ckpt = checkpoint.load(out)
    assert ckpt.arch.num_subpolicies == 4 and ckpt.arch.gate_hidden == (16, 16)
    assert ckpt.training["seed"] == 1 and ckpt.training["steps"] == 400
    assert len(ckpt.evaluation["returns"]) == 10  # the final evaluation: task seeds 0-9
    assert ckpt.task.feature_names[0] == "cart_position"
    # the ranges of the 400 transitions' observations (each one and the one after it)
    r = ckpt.ranges
    assert r is not None and r.source == "replay" and r.count == 800 and r.size == 5
    assert (r.min <= r.p0_1).all() and (r.p0_1 <= r.p99_9).all() and (r.p99_9 <= r.max).all()
    assert -1.0 <= r.min[1] < r.max[1] <= 1.0 and r.min[3] < 0.0 < r.max[3]  # pole cos; cart velocity
    assert checkpoint.RANGES_KEY not in checkpoint.to_policy(ckpt).provenance["training"]
    rows = [json.loads(line) for line in (tmp_path / "m.train.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [200, 400]
    assert all(sum(r["subpolicy_usage"]) == 1000 * len(r["returns"]) for r in rows)
    assert (tmp_path / "m.curve.png").stat().st_size > 1000
    assert "hcexport train" in (tmp_path / "m.command.txt").read_text()


def test_bad_training_arguments_exit_2(tmp_path, capsys):
    assert main(["train", "--env", "cartpole_swingupp", "-o", str(tmp_path / "m.pt")]) == 2
    assert "did you mean cartpole_swingup" in capsys.readouterr().err
    assert main(["train", "--subpolicies", "0", "-o", str(tmp_path / "m.pt")]) == 2
    assert main(["train", "-o", str(tmp_path / "nowhere" / "m.pt")]) == 2
    assert not list(tmp_path.iterdir())


def test_every_config_field_has_a_validation_rule(monkeypatch):
    """A field added to TrainConfig without a rule in train._validate fails loudly (planted here)."""
    import dataclasses

    import pytest

    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig

    train_module._validate(TrainConfig())  # the defaults pass
    Planted = dataclasses.make_dataclass("Planted", [("new_knob", float, 1.0)], bases=(TrainConfig,))
    monkeypatch.setattr(train_module, "TrainConfig", Planted)
    with pytest.raises(AssertionError, match="new_knob"):
        train_module._validate(Planted())
