"""Atomic file and folder writes: after any error, nothing is left that looks complete. Private
folders for code this process builds and loads, and files in them that no symlink can redirect."""

from __future__ import annotations

import ctypes
import errno
import glob
import hashlib
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hcexport.errors import BadInput


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, fsync it, then rename it into place."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise BadInput(f"output folder {str(parent)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file ordinary permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_RENAME_NOREPLACE, _RENAME_EXCHANGE = 1, 2
_AT_FDCWD = -100


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """Linux renameat2(2): one system call that either renames without replacing
    (RENAME_NOREPLACE, EEXIST if dst exists) or swaps two paths (RENAME_EXCHANGE). Returns
    False where the C library or the file system lacks it, so the caller can fall back."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(dst))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _leftovers(parent: Path, name: str) -> list[tuple[Path, str]]:
    """Staging (.partial) and fallback (.old) folders of ``name`` left by a process that is no
    longer running (killed between its steps)."""
    found = []
    for p in parent.glob(f".{glob.escape(name)}.*"):
        parts = p.name[len(name) + 2:].split(".")
        if len(parts) == 3 and parts[0].isdigit() and parts[2] in ("partial", "old") \
                and p.is_dir() and not p.is_symlink() and not _pid_alive(int(parts[0])):
            found.append((p, parts[2]))
    return found


def recover(target: Path) -> None:
    """Clean up after a process that was killed while replacing ``target``.

    A dead process's staging folder is removed. Where the two-rename fallback was
    interrupted between its renames (no ``target``, the old one set aside as .old), the old
    folder is put back, so a crash never loses the previous output.
    """
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        return
    for p, kind in _leftovers(parent, target.name):
        if kind == "old" and not os.path.lexists(target):
            try:
                os.rename(p, target)
                continue
            except OSError:
                pass
        shutil.rmtree(p, ignore_errors=True)


def _commit(stage: Path, target: Path, force: bool) -> None:
    """Move the finished ``stage`` to ``target`` in one step.

    Without ``force`` the rename refuses to replace anything (RENAME_NOREPLACE): of two runs
    racing to a new output, exactly one wins and the other fails. With ``force`` an existing
    target is swapped with the stage in one system call (RENAME_EXCHANGE), so at every
    instant ``target`` is either the old complete folder or the new one; the old one is then
    deleted from the stage's path.
    """
    if not force or not os.path.lexists(target):
        try:
            if _renameat2(stage, target, _RENAME_NOREPLACE):
                return
        except FileExistsError:
            if not force:
                raise BadInput(f"output {str(target)!r} was created by another process meanwhile; "
                               "pass --force to replace it") from None
        else:
            # Fallback: rename(2) still refuses a non-empty target folder.
            if not force:
                try:
                    os.rename(stage, target)
                    return
                except OSError as e:
                    if e.errno in (errno.EEXIST, errno.ENOTEMPTY):
                        raise BadInput(f"output {str(target)!r} was created by another process meanwhile; "
                                       "pass --force to replace it") from None
                    raise
            elif not os.path.lexists(target):
                os.rename(stage, target)
                return
    if _renameat2(stage, target, _RENAME_EXCHANGE):
        shutil.rmtree(stage, ignore_errors=True)  # now the old folder
        return
    # Fallback without an atomic exchange: two renames; ``recover`` repairs a kill between them.
    old = stage.with_name(stage.name[: -len(".partial")] + ".old")
    os.rename(target, old)
    os.rename(stage, target)
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_dir(target: Path, force: bool) -> Iterator[Path]:
    """Yield an empty staging folder; on success it becomes ``target`` in one step (``_commit``).

    An existing ``target`` is refused unless ``force``. A symlinked target is always refused,
    so an output can never be redirected elsewhere. On any error the staging folder is
    removed and ``target`` is left as it was. Left-overs of a killed run are cleaned first
    (``recover``).
    """
    target = Path(target)
    if target.is_symlink():
        raise BadInput(f"output {str(target)!r} is a symlink; refusing to write through it")
    recover(target)
    if target.exists() and not force:
        raise BadInput(f"output {str(target)!r} already exists; pass --force to replace it")
    if target.exists() and not target.is_dir():
        raise BadInput(f"output {str(target)!r} exists and is not a folder")
    parent = target.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise BadInput(f"output parent {str(parent)!r} is not a folder")
    parent.mkdir(parents=True, exist_ok=True)  # like mkdir -p: only the folders above the output
    if not os.access(parent, os.W_OK):
        raise BadInput(f"output folder {str(parent)!r} is not writable")
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.{os.getpid()}.", suffix=".partial", dir=parent))
    os.chmod(stage, 0o777 & ~_umask())
    try:
        yield stage
        _commit(stage, parent / target.name, force)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def check_json_path(json_path: Path | None, flag: str = "--json") -> None:
    """Refuse an unusable report path before a run, not after it: a folder, or a file in a
    folder that does not exist."""
    if json_path is None:
        return
    json_path = Path(json_path)
    if json_path.is_dir():
        raise BadInput(f"{flag} {str(json_path)!r} is a folder; expected a file name")
    parent = json_path.parent if str(json_path.parent) else Path(".")
    if not parent.is_dir():
        raise BadInput(f"{flag}: output folder {str(parent)!r} does not exist")


# -- Folders that hold code this process builds and loads -----------------------------------------
#
# A folder holding a shared library that will be dlopen'd must be one nobody else can write into,
# or swap for another: otherwise whoever can write it runs code as this user (as root, for a root
# run). ``private_dir`` makes such folders and proves an existing one is such; ``write_new`` and
# ``read_own_file`` write and read files in them without following a symlink or trusting a file
# someone else made.

_NOFOLLOW_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC


def _mode(st: os.stat_result) -> str:
    return f"mode {stat.S_IMODE(st.st_mode):04o}"


def _group_is_private(gid: int) -> bool:
    """Whether group ``gid`` is this user's own (a user private group, as Debian and Fedora make
    them: named as the user, the user's primary group, no other listed member)."""
    try:
        import grp
        import pwd

        user, group = pwd.getpwuid(os.geteuid()), grp.getgrgid(gid)
    except (ImportError, KeyError):
        return False
    return gid == user.pw_gid and group.gr_name == user.pw_name and set(group.gr_mem) <= {user.pw_name}


def _make_private(path: Path) -> None:
    """Make ``path`` and any missing folder above it, each 0700 whatever the umask. An existing
    one is left as it is (the check that follows judges it)."""
    missing = []
    p = path
    while not os.path.lexists(p) and p != p.parent:
        missing.append(p)
        p = p.parent
    for m in reversed(missing):
        try:
            os.mkdir(m, 0o700)
        except FileExistsError:
            continue  # made meanwhile by someone: judged below like any existing folder
        fd = os.open(m, _NOFOLLOW_DIR)  # never chmod through a symlink swapped in meanwhile
        try:
            os.fchmod(fd, 0o700)
        finally:
            os.close(fd)


def _ancestor_problem(folders: list[Path], euid: int) -> str | None:
    """What lets someone else rename or replace a folder on this path (top first), or None.

    A folder above may be owned by root or by this user and must be writable by nobody else,
    except where it is sticky (/tmp: there only an entry's owner may rename it, and the next
    folder down must then be this user's or root's). Below a folder of this user's that nobody
    else may even enter (no group or other x bit: mkdtemp's 0700, ~ at 0700), nobody else can
    reach anything, so the check stops there."""
    for a in folders:
        st = os.lstat(a)
        if stat.S_ISLNK(st.st_mode):
            return f"has {str(a)!r} above it, which became a symlink during the check"
        if st.st_uid not in (0, euid):
            return f"has {str(a)!r} above it owned by uid {st.st_uid} (neither root nor this user, uid {euid})"
        sticky = bool(st.st_mode & stat.S_ISVTX)
        if st.st_mode & stat.S_IWOTH and not sticky:
            return f"has {str(a)!r} above it writable by anyone ({_mode(st)})"
        if st.st_mode & stat.S_IWGRP and not sticky and not _group_is_private(st.st_gid):
            return f"has {str(a)!r} above it writable by group {st.st_gid} ({_mode(st)})"
        if st.st_uid == euid and not st.st_mode & (stat.S_IXGRP | stat.S_IXOTH):
            return None
    return None


def private_dir(path: Path, create: bool = True, what: str = "folder") -> Path:
    """``path`` as a folder that is provably this user's alone, with every symlink above it
    resolved (use the returned path, not ``path``).

    With ``create``, the folder and any missing folder above it are made 0700, whatever the
    umask. Then the folder is opened with O_DIRECTORY|O_NOFOLLOW and its fstat must say: a real
    folder (not a symlink), owned by the effective uid, no group or other write bit; and no folder
    above it may let anyone else rename it away or swap it (``_ancestor_problem``), so once this
    returns, the path keeps naming this folder. Anything else is a BadInput in one line naming
    ``what``, the folder and what is wrong. An OSError (the folder cannot be made, or is missing
    without ``create``) is left to the caller, which may fall back to a fresh ``mkdtemp``.
    """
    path = Path(os.path.abspath(path))
    if create:
        _make_private(path)
    real = Path(os.path.realpath(path.parent)) / path.name  # the folder itself is never resolved
    euid = os.geteuid()
    try:
        fd = os.open(real, _NOFOLLOW_DIR)
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.ENOTDIR):
            kind = "a symlink" if os.path.islink(real) else "not a folder"
            raise BadInput(f"{what} {str(path)!r} is {kind}; expected a folder of this user's own") from None
        if e.errno == errno.ENOENT or not os.path.lexists(real):
            raise
        # It exists but this user may not open it (another user's 0700 folder): refused, not
        # left to the caller as a folder that cannot be made.
        st = os.lstat(real)
        whose = f"owned by uid {st.st_uid}" if st.st_uid != euid else "this user's"
        raise BadInput(f"{what} {str(path)!r} cannot be opened ({e.strerror}; it is {whose}, {_mode(st)})") from None
    try:
        st = os.fstat(fd)
    finally:
        os.close(fd)
    if st.st_uid != euid:
        raise BadInput(f"{what} {str(path)!r} is owned by uid {st.st_uid}, not by this user (uid {euid})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise BadInput(f"{what} {str(path)!r} is writable by its group or others ({_mode(st)}); "
                       "expected no group or other write bit")
    problem = _ancestor_problem(list(reversed(real.parents)), euid)
    if problem:
        raise BadInput(f"{what} {str(path)!r} {problem}")
    return real


def write_new(path: Path, data: bytes, mode: int = 0o600) -> None:
    """Create the file ``path`` holding ``data``, with ``mode`` exactly (whatever the umask), and
    fsync it. O_CREAT|O_EXCL|O_NOFOLLOW: it never follows a symlink and never opens anything that
    exists there (FileExistsError), so a planted file or link is left as it was. A failed write
    removes the file it made."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    try:
        os.fchmod(fd, mode)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        Path(path).unlink(missing_ok=True)
        raise
    os.close(fd)


def read_own_file(path: Path, limit: int = 1 << 26) -> bytes | None:
    """The bytes of ``path`` where it is a regular file (not a symlink: O_NOFOLLOW) owned by the
    effective uid, with no group or other write bit, of at most ``limit`` bytes; else None
    (missing too). Read through the one descriptor that fstat judged, so the bytes are that file's."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        if e.errno == errno.ELOOP:
            return None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() \
                or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) or st.st_size > limit:
            return None
        chunks = []
        while block := os.read(fd, 1 << 20):
            chunks.append(block)
        data = b"".join(chunks)
    finally:
        os.close(fd)
    return data if len(data) <= limit else None
