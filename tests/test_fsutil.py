"""Atomic output folders: a race to a new output has one winner, --force swaps in one step,
and a run killed midway leaves either the old or the new folder, never none."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from hcexport.errors import BadInput
from hcexport.formats import fsutil


def _write(stage, text):
    (stage / "f.txt").write_text(text)


def test_a_new_output_appears_whole(tmp_path):
    with fsutil.atomic_dir(tmp_path / "out", force=False) as stage:
        _write(stage, "new")
    assert (tmp_path / "out" / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_output_created_meanwhile_is_not_replaced_without_force(tmp_path):
    """D14: the other run's output appeared after the check; without --force it is kept."""
    out = tmp_path / "out"
    with pytest.raises(BadInput, match="created by another process meanwhile"):
        with fsutil.atomic_dir(out, force=False) as stage:
            _write(stage, "mine")
            out.mkdir()
            (out / "f.txt").write_text("theirs")
    assert (out / "f.txt").read_text() == "theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_empty_folder_created_meanwhile_is_not_replaced_either(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(BadInput, match="meanwhile"):
        with fsutil.atomic_dir(out, force=False) as stage:
            _write(stage, "mine")
            out.mkdir()
    assert list(out.iterdir()) == []


def _race(args):
    out, i, barrier = args
    barrier.wait()
    try:
        with fsutil.atomic_dir(out, force=False) as stage:
            _write(stage, str(i))
        return i
    except BadInput:
        return None


@pytest.mark.parametrize("trial", range(10))
def test_two_processes_racing_to_one_output_have_one_winner(tmp_path, trial):
    ctx = multiprocessing.get_context("fork")
    out = tmp_path / "out"
    with ctx.Manager() as manager:
        barrier = manager.Barrier(2)
        with ctx.Pool(2) as pool:
            results = pool.map(_race, [(out, 0, barrier), (out, 1, barrier)])
    winners = [r for r in results if r is not None]
    assert len(winners) == 1
    assert (out / "f.txt").read_text() == str(winners[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_force_swaps_in_one_step(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "f.txt").write_text("old")
    calls = []
    real = fsutil._renameat2
    monkeypatch.setattr(fsutil, "_renameat2", lambda s, d, flags: calls.append(flags) or real(s, d, flags))
    monkeypatch.setattr(os, "rename", lambda *a: pytest.fail("two-rename fallback used where renameat2 works"))
    with fsutil.atomic_dir(out, force=True) as stage:
        _write(stage, "new")
    assert calls == [fsutil._RENAME_EXCHANGE]
    assert (out / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


CHILD = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from hcexport.formats import fsutil
    out, where = Path(sys.argv[1]), sys.argv[2]
    if where == "between-renames":
        fsutil._renameat2 = lambda s, d, flags: False  # a system without renameat2
        real = os.rename
        calls = []
        def rename(a, b):
            real(a, b)
            calls.append(1)
            if len(calls) == 1:
                os.kill(os.getpid(), signal.SIGKILL)
        os.rename = rename
    else:  # after the exchange, while deleting the old folder
        import shutil
        real_rmtree = shutil.rmtree
        def rmtree(p, *a, **k):
            os.kill(os.getpid(), signal.SIGKILL)
        shutil.rmtree = rmtree
    with fsutil.atomic_dir(out, force=True) as stage:
        (stage / "f.txt").write_text("new")
""")


@pytest.mark.parametrize("where,after", [("after-exchange", "new"), ("between-renames", "old")])
def test_a_kill_midway_leaves_a_whole_output_and_the_next_run_cleans_up(tmp_path, where, after):
    """D15: killed inside --force's replacement, -o is still a whole folder (the new one after
    the atomic exchange; without renameat2, the next run puts the old one back), and the next
    run removes the dead run's leftovers."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "f.txt").write_text("old")
    r = subprocess.run([sys.executable, "-c", CHILD, str(out), where], timeout=60)
    assert r.returncode == -signal.SIGKILL
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "out"]
    assert leftovers and all(n.startswith(".out.") for n in leftovers)
    fsutil.recover(out)
    assert (out / "f.txt").read_text() == after
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_live_runs_staging_folder_is_left_alone(tmp_path):
    stage = tmp_path / f".out.{os.getpid()}.abcdefgh.partial"
    stage.mkdir()
    fsutil.recover(tmp_path / "out")
    assert stage.exists()
