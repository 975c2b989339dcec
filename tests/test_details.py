"""The details a researcher meets first (issue 32): no private paths in shared files, quiet
means quiet, one line for a bad flag, the wrong task named, one default per option, readable
small coefficients, the pendulum's phase portrait and TensorBoard logs."""

from __future__ import annotations

import os
import shlex

import pytest

from hcexport.cli import main
from hcexport.formats import checkpoint
from hcexport.provenance import shareable_command

TINY = ["train", "--env", "pendulum_swingup", "--subpolicies", "2", "--steps", "60", "--seed", "1",
        "--seed-steps", "40", "--eval-every", "60", "--eval-episodes", "1", "--final-eval-episodes", "1",
        "--batch-size", "8", "--gate-hidden", "4", "--critic-hidden", "8", "--logstd-hidden", "4"]
"""The smallest real training run: 60 steps, one evaluation episode."""


def test_the_recorded_command_and_the_card_hold_no_absolute_path(tmp_path, monkeypatch):
    from hcexport.commands.explain import run as explain

    work = tmp_path / "work"
    (work / "runs").mkdir(parents=True)
    monkeypatch.chdir(work)
    out = work / "runs" / "m.pt"
    assert main([*TINY, "--quiet", "-o", str(out)]) == 0
    recorded = checkpoint.load(out).training["command"]
    assert recorded == "hcexport " + shlex.join([*TINY, "--quiet", "-o", "runs/m.pt"])
    assert (work / "runs" / "m.command.txt").read_text() == recorded + "\n"
    explain.run(out, work / "card", episodes=1, max_steps=20)
    html = (work / "card" / "card.html").read_text("utf-8")
    assert shlex.join(["-o", "runs/m.pt"]) in html
    assert str(tmp_path) not in html and os.path.realpath(tmp_path) not in html


def test_a_path_outside_the_working_folder_is_recorded_by_its_name(tmp_path):
    here = tmp_path / "here"
    assert shareable_command("hcexport train -o /elsewhere/me/m.pt --output=/x/y/n.pt", here) == \
        "hcexport train -o m.pt --output=n.pt"
    assert shareable_command(f"hcexport train -o {here}/a/m.pt", here) == "hcexport train -o a/m.pt"
    assert shareable_command("hcexport train -o m.pt --steps 5", here) == "hcexport train -o m.pt --steps 5"


@pytest.mark.parametrize("flags", [["--steps", "-5"], ["--batch-size", "0"], ["--resume"]],
                         ids=["steps-negative", "batch-size-0", "resume-without-snapshot"])
def test_a_refused_run_prints_one_line_in_all(flags, tmp_path, capfd):
    capfd.readouterr()
    assert main(["train", *flags, "-o", str(tmp_path / "m.pt")]) == 2
    out, err = capfd.readouterr()
    assert out == "" and len(err.splitlines()) == 1, (out, err)


def _parsers(parser):
    """Every parser under ``parser``: each subcommand's, and theirs (import torch, import arrays)."""
    import argparse

    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_no_help_prints_two_defaults_for_one_option():
    from hcexport.cli import build_parser

    twice = []
    for parser in _parsers(build_parser()):
        formatter = parser._get_formatter()
        for action in parser._actions:
            if action.help and action.help != "==SUPPRESS==":
                text = formatter._expand_help(action)
                if text.count("default:") > 1:  # "(default: X)", "; default: X"
                    twice.append(f"{parser.prog} {'/'.join(action.option_strings) or action.dest}: {text}")
    assert not twice, "\n".join(twice)
    verify = next(p for p in _parsers(build_parser()) if p.prog == "hcexport verify").format_help()
    assert "(default: the controller bundled for ENV)" in verify and "(default: None)" not in verify


def test_small_coefficients_never_read_as_zero_in_the_heatmap(tmp_path, monkeypatch):
    """Coefficients all below 0.05 (about 1e-2, some 1e-4): every cell label the heatmap gives
    matplotlib is non-zero where the coefficient is, and within 0.5 % of it."""
    import numpy as np

    from hcexport.commands.explain import plots

    rng = np.random.default_rng(0)
    coef = (rng.uniform(-0.049, 0.049, (3, 1, 5)) * np.array([1, 1, 1, 0.01, 1])).astype(np.float32)
    assert np.abs(coef).max() < 0.05 and np.all(coef != 0)
    drawn = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: drawn.append(fig))
    plots.coefficients_heatmap(tmp_path / "c.png", coef, np.zeros(1, np.float32), [f"f{i}" for i in range(5)],
                               ["a"], np.full(3, 1 / 3))
    texts = [t.get_text() for ax in drawn[0].axes for t in ax.texts]
    assert len(texts) == coef.size
    values = np.array([float(t) for t in texts])
    assert np.all(values != 0), texts
    assert np.allclose(values, coef[:, 0, :].T.ravel(), rtol=5e-3, atol=0), texts


def test_the_pendulum_gets_its_phase_portrait(tmp_path, monkeypatch):
    """pendulum_swingup has one cos/sin pair (orientation[0], [1]) and one angular velocity
    (velocity[0], rad/s): the states picture is its angle/velocity portrait, not a PCA."""
    import numpy as np

    from hcexport.commands.explain import plots
    from hcexport.commands.explain import run as explain

    from factories import random_checkpoint

    model = random_checkpoint(tmp_path / "p.pt", obs_dim=3, act_dim=1, num_subpolicies=3, gate_hidden=(8,), seed=4,
                              env="pendulum_swingup")
    drawn = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (drawn.append((path.name, fig)), save(fig, path)))
    summary = explain.run(model, tmp_path / "out", episodes=1, max_steps=50)
    figure = summary["figures"]["states.png"]
    assert figure["mode"] == "phase" and figure["panels"] == 1, figure
    (ax,) = dict(drawn)["states.png"].axes[:1]
    assert "angle atan2(sin, cos)" in ax.get_xlabel() and ax.get_ylabel() == "velocity[0] [rad/s]"
    assert "0 (up)" in [t.get_text() for t in ax.get_xticklabels()]
    obs = np.load(tmp_path / "out" / "episodes.npz")["obs_0"]
    x = ax.collections[0].get_offsets()
    assert np.allclose(x[:, 0], np.arctan2(obs[:, 1], obs[:, 0])) and np.allclose(x[:, 1], obs[:, 2])


def test_tensorboard_event_files_hold_the_scalars_and_the_usage_histogram(tmp_path):
    import json

    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    argv = [*TINY, "--eval-every", "30", "--quiet", "--tensorboard", str(tmp_path / "tb"), "-o", str(tmp_path / "m.pt")]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (tmp_path / "m.train.jsonl").read_text().splitlines()]
    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"histograms": 0, "scalars": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    assert {"eval/mean_return", "eval/std_return", "train/critic_loss", "train/actor_loss", "train/alpha",
            "train/assignment_entropy"} <= scalars, scalars
    assert [(e.step, e.value) for e in acc.Scalars("eval/mean_return")] == \
        [(r["step"], pytest.approx(r["mean_return"], rel=1e-6)) for r in rows]
    assert [e.step for e in acc.Scalars("train/alpha")] == [60]  # the updates begin after 40 seed steps
    hist = acc.Histograms("eval/subpolicy_usage")
    assert [h.step for h in hist] == [30, 60]
    assert [list(h.histogram_value.bucket) for h in hist] == [r["subpolicy_usage"] for r in rows]


def test_quiet_prints_nothing_on_success(tmp_path, capfd):
    """train --quiet on success writes nothing to stdout or stderr: no bar, no log line per
    evaluation or snapshot, no summary (before: rich log lines with a source location, then
    plain snapshot lines)."""
    capfd.readouterr()
    assert main([*TINY, "--eval-every", "30", "--quiet", "-o", str(tmp_path / "m.pt")]) == 0
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")
    assert (tmp_path / "m.pt").is_file() and (tmp_path / "m.snapshot.pt").is_file()


def test_firmware_and_distill_record_no_private_folder(tmp_path, monkeypatch):
    """Every command that records its command line (the firmware project's README, the distilled
    checkpoint's provenance, which the card shows) records it shareable: an absolute path under
    the working folder relative to it, any other its file name (before: as typed, absolute)."""
    import json

    from hcexport.formats import checkpoint

    from factories import random_checkpoint

    monkeypatch.chdir(tmp_path)
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=7)
    assert main(["compile", str(model), "-o", str(tmp_path / "art")]) == 0
    assert main(["firmware", str(tmp_path / "art"), "--board", "mps2-an386", "-o", str(tmp_path / "fw")]) == 0
    readme = (tmp_path / "fw" / "README.md").read_text()
    assert "firmware art --board mps2-an386 -o fw" in readme and str(tmp_path) not in readme
    assert main(["distill", str(model), "--max-depth", "2", "--iterations", "1", "--episodes", "1",
                 "--select-episodes", "1", "--eval-episodes", "1", "--max-steps", "5", "--quiet",
                 "-o", str(tmp_path / "tree.pt")]) == 0
    recorded = json.dumps(checkpoint.load(tmp_path / "tree.pt").tree_info)
    assert "distill m.pt" in recorded and str(tmp_path) not in recorded
