"""Atomic file and folder writes: after any error, nothing is left that looks complete."""

from __future__ import annotations

import ctypes
import errno
import glob
import hashlib
import os
import shutil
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
