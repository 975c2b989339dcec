"""Deterministic resume (issue 14, part 2): a run killed with SIGKILL after a snapshot and
resumed, twice, writes the checkpoint an uninterrupted run writes, byte for byte; and a
snapshot that leaves out one piece of state (planted here) does not.

Real dm_control cartpole, the real trainer; tiny networks so that 3,000 steps stay cheap. Every
run records the command it began with, so each runs in its own folder with the same relative
``-o m.pt``.
"""

from __future__ import annotations

import json
import os
import random
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hcexport.cli import main
from hcexport.formats import snapshot
from hcexport.learn import state as learn_state
from hcexport.learn import train as train_module
from hcexport.learn.config import TrainConfig

STEPS = 3000
ARGS = ["train", "--env", "cartpole_swingup", "--subpolicies", "3", "--steps", str(STEPS), "--seed", "2",
        "--seed-steps", "500", "--eval-every", "1000", "--eval-episodes", "1", "--final-eval-episodes", "2",
        "--batch-size", "16", "--gate-hidden", "8", "--critic-hidden", "16,16", "--logstd-hidden", "8",
        "--snapshot-every", "500", "-o", "m.pt"]
"""Not --quiet: these tests follow the run's snapshot lines (a --quiet run prints nothing)."""
COMMAND = "hcexport " + shlex.join(ARGS)  # what the CLI records for ARGS
TIMING = ("elapsed_s", "updates_per_s", "steps_per_s")  # measured, so never the same twice


def config() -> TrainConfig:
    return TrainConfig(env="cartpole_swingup", subpolicies=3, steps=STEPS, seed=2, seed_steps=500, eval_every=1000,
                       eval_episodes=1, final_eval_episodes=2, batch_size=16, gate_hidden=[8], critic_hidden=[16, 16],
                       logstd_hidden=[8], snapshot_every=500)


def rows(folder: Path) -> list[dict]:
    lines = (folder / "m.train.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING} for line in lines]


def main_in(folder: Path, argv: list[str]) -> int:
    """hcexport's main(argv) run in ``folder`` (the runs record -o m.pt relative to it), then back."""
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        return main(argv)
    finally:
        os.chdir(cwd)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("uninterrupted")
    assert main_in(folder, ARGS) == 0
    return folder


def _start(folder: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "hcexport", *ARGS, *extra], cwd=folder, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _kill_after_a_snapshot(proc: subprocess.Popen, rng: random.Random) -> list[str]:
    """Read the run's lines until it reports a snapshot, then SIGKILL it a random moment later."""
    seen: list[str] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        seen.append(line.rstrip())
        if ": snapshot m.snapshot.pt" in line:
            break
    else:
        pytest.fail(f"the run ended without writing a snapshot: {seen[-5:]}")
    time.sleep(rng.uniform(0.0, 0.6))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL, f"the run finished before it was killed: {seen[-3:]}"
    return seen


def test_killed_twice_and_resumed_gives_the_uninterrupted_checkpoint(uninterrupted, tmp_path, capsys):
    rng = random.Random()
    _kill_after_a_snapshot(_start(tmp_path), rng)
    first = snapshot.read(tmp_path / "m.snapshot.pt")["step"]
    assert 500 <= first < STEPS
    seen = _kill_after_a_snapshot(_start(tmp_path, "--resume"), rng)  # the resumed run, killed again
    assert f"resumed m.snapshot.pt at step {first} ({first} transitions in the replay buffer)" in seen[0]
    second = snapshot.read(tmp_path / "m.snapshot.pt")["step"]
    assert first < second < STEPS
    assert main_in(tmp_path, [*ARGS, "--resume"]) == 0
    assert f"resumed m.snapshot.pt at step {second}" in capsys.readouterr().out
    assert (tmp_path / "m.pt").read_bytes() == (uninterrupted / "m.pt").read_bytes(), (first, second)
    assert rows(tmp_path) == rows(uninterrupted)
    assert [r["step"] for r in rows(tmp_path)] == [1000, 2000, 3000]


@pytest.fixture(scope="module")
def crashed(tmp_path_factory) -> Path:
    """The same run stopped in-process at step 1600: its snapshot is of step 1500, before an
    episode boundary (step 2000), so the task's random state is used after resuming."""
    folder = tmp_path_factory.mktemp("crashed")

    def stop(step: int, row: object) -> None:
        if step == 1600:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_module.train(config(), folder / "m.pt", command=COMMAND, progress=stop)
    assert snapshot.read(folder / "m.snapshot.pt")["step"] == 1500
    return folder


def _resume_copy(crashed: Path, folder: Path) -> bytes:
    (folder / "m.snapshot.pt").write_bytes((crashed / "m.snapshot.pt").read_bytes())
    train_module.train(config(), folder / "m.pt", resume=True)
    return (folder / "m.pt").read_bytes()


def test_resuming_after_a_crash_gives_the_uninterrupted_checkpoint(uninterrupted, crashed, tmp_path):
    assert _resume_copy(crashed, tmp_path) == (uninterrupted / "m.pt").read_bytes()


def _without_torch_rng(monkeypatch):
    monkeypatch.setattr(learn_state.torch, "set_rng_state", lambda state: None)


def _without_task_random(monkeypatch):
    real = learn_state.restore_env

    def restore_env(env, state):
        keep = env.task.random.get_state()
        real(env, state)
        env.task.random.set_state(keep)

    monkeypatch.setattr(learn_state, "restore_env", restore_env)


@pytest.mark.parametrize("plant", [_without_torch_rng, _without_task_random])
def test_a_snapshot_missing_one_piece_of_state_is_caught(plant, uninterrupted, crashed, tmp_path, monkeypatch):
    plant(monkeypatch)
    assert _resume_copy(crashed, tmp_path) != (uninterrupted / "m.pt").read_bytes(), plant.__name__


def test_resume_refusals_exit_2_and_write_nothing(crashed, tmp_path, capsys):
    base = ["train", "--steps", str(STEPS), "--quiet", "-o", str(tmp_path / "m.pt")]
    assert main([*base, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "m.snapshot.pt" in err and "no such file" in err and len(err.splitlines()) == 1
    assert not list(tmp_path.iterdir())

    good = (crashed / "m.snapshot.pt").read_bytes()
    for name, data in [("truncated", good[: len(good) // 2]), ("empty", b""),
                       ("flipped", good[:2000] + bytes([good[2000] ^ 0xFF]) + good[2001:])]:
        snap = tmp_path / "m.snapshot.pt"
        snap.write_bytes(data)
        assert main([*base, "--resume"]) == 2, name
        err = capsys.readouterr().err.strip()
        assert str(snap) in err and len(err.splitlines()) == 1, (name, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.snapshot.pt"], name
        assert snap.read_bytes() == data  # a refused snapshot is left as it was

    (tmp_path / "m.snapshot.pt").write_bytes(good)  # a good snapshot, but of another run's flags
    assert main([*base, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--env" not in err and "is of a run with --subpolicies 3; this command has 8" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.snapshot.pt"]


# -- extending a finished run (issue 29, item 5) ------------------------------------------------

SHORT = 2000  # a finished run of the same flags with --steps 2000, extended to STEPS


def _payload(path: Path) -> dict:
    import torch

    return torch.load(path, weights_only=True)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("finished")
    short = [a if a != str(STEPS) else str(SHORT) for a in ARGS]
    assert main_in(folder, short) == 0
    data = snapshot.read(folder / "m.snapshot.pt")
    assert data["step"] == SHORT and data["history"][-1]["step"] == SHORT  # its last step, after the final eval
    assert len(data["history"][-1]["returns"]) == 2  # final_eval_episodes
    return folder


def test_extending_a_finished_run_gives_the_larger_runs_tensors_and_log(uninterrupted, finished, tmp_path, capsys):
    """--resume --steps 3000 of a finished 2000-step run: every tensor, the evaluation, the ranges and
    the config are the 3000-step run's, bit for bit; the log's rows too (the final evaluation at 2000,
    of final_eval_episodes, is made again with eval_episodes, as the 3000-step run made it); only
    training.command differs (the extending command, --resume in it)."""
    for name in ("m.pt", "m.snapshot.pt", "m.train.jsonl", "m.command.txt"):
        (tmp_path / name).write_bytes((finished / name).read_bytes())
    assert main_in(tmp_path, [*ARGS, "--resume"]) == 0
    out = capsys.readouterr().out
    assert f"resumed m.snapshot.pt at step {SHORT} ({SHORT} transitions in the replay buffer, extending --steps " \
           f"{SHORT} to {STEPS})" in out
    got, want = _payload(tmp_path / "m.pt"), _payload(uninterrupted / "m.pt")
    assert set(got["actor"]) == set(want["actor"])
    for k in want["actor"]:
        assert got["actor"][k].numpy().tobytes() == want["actor"][k].numpy().tobytes(), k
    assert got["evaluation"] == want["evaluation"]
    assert {k: v for k, v in got["training"].items() if k != "command"} == \
           {k: v for k, v in want["training"].items() if k != "command"}
    assert got["training"]["command"] == COMMAND + " --resume" != want["training"]["command"]
    assert rows(tmp_path) == rows(uninterrupted)
    assert (tmp_path / "m.command.txt").read_text().splitlines() == [
        COMMAND.replace(str(STEPS), str(SHORT)), COMMAND + " --resume"]


def test_a_run_is_not_shortened(finished, tmp_path, capsys):
    (tmp_path / "m.snapshot.pt").write_bytes((finished / "m.snapshot.pt").read_bytes())
    shorter = [a if a != str(STEPS) else "1500" for a in ARGS]
    assert main_in(tmp_path, [*shorter, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is of a run with --steps 2000; this command has 1500: a run can be " \
                                           "extended (a larger --steps), not shortened" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.snapshot.pt"]


def _dag(levels: int) -> list:
    """[L, L], L = [L', L'], ...: levels + 1 distinct lists, 3 * 2^levels - 1 values once expanded."""
    node: list = [0.0]
    for _ in range(levels):
        node = [node, node]
    return node


def _twice(node: list) -> list:
    return [[node], node]


def _cycle() -> list:
    loop: list = []
    loop.append(loop)
    return loop


@pytest.mark.parametrize("history, says", [
    (_dag(22), "step is a dict of 0"),  # 12.6M values: under the bound, so the next check speaks
    (_dag(23), "history holds more than 16,777,216 values once its shared parts are counted"),  # 25.2M
    (_twice(_dag(22)), "history holds more than 16,777,216"),  # 25.2M: one list of 12.6M, in two places
    (_cycle(), r"history holds itself \(a cyclic structure\)"),
])
def test_the_snapshot_walk_counts_a_shared_container_where_it_appears(history, says, tmp_path, monkeypatch):
    """formats/snapshot's own walk (N6), whatever the checkpoint reader below it bounds: a
    payload as torch.load returns it, read_plain stood in for. It walks each list once."""
    data = {**{k: {} for k in snapshot.TOP_KEYS}, "format": snapshot.FORMAT, "history": history}
    monkeypatch.setattr(snapshot.checkpoint, "read_plain", lambda path, limit: (data, ""))
    (tmp_path / "m.snapshot.pt").write_bytes(b"")
    with pytest.raises(snapshot.BadSnapshot, match=says):
        snapshot.read(tmp_path / "m.snapshot.pt")
