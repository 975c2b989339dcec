"""One exception hierarchy. The library raises; only the CLI turns these into exit codes.

Messages are one line and name what was received and what was expected.
"""


def short_repr(value: object, limit: int = 40) -> str:
    """repr(value), cut to ``limit`` characters with "...": how a message names a bad value."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class HcexportError(Exception):
    """Base class. ``exit_code`` is what the command line returns for it."""

    exit_code = 1

    def __init__(self, message: str) -> None:
        # Keep every message on one line, whatever text reached it.
        super().__init__(" ".join(str(message).split()))


class BadInput(HcexportError):
    """The user gave something unusable: a bad checkpoint, name, path or flag (exit 2)."""

    exit_code = 2


class BadCheckpoint(BadInput):
    """A checkpoint file that is unsafe, corrupt or does not follow the schema."""


class FileError(HcexportError):
    """The operating system refused a read or a write: a disk full, no permission, a path through
    a file (exit 1). The Python API raises it for an OSError; the command line prints the same line."""


class BadArtifact(HcexportError):
    """An artifact folder that fails its hash or format checks (exit 1: the export is wrong)."""


class CompileError(HcexportError):
    """The C compiler or the export failed."""


class VerificationFailed(HcexportError):
    """A backend did not act like the reference policy."""
