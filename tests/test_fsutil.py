"""Atomic output folders: a race to a new output has one winner, --force swaps in one step,
and a run killed midway leaves either the old or the new folder, never none. Private folders
for built code (private_dir), and files in them no symlink redirects (write_new, read_own_file)."""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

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


# -- private_dir, write_new, read_own_file: folders and files for code this process loads ---------

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="a foreign owner needs chown, so root")
REAL_TMP = tempfile.gettempdir()


def _mode(p):
    return stat.S_IMODE(os.lstat(p).st_mode)


@pytest.fixture
def open_base():
    """A folder others may enter (0755), so that what lies inside it is judged; tmp_path lies
    under pytest's 0700 folder, which nobody else can reach, so private_dir rightly stops there."""
    if not all(os.stat(a).st_mode & stat.S_IXOTH for a in (REAL_TMP, *Path(REAL_TMP).parents)):
        pytest.skip(f"the temporary folder {REAL_TMP} lies where nobody else may enter")
    base = tempfile.mkdtemp(prefix="hcexport-test-open-", dir=REAL_TMP)
    os.chmod(base, 0o755)
    yield Path(base)
    shutil.rmtree(base, ignore_errors=True)


def test_private_dir_makes_the_folder_and_its_missing_parents_0700_whatever_the_umask(tmp_path):
    old = os.umask(0o002)
    try:
        got = fsutil.private_dir(tmp_path / "a" / "b" / "cache")
    finally:
        os.umask(old)
    assert got == (tmp_path / "a" / "b" / "cache").resolve()
    assert [_mode(p) for p in (tmp_path / "a", tmp_path / "a" / "b", got)] == [0o700] * 3
    assert fsutil.private_dir(got) == got  # an existing private folder is accepted as it is


def test_private_dir_resolves_symlinks_above_the_folder(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    assert fsutil.private_dir(tmp_path / "link" / "cache") == tmp_path.resolve() / "real" / "cache"


@pytest.mark.parametrize("kind, says", [
    ("symlink", "is a symlink"), ("file", "is not a folder"),
    ("group-writable", r"is writable by its group or others \(mode 0770\)"),
    ("other-writable", r"is writable by its group or others \(mode 0707\)"),
])
def test_private_dir_refuses_a_folder_that_is_not_provably_this_users_alone(tmp_path, kind, says):
    target = tmp_path / "cache"
    if kind == "symlink":
        (tmp_path / "mine").mkdir(mode=0o700)
        target.symlink_to(tmp_path / "mine")
    elif kind == "file":
        target.write_text("")
    else:
        target.mkdir()
        os.chmod(target, 0o770 if kind == "group-writable" else 0o707)
    before = _mode(target)
    with pytest.raises(BadInput, match=f"kernel cache '{target}' {says}") as e:
        fsutil.private_dir(target, what="kernel cache")
    assert "\n" not in str(e.value)
    assert _mode(target) == before  # judged, never repaired


@needs_root
def test_private_dir_refuses_a_folder_owned_by_another_user(tmp_path):
    (tmp_path / "theirs").mkdir(mode=0o700)
    os.chown(tmp_path / "theirs", 65534, 65534)
    with pytest.raises(BadInput, match="'.*theirs' is owned by uid 65534, not by this user"):
        fsutil.private_dir(tmp_path / "theirs")


def test_private_dir_refuses_a_folder_in_a_parent_anyone_may_write(open_base):
    """Whoever may write the parent can rename the folder away and put their own in its place."""
    (open_base / "open").mkdir()
    os.chmod(open_base / "open", 0o777)
    with pytest.raises(BadInput, match=r"'.*/open/cache' has '.*/open' above it writable by anyone \(mode 0777\)"):
        fsutil.private_dir(open_base / "open" / "cache")
    os.chmod(open_base / "open", 0o1777)  # sticky, as /tmp: only the entry's owner may rename it
    assert fsutil.private_dir(open_base / "open" / "cache").is_dir()


@needs_root
def test_private_dir_refuses_a_folder_in_a_parent_another_user_owns(open_base):
    (open_base / "theirs").mkdir()
    os.chown(open_base / "theirs", 65534, 65534)
    with pytest.raises(BadInput, match="has '.*theirs' above it owned by uid 65534"):
        fsutil.private_dir(open_base / "theirs" / "cache")


def test_private_dir_stops_judging_below_a_folder_nobody_else_may_enter(open_base):
    (open_base / "closed" / "open").mkdir(parents=True)
    os.chmod(open_base / "closed" / "open", 0o777)
    os.chmod(open_base / "closed", 0o700)  # nobody else reaches ./open, so they cannot use its mode
    assert fsutil.private_dir(open_base / "closed" / "open" / "cache").is_dir()


def test_private_dir_leaves_an_unmakeable_folder_to_the_caller(tmp_path):
    (tmp_path / "a-file").write_text("")
    with pytest.raises(NotADirectoryError):
        fsutil.private_dir(tmp_path / "a-file" / "cache")
    with pytest.raises(FileNotFoundError):
        fsutil.private_dir(tmp_path / "missing", create=False)


@pytest.mark.parametrize("umask", [0o002, 0o077])
def test_write_new_writes_the_mode_asked_whatever_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        fsutil.write_new(tmp_path / "f", b"data", mode=0o640)
    finally:
        os.umask(old)
    assert (tmp_path / "f").read_bytes() == b"data" and _mode(tmp_path / "f") == 0o640


def test_write_new_never_follows_a_symlink_nor_touches_what_exists(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    (tmp_path / "link").symlink_to(victim)
    (tmp_path / "dangling").symlink_to(tmp_path / "would-be-made")
    for planted in ("link", "dangling", "victim"):
        with pytest.raises(FileExistsError):
            fsutil.write_new(tmp_path / planted, b"attack")
    assert victim.read_text() == "precious" and not (tmp_path / "would-be-made").exists()
    assert (tmp_path / "link").is_symlink()


def test_read_own_file_reads_only_a_regular_file_of_this_users_nobody_else_may_write(tmp_path):
    good = tmp_path / "good"
    good.write_bytes(b"bytes")
    os.chmod(good, 0o644)
    assert fsutil.read_own_file(good) == b"bytes"
    assert fsutil.read_own_file(good, limit=4) is None  # too big
    assert fsutil.read_own_file(tmp_path / "missing") is None
    (tmp_path / "link").symlink_to(good)
    assert fsutil.read_own_file(tmp_path / "link") is None
    os.chmod(good, 0o664)
    assert fsutil.read_own_file(good) is None
    os.mkfifo(tmp_path / "fifo", 0o600)
    assert fsutil.read_own_file(tmp_path / "fifo") is None  # refused, without waiting for a writer


@needs_root
def test_read_own_file_refuses_a_file_another_user_owns(tmp_path):
    (tmp_path / "theirs").write_bytes(b"bytes")
    os.chown(tmp_path / "theirs", 65534, 65534)
    assert fsutil.read_own_file(tmp_path / "theirs") is None


def test_private_dir_refuses_a_folder_it_may_not_open(tmp_path, monkeypatch):
    """As a user other than root, another user's 0700 folder cannot even be opened: refused,
    not mistaken for one that cannot be made (which a caller may replace by a temporary one)."""
    (tmp_path / "theirs").mkdir(mode=0o700)
    real_open = os.open

    def denied(path, *args, **kw):
        if str(path) == str(tmp_path / "theirs"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kw)

    monkeypatch.setattr(fsutil.os, "open", denied)
    with pytest.raises(BadInput, match=r"'.*theirs' cannot be opened \(Permission denied; it is this user's, "
                                       r"mode 0700\)"):
        fsutil.private_dir(tmp_path / "theirs")
