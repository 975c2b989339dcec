"""One writer per output: an exclusive lock held for as long as a process writes a set of files.

The lock is a file beside the output, MODEL.lock for model.pt (the stem every side file of the
output shares: model.train.jsonl, model.snapshot.pt, ...), holding the holder's pid as text.
It is opened with O_NOFOLLOW (a symbolic link planted under its name is refused, never
followed) and locked with flock(LOCK_EX | LOCK_NB): a second writer is refused at once, in one
line naming the first one's pid. flock belongs to the open file, so the kernel releases it when
the holder exits in any way, SIGKILL included: a killed run never leaves a lock that blocks the
next one (only the file, which the next holder takes over). A holder that ends normally removes
the file while it still holds the lock; whoever opened the old file meanwhile finds, once it
holds the lock, that the name no longer points at what it locked, and starts again.
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hcexport.errors import BadInput

ATTEMPTS = 100
"""Opens in a row that may find the file replaced under them (each one a holder releasing)."""


def path_for(out: Path) -> Path:
    """The lock of the run writing ``out``: model.pt -> model.lock, beside its side files."""
    return Path(out).with_suffix(".lock")


class Held:
    """A held lock; ``release`` (or the end of the process) gives it back."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._fd = path, fd

    def release(self) -> None:
        if self._fd < 0:
            return
        try:
            mine = os.fstat(self._fd)
            now = os.lstat(self.path)
            if (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                os.unlink(self.path)  # while still held: a waiter then sees the name gone and retries
        except OSError:
            pass
        finally:
            os.close(self._fd)
            self._fd = -1


def _holder(fd: int) -> str:
    """The pid a holder wrote, as digits only (the file is anyone's text)."""
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() and len(text) <= 10 else "unknown"


def acquire(out: Path, who: str = "hcexport train", advice: str = "wait for it or choose another -o") -> Held:
    """Lock the output ``out`` for this process, or raise BadInput (exit 2) naming the holder."""
    path = path_for(out)
    flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
    for _ in range(ATTEMPTS):
        try:
            fd = os.open(path, flags, 0o644)
        except OSError as e:
            if e.errno == errno.ELOOP:
                raise BadInput(f"lock file {str(path)!r} is a symbolic link; hcexport never opens a lock through "
                               f"one (remove it)") from None
            raise
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
                what = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"linked {st.st_nlink} times"
                raise BadInput(f"lock file {str(path)!r} is {what}; hcexport writes only a lock file of its own "
                               f"(remove it)")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise BadInput(f"output {str(out)!r} is being written by another {who} (pid {_holder(fd)}); "
                               f"{advice}") from None
            try:
                now = os.lstat(path)
            except FileNotFoundError:
                now = None
            if now is None or (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
                os.close(fd)  # the holder we waited on removed it as it released: take the new one
                continue
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return Held(path, fd)
        except BaseException:
            try:
                os.close(fd)
            except OSError:
                pass
            raise
    raise BadInput(f"lock file {str(path)!r} kept being replaced while it was opened; try again")


@contextmanager
def hold(out: Path, who: str = "hcexport train", advice: str = "wait for it or choose another -o") -> Iterator[Held]:
    """``with hold(out):`` the body runs as the only writer of ``out`` and its side files."""
    held = acquire(out, who, advice)
    try:
        yield held
    finally:
        held.release()
