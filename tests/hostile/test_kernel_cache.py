"""The trainer's kernel cache against someone else who can write it or the temporary folder
(issue 24, N1-N3): no library anyone else could have put there is ever loaded, no write follows
a planted symlink, and what the build makes is this user's alone whatever the umask.

CI runs as root, so "another user" is uid 65534 through os.chown; those cases skip elsewhere. A
planted library is a tiny C file whose constructor writes a canary file: the canary is there
exactly when the library was loaded. Each test loads through its own functools.cache of
kernels.load (and of fallback_dir), so the process's other tests keep theirs.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import pytest

from hcexport.cli import main
from hcexport.errors import BadInput
from hcexport.formats.checkpoint import load, to_policy
from hcexport.learn import kernels
from hcexport.targets.c import build
from hcexport.targets.c.build import CPolicy
from hcexport.targets.c.generate import write_c

from factories import random_checkpoint

NOBODY = 65534
REAL_TMP = tempfile.gettempdir()  # taken before a test points tempfile.gettempdir at its own
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="another owner needs chown, so root")

PLANTED_C = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen(CANARY, "w");
    if (f) { fputs("the planted library ran\n", f); fclose(f); }
}
__attribute__((visibility("default"))) long hcx_kernels_version(void) { return 1; }
"""


def plant_library(path: Path, canary: Path) -> Path:
    """A library at ``path`` that writes ``canary`` when it is loaded, and has every kernel's
    symbol (each doing nothing), so that a load of it succeeds as the audit's did."""
    src = path.parent / f".{path.name}.planted.c"
    src.write_text(PLANTED_C + "".join(f'__attribute__((visibility("default"))) void {fn}(void) {{}}\n'
                                       for fn in kernels._SIGNATURES))
    subprocess.run([*build.compiler_command(), "-shared", "-fPIC", f'-DCANARY="{canary}"', str(src), "-o", str(path)],
                   check=True, timeout=60)
    src.unlink()
    return path


@pytest.fixture
def fresh(monkeypatch, tmp_path, request):
    """This test's own kernels.load and fallback_dir caches, temporary folder (tmp_path/tmp) and
    kernel source (the file's plus a comment naming the test: its own library name)."""
    monkeypatch.setattr(kernels, "load", functools.cache(kernels.load.__wrapped__))
    monkeypatch.setattr(kernels, "fallback_dir", functools.cache(kernels.fallback_dir.__wrapped__))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(kernels.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    return kernels.source_text() + f"\n/* {request.node.name} */\n"


def works(lib) -> bool:
    """The real kernels: version 1 and a Polyak step that computes."""
    import torch

    t, s = torch.zeros(4), torch.ones(4)
    lib.hcx_polyak(4, t.data_ptr(), s.data_ptr(), 0.5)
    return lib.hcx_kernels_version() == kernels.VERSION and bool((t == 0.5).all())


def record_hash(lib: Path) -> None:
    """What the build records beside a library: planted here, so that only the folder's check can stop it."""
    lib.with_name(lib.name + ".sha256").write_text(hashlib.sha256(lib.read_bytes()).hexdigest() + "\n")


@needs_root
def test_n1_a_library_planted_at_the_old_predictable_fallback_never_runs(fresh, monkeypatch, tmp_path):
    """N1: another user's 0777 gettempdir()/hcexport-UID holding a library under the expected
    name; the cache cannot be made. The kernels are built in a fresh private folder instead."""
    monkeypatch.setenv("HCEXPORT_CACHE", "/dev/null/x")
    canary = tmp_path / "canary"
    old = tmp_path / "tmp" / f"hcexport-{os.getuid()}"
    old.mkdir()
    os.chmod(old, 0o777)
    name = kernels.library_name(fresh)
    planted = plant_library(old / f"{name}.so", canary)
    record_hash(planted)
    victim = tmp_path / "victim"
    victim.write_text("precious")
    for p in (old / f".{name}.{os.getpid()}.c", old / f".{name}.so.{os.getpid()}"):  # the old scratch names
        p.symlink_to(victim)
    for p in [old, *old.iterdir()]:
        os.chown(p, NOBODY, NOBODY, follow_symlinks=False)
    before = {p.name: p.read_bytes() for p in old.iterdir() if not p.is_symlink()}

    lib = kernels.load(fresh)
    assert not canary.exists(), "the planted library ran"
    assert works(lib)
    [made] = set((tmp_path / "tmp").iterdir()) - {old}
    assert made.name.startswith("hcexport-kernels-") and len(made.name) > len("hcexport-kernels-") + 4
    st = made.stat()
    assert st.st_uid == os.geteuid() and stat.S_IMODE(st.st_mode) == 0o700
    assert Path(lib._name).parent.parent == made  # loaded from the fresh folder
    assert {p.name: p.read_bytes() for p in old.iterdir() if not p.is_symlink()} == before
    assert victim.read_text() == "precious"


def _cache_exposed(kind: str, tmp_path: Path) -> tuple[Path, Path]:
    """(the HCEXPORT_CACHE to give, the real folder it names), of one kind of exposure."""
    real = tmp_path / "cache"
    real.mkdir(mode=0o700)
    if kind == "foreign-owned":
        os.chown(real, NOBODY, NOBODY)
    elif kind == "group-writable":
        os.chmod(real, 0o770)
    elif kind == "other-writable":
        os.chmod(real, 0o707)
    elif kind == "symlink":
        (tmp_path / "link").symlink_to(real)
        return tmp_path / "link", real
    return real, real


KINDS = [pytest.param("foreign-owned", "is owned by uid 65534", marks=needs_root),
         ("group-writable", r"is writable by its group or others \(mode 0770\)"),
         ("other-writable", r"is writable by its group or others \(mode 0707\)"),
         ("symlink", "is a symlink")]


@pytest.mark.parametrize("kind, says", KINDS)
def test_n1b_an_exposed_cache_is_refused_in_one_line_and_nothing_in_it_runs(fresh, monkeypatch, tmp_path, kind, says):
    """N1b: HCEXPORT_CACHE someone else owns or may write, or a symlink; a library under the
    expected name with its hash recorded (so only the folder's check stands in the way)."""
    given, real = _cache_exposed(kind, tmp_path)
    monkeypatch.setenv("HCEXPORT_CACHE", str(given))
    canary = tmp_path / "canary"
    record_hash(plant_library(real / f"{kernels.library_name(fresh)}.so", canary))
    before = sorted(p.name for p in real.iterdir())
    with pytest.raises(BadInput, match=f"kernel cache '{given}' {says}.*set HCEXPORT_CACHE.*--kernels torch") as e:
        kernels.load(fresh)
    assert "\n" not in str(e.value)
    assert not canary.exists(), "the planted library ran"
    assert sorted(p.name for p in real.iterdir()) == before  # nothing built or written there
    assert list((tmp_path / "tmp").iterdir()) == []  # nor quietly elsewhere


@pytest.fixture
def open_base():
    """A folder others may enter, outside pytest's 0700 tmp_path root (below which nobody else
    reaches anything, so a folder's mode there cannot be used by anyone)."""
    if not all(os.stat(a).st_mode & stat.S_IXOTH for a in (REAL_TMP, *Path(REAL_TMP).parents)):
        pytest.skip(f"the temporary folder {REAL_TMP} lies where nobody else may enter")
    base = tempfile.mkdtemp(prefix="hcexport-test-open-", dir=REAL_TMP)
    os.chmod(base, 0o755)
    yield Path(base)
    shutil.rmtree(base, ignore_errors=True)


def test_n1c_a_cache_in_a_folder_anyone_may_write_is_refused(fresh, monkeypatch, tmp_path, open_base):
    """The cache itself private, but its parent writable by anyone: they could rename it away
    and put their own folder, library and hash in its place."""
    (open_base / "shared").mkdir()
    os.chmod(open_base / "shared", 0o777)
    cache = open_base / "shared" / "cache"
    cache.mkdir(mode=0o700)
    canary = tmp_path / "canary"
    record_hash(plant_library(cache / f"{kernels.library_name(fresh)}.so", canary))
    monkeypatch.setenv("HCEXPORT_CACHE", str(cache))
    with pytest.raises(BadInput, match=r"above it writable by anyone \(mode 0777\).*--kernels torch"):
        kernels.load(fresh)
    assert not canary.exists()


def test_n2_no_write_follows_a_symlink_planted_at_a_scratch_name(fresh, monkeypatch, tmp_path):
    """N2: symlinks at the names the build used to write (.NAME.PID.c, .NAME.so.PID), pointing at
    a file: it is never written, and the kernels build and load."""
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    monkeypatch.setenv("HCEXPORT_CACHE", str(cache))
    name = kernels.library_name(fresh)
    victim = tmp_path / "victim"
    victim.write_text("precious")
    links = [cache / f".{name}.{os.getpid()}.c", cache / f".{name}.so.{os.getpid()}"]
    for link in links:
        link.symlink_to(victim)
    assert works(kernels.load(fresh))
    assert victim.read_text() == "precious"
    assert all(link.is_symlink() for link in links)
    assert sorted(p.name for p in cache.iterdir()) == sorted([*(p.name for p in links), f"{name}.so",
                                                              f"{name}.so.sha256"])


def test_n3_under_umask_002_the_cache_and_its_files_are_this_users_alone(fresh, monkeypatch, tmp_path):
    """N3: a group-writable umask; the cache (and the folder made above it) come out 0700, the
    library and its hash without a group or other write bit."""
    cache = tmp_path / "new" / "cache"
    monkeypatch.setenv("HCEXPORT_CACHE", str(cache))
    old = os.umask(0o002)
    try:
        assert works(kernels.load(fresh))
    finally:
        os.umask(old)
    assert [stat.S_IMODE(p.stat().st_mode) for p in (tmp_path / "new", cache)] == [0o700, 0o700]
    name = kernels.library_name(fresh)
    files = sorted(cache.iterdir())
    assert [p.name for p in files] == [f"{name}.so", f"{name}.so.sha256"]
    assert all(stat.S_IMODE(p.stat().st_mode) & 0o022 == 0 for p in files), [oct(p.stat().st_mode) for p in files]


@pytest.mark.parametrize("how", ["replaced", "replaced, hash removed", "symlinked", "truncated"])
def test_n3b_a_library_changed_after_its_build_is_rebuilt_and_never_runs(fresh, monkeypatch, tmp_path, how):
    """N3b: the cached library swapped (same name, another content: a constructor writing the
    canary) after it was built: its hash no longer matches, so it is rebuilt and the new build loaded."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("HCEXPORT_CACHE", str(cache))
    assert works(kernels.load(fresh))
    name = kernels.library_name(fresh)
    so, digest = cache / f"{name}.so", cache / f"{name}.so.sha256"
    genuine = digest.read_text()
    assert genuine.strip() == hashlib.sha256(so.read_bytes()).hexdigest()
    canary = tmp_path / "canary"
    planted = plant_library(tmp_path / "planted.so", canary)
    if how == "symlinked":
        so.unlink()
        so.symlink_to(planted)
    elif how == "truncated":
        so.write_bytes(so.read_bytes()[:4096])
    else:
        os.replace(planted, so)
        if how == "replaced, hash removed":
            digest.unlink()

    kernels.load.cache_clear()
    lib = kernels.load(fresh)
    assert not canary.exists(), "the replaced library ran"
    assert works(lib)
    assert not so.is_symlink() and digest.read_text() == genuine  # rebuilt: the same bytes as the first build
    assert digest.read_text().strip() == hashlib.sha256(so.read_bytes()).hexdigest()


def test_the_c_target_builds_only_into_a_private_folder(tmp_path):
    """build_shared_library loads what it builds: a group-writable or symlinked build folder is
    refused before anything is compiled there."""
    policy = to_policy(load(random_checkpoint(tmp_path / "p.pt", obs_dim=5, act_dim=1, num_subpolicies=4,
                                              gate_hidden=(8,), seed=7)))
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o775)
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    (tmp_path / "elsewhere").mkdir(mode=0o700)
    c_dir = tmp_path / "c"
    c_dir.mkdir(mode=0o700)
    write_c(policy, c_dir, "hc_policy")
    for where, says in ((shared, "is writable by its group or others"), (tmp_path / "link", "is a symlink")):
        with pytest.raises(BadInput, match=f"C build folder '{where}' {says}"):
            CPolicy.for_policy(policy, where)
        with pytest.raises(BadInput, match=f"C build folder '{where}' {says}"):
            build.build_shared_library(c_dir, "hc_policy", where)
    assert list(shared.iterdir()) == [] and list((tmp_path / "elsewhere").iterdir()) == []
    old = os.umask(0o002)
    try:
        c = CPolicy.for_policy(policy, tmp_path / "fresh")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "fresh").stat().st_mode) == 0o700
    assert stat.S_IMODE(c.so_path.stat().st_mode) == 0o700
    assert sorted(p.name for p in (tmp_path / "fresh").iterdir()) == ["c", c.so_path.name]  # no scratch left


@pytest.mark.parametrize("kind", [pytest.param("foreign-owned", marks=needs_root), "group-writable"])
def test_train_with_an_exposed_cache_exits_2_in_one_line(monkeypatch, tmp_path, capfd, kind):
    """Through the command line: exit 2, one stderr line naming the folder and the way out, no
    traceback, no checkpoint."""
    monkeypatch.setattr(kernels, "load", functools.cache(kernels.load.__wrapped__))
    given, _ = _cache_exposed(kind, tmp_path)
    monkeypatch.setenv("HCEXPORT_CACHE", str(given))
    capfd.readouterr()
    rc = main(["train", "--env", "cartpole_swingup", "-o", str(tmp_path / "t.pt"), "--quiet", "--steps", "10",
               "--seed-steps", "5", "--batch-size", "4", "--critic-hidden", "8,8", "--logstd-hidden", "8,8",
               "--gate-hidden", "8"])
    _, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"kernel cache '{given}'" in lines[0] and "--kernels torch" in lines[0]
    assert not (tmp_path / "t.pt").exists()
