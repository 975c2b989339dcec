"""Atomic file and folder writes: after any error, nothing is left that looks complete."""

from __future__ import annotations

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


@contextmanager
def atomic_dir(target: Path, force: bool) -> Iterator[Path]:
    """Yield an empty staging folder; on success it replaces ``target`` in one rename.

    An existing ``target`` is refused unless ``force``. A symlinked target is always refused,
    so an output can never be redirected elsewhere. On any error the staging folder is
    removed and ``target`` is left as it was.
    """
    target = Path(target)
    if target.is_symlink():
        raise BadInput(f"output {str(target)!r} is a symlink; refusing to write through it")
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
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=parent))
    os.chmod(stage, 0o777 & ~_umask())
    try:
        yield stage
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=parent))
            os.rmdir(old)
            os.replace(target, old)
            os.replace(stage, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
