"""`train`'s outputs under hostile conditions that end in exit 0 or need a second writer
(issue 24, N8, N9, N10); the refusals are tests/hostile/cases_train.py.

N8: two runs into one -o both ran, their log rows interleaved and the files were whichever
wrote last; now the run holds MODEL.lock and a second one exits 2 naming the first's pid. The
tests hold the lock themselves (in this process, in a child process), so nothing depends on
timing. N9: train wrote through symbolic links planted as its side files; now every one is
written whole to a temporary file and renamed over the name. N10: resuming a snapshot whose
step is --steps exited 0 and wrote no checkpoint; now it makes the final evaluation and writes
the checkpoint an uninterrupted run writes, byte for byte.
"""

from __future__ import annotations

import io
import json
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cases import ENV
from cases_train import edited, flags

from hcexport.cli import main
from hcexport.errors import BadInput
from hcexport.formats import lock
from hcexport.learn import train as train_module
from hcexport.learn.config import TrainConfig

SIDE = ("train.jsonl", "command.txt", "curve.png", "snapshot.pt")
TIMING = ("elapsed_s", "updates_per_s", "steps_per_s")


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or re.search(r"\.(tmp|partial)$", p.name))


def _link_all(folder: Path, tag: str) -> dict[Path, bytes]:
    """A symbolic link to a file of someone else's under every side file's name."""
    victims = {}
    for name in SIDE:
        victim = folder / f"victim-{tag}.{name}"
        victim.write_text(f"{name}: not train's to write")
        (folder / f"m.{name}").unlink(missing_ok=True)
        os.symlink(victim, folder / f"m.{name}")
        victims[victim] = victim.read_bytes()
    return victims


def test_links_planted_as_side_files_are_replaced_never_written_through(tmp_path):
    """Links planted before the run (its first writes: the log emptied, the command, the stale
    snapshot removed) and again after its first step (every later write: the log at each
    evaluation, the snapshot, the checkpoint, the curve), and a hard link as the checkpoint."""
    victims = _link_all(tmp_path, "before")
    victim = tmp_path / "victim.pt"
    victim.write_text("a checkpoint of someone else's")
    os.link(victim, tmp_path / "m.pt")
    victims[victim] = victim.read_bytes()

    def plant(step: int, row: object) -> None:
        if step == 1:
            victims.update(_link_all(tmp_path, "during"))

    cfg = TrainConfig(env=ENV, subpolicies=2, steps=20, seed_steps=10, eval_every=10, eval_episodes=1,
                      final_eval_episodes=1, batch_size=4, gate_hidden=[4], critic_hidden=[4], logstd_hidden=[4],
                      snapshot_every=10, kernels="torch")
    train_module.train(cfg, tmp_path / "m.pt", command="hcexport train ...", progress=plant)
    for victim, data in victims.items():
        assert victim.read_bytes() == data, f"{victim.name} was written through a link"
    for name in (*SIDE, "pt"):
        side = tmp_path / f"m.{name}"
        if name == "command.txt":  # written once, before the second links: the link stays, unread
            assert side.is_symlink()
            continue
        assert side.is_file() and not side.is_symlink() and side.stat().st_nlink == 1, name
    rows = [json.loads(line) for line in (tmp_path / "m.train.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20]
    assert (tmp_path / "m.curve.png").read_bytes().startswith(b"\x89PNG")
    assert not (tmp_path / "m.lock").exists() and not _leftovers(tmp_path)


def _planted(folder: Path) -> dict[Path, bytes]:
    files = {folder / "m.train.jsonl": b'{"step": 10}\n', folder / "m.snapshot.pt": b"an earlier run's state",
             folder / "m.command.txt": b"hcexport train ...\n"}
    for p, data in files.items():
        p.write_bytes(data)
    return files


@pytest.mark.parametrize("resume", [False, True])
def test_a_second_run_into_a_held_output_exits_2_naming_the_holder(resume, tmp_path, capfd):
    files = _planted(tmp_path)
    out = tmp_path / "m.pt"
    held = lock.acquire(out)
    try:
        capfd.readouterr()
        assert main(["train", *flags(), "-o", str(out), *(["--resume"] if resume else [])]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert err == [f"hcexport train: error: output {str(out)!r} is being written by another hcexport train "
                       f"(pid {os.getpid()}); wait for it or choose another -o"]
        assert {p: p.read_bytes() for p in files} == files, "the refused run wrote before it held the lock"
        assert not out.exists()
    finally:
        held.release()
    assert not (tmp_path / "m.lock").exists() and not _leftovers(tmp_path)


HOLDER = """
import sys
from pathlib import Path
from hcexport.formats import lock
held = lock.acquire(Path(sys.argv[1]))
print("held", flush=True)
sys.stdin.read()
"""


def test_another_process_s_lock_refuses_and_dies_with_it(tmp_path, capfd):
    out = tmp_path / "m.pt"
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout is not None and child.stdout.readline() == "held\n"
        capfd.readouterr()
        assert main(["train", *flags(), "-o", str(out)]) == 2
        err = capfd.readouterr().err
        assert f"is being written by another hcexport train (pid {child.pid})" in err and len(err.splitlines()) == 1
        child.send_signal(signal.SIGKILL)  # a run killed while it holds the lock
        child.wait(timeout=60)
    finally:
        child.kill()
        child.wait(timeout=60)
        for stream in (child.stdin, child.stdout):
            if stream is not None:
                stream.close()
    assert (tmp_path / "m.lock").read_text() == f"{child.pid}\n"  # its file stays, its lock went with it
    held = lock.acquire(out)
    assert (tmp_path / "m.lock").read_text() == f"{os.getpid()}\n"
    held.release()
    assert not (tmp_path / "m.lock").exists()


def test_a_lock_released_while_it_is_opened_is_taken_again_under_its_name(tmp_path, monkeypatch):
    """The holder removes the file as it releases it; a waiter that opened the old file just
    before then holds a lock no other process can see. It must notice and take the new one."""
    out = tmp_path / "m.pt"
    first = lock.acquire(out)
    real = lock.fcntl.flock

    def flock(fd: int, op: int) -> None:
        first.release()  # between the second one's open and its flock, the first ends
        return real(fd, op)

    monkeypatch.setattr(lock.fcntl, "flock", flock)
    second = lock.acquire(out)
    monkeypatch.setattr(lock.fcntl, "flock", real)
    try:
        with pytest.raises(BadInput, match=rf"another hcexport train \(pid {os.getpid()}\)"):
            lock.acquire(out)  # a third one sees the second's lock under the name
    finally:
        second.release()
    assert not (tmp_path / "m.lock").exists()


def test_a_snapshot_of_the_last_step_writes_its_checkpoint(tmp_path, monkeypatch, capfd):
    """The cached snapshot is of step 20; as a snapshot of a 20-step run (its config and command
    those of the run below), resuming it makes the final evaluation and writes the checkpoint
    the uninterrupted 20-step run writes (N10: it exited 0 and wrote none)."""
    argv = ["train", *(f for f in flags(steps=20) if f != "--quiet"), "-o", "m.pt"]  # its "resumed" line
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    whole.mkdir()
    resumed.mkdir()
    monkeypatch.chdir(whole)
    assert main(argv) == 0

    def last_step(data: dict) -> None:
        data["config"]["steps"] = 20
        data["command"] = "hcexport " + shlex.join(argv)

    (resumed / "m.snapshot.pt").write_bytes(edited(last_step))
    monkeypatch.chdir(resumed)
    capfd.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert "resumed m.snapshot.pt at step 20" in capfd.readouterr().out
    assert (resumed / "m.pt").read_bytes() == (whole / "m.pt").read_bytes()

    def rows(folder: Path) -> list[dict]:
        return [{k: v for k, v in json.loads(line).items() if k not in TIMING}
                for line in (folder / "m.train.jsonl").read_text().splitlines()]

    assert rows(resumed) == rows(whole) and [r["step"] for r in rows(resumed)] == [10, 20]
    assert (resumed / "m.curve.png").is_file()
    final = torch.load(io.BytesIO((resumed / "m.pt").read_bytes()), weights_only=True)
    assert final["training"]["steps"] == 20 and len(final["evaluation"]["returns"]) == 1
