"""How a run's command is recorded in the files it writes, which people share."""

from __future__ import annotations

import os
import shlex
from pathlib import Path


def shareable_command(command: str, cwd: Path | None = None) -> str:
    """``command`` with every absolute path in it made shareable: relative to the working folder
    ``cwd`` when it lies under it, else its file name alone (``--output=/home/me/m.pt`` too).
    The checkpoint, its snapshot and model.command.txt record this, never a private folder."""
    here = Path(os.path.abspath(cwd if cwd is not None else Path.cwd()))

    def share(value: str) -> str:
        if not os.path.isabs(value):
            return value
        p = Path(os.path.abspath(value))
        for base in {here, here.resolve()}:
            for q in {p, p.resolve()}:
                if q.is_relative_to(base):
                    return str(q.relative_to(base)) if q != base else "."
        return p.name or "."

    def token(word: str) -> str:
        if word.startswith("-") and "=" in word:
            flag, value = word.split("=", 1)
            return f"{flag}={share(value)}"
        return share(word)

    try:
        words = shlex.split(command)
    except ValueError:  # not shell words: recorded as given
        return command
    shared = [token(w) for w in words]
    return command if shared == words else shlex.join(shared)
