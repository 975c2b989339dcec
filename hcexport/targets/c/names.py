"""C names and text: the NAME prefix (``--name``) and every file name made from it, safe
identifiers, and checkpoint text made inert for comments and strings.

``CNames`` is the one place where NAME is validated, upper-cased for macros and turned into
file names; every generator, the build and hcexport.trusted take their names from it.

Text from a checkpoint (feature, action, task names) is data: in comments and strings it is
reduced to printable ASCII with comment terminators, trigraphs and backslashes neutralised
(``comment_text``, ``c_string``), and it never reaches a template as template source.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from hcexport.errors import BadInput, short_repr

TEXT_LIMIT = 64
"""Longest name text written into a comment or string (longer text is cut, with a marker)."""

# C99 and C11 keywords (C23's bool/true/false/nullptr etc. are reserved too, to be safe).
C_KEYWORDS = frozenset([
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else",
    "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long", "register",
    "restrict", "return", "short", "signed", "sizeof", "static", "struct", "switch", "typedef",
    "union", "unsigned", "void", "volatile", "while", "_Alignas", "_Alignof", "_Atomic",
    "_Bool", "_Complex", "_Generic", "_Imaginary", "_Noreturn", "_Static_assert",
    "_Thread_local", "alignas", "alignof", "bool", "constexpr", "false", "nullptr",
    "static_assert", "thread_local", "true", "typeof", "typeof_unqual", "_BitInt", "_Decimal32",
    "_Decimal64", "_Decimal128",
])

# A NAME.h beside these would shadow them for a build with -I on the output folder.
_STD_HEADERS = frozenset([
    "assert", "complex", "ctype", "errno", "fenv", "float", "inttypes", "iso646", "limits",
    "locale", "math", "setjmp", "signal", "stdalign", "stdarg", "stdatomic", "stdbool",
    "stddef", "stdint", "stdio", "stdlib", "stdnoreturn", "string", "tgmath", "threads", "time",
    "uchar", "wchar", "wctype",
])

_NAME_RE = re.compile(r"[a-z_][a-z0-9_]{0,30}")


RUNTIME_HEADERS = ("hc_runtime.h",)
"""The hand-written headers copied next to every NAME.h."""
FMA_RUNTIME_HEADER = "hc_runtime_fma.h"
"""The hand-written fused kernels, copied next to NAME.h (and hc_runtime.h) by compile --fma only."""


@dataclass(frozen=True)
class CNames:
    """Every name derived from the C prefix NAME (validated by ``check_name`` on creation)."""

    prefix: str

    def __post_init__(self) -> None:
        check_name(self.prefix)

    @property
    def macro(self) -> str:
        """NAME upper-cased: the prefix of every macro (NAME_OBS_DIM, NAME_IMPLEMENTATION)."""
        return self.prefix.upper()

    @property
    def header(self) -> str:
        return f"{self.prefix}.h"

    @property
    def selftest_header(self) -> str:
        return f"{self.prefix}_selftest.h"

    @property
    def selftest_main(self) -> str:
        return f"{self.prefix}_selftest_main.c"

    @property
    def selftest_executable(self) -> str:
        return f"{self.prefix}_selftest"

    def batch_shim(self, tag: str) -> str:
        return f"{self.prefix}_batch_shim-{tag}.c"

    def shared_library(self, tag: str) -> str:
        return f"lib{self.prefix}-{tag}.so"

    def manifest_entry(self) -> dict[str, str]:
        """The manifest's "c" object."""
        return {"name": self.prefix, "header": self.header, "selftest": self.selftest_header}


def check_name(name: str) -> str:
    """NAME prefixes every C symbol and names the header file: a short lower-case identifier.

    Rejected beyond the pattern ^[a-z_][a-z0-9_]{0,30}$: C keywords, a leading underscore
    (NAME is also upper-cased for macros, and _X... and __... are reserved to the
    implementation in C), the runtime header's own name, and the names of standard headers
    (a NAME.h beside them would shadow them).
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise BadInput(f"C name {short_repr(name)} is not valid: expected 1-31 characters of "
                       "a-z, 0-9 and _, not starting with a digit (for example hc_policy)")
    if name in C_KEYWORDS:
        raise BadInput(f"C name {name!r} is a C keyword; choose another (for example hc_policy)")
    if name.startswith("_"):
        raise BadInput(f"C name {name!r} starts with an underscore; such names (and their "
                       "upper-case macros) are reserved in C; choose another (for example hc_policy)")
    if f"{name}.h" in (*RUNTIME_HEADERS, FMA_RUNTIME_HEADER):
        raise BadInput(f"C name {name!r} is the name of the runtime header; choose another")
    if name in _STD_HEADERS:
        raise BadInput(f"C name {name!r} would shadow the standard header <{name}.h>; choose another")
    return name


def _printable(text: str, limit: int = TEXT_LIMIT) -> str:
    """Printable ASCII only: other characters (and the backslash) become their code point in
    hex, an e with an acute accent as <U+00E9>.

    Stops before ``limit`` output characters and appends how much was cut, so a 10 kB name
    costs a line, not a page.
    """
    out: list[str] = []
    used = 0
    for i, ch in enumerate(text):
        piece = ch if " " <= ch <= "~" and ch != "\\" else f"<U+{ord(ch):04X}>"
        if used + len(piece) > limit:
            out.append(f"...[{len(text) - i} more chars]")
            break
        out.append(piece)
        used += len(piece)
    return "".join(out)


def _replace_until_stable(text: str, pairs: tuple[tuple[str, str], ...]) -> str:
    changed = True
    while changed:
        changed = False
        for old, new in pairs:
            if old in text:
                text = text.replace(old, new)
                changed = True
    return text


def comment_text(text: str, limit: int = TEXT_LIMIT) -> str:
    """Text safe inside a /* */ comment: printable ASCII, no */ or /*, no ?? (trigraphs)."""
    return _replace_until_stable(_printable(text, limit), (("*/", "* /"), ("/*", "/ *"), ("??", "? ?")))


def c_string(text: str, limit: int = TEXT_LIMIT) -> str:
    """The contents of a C string literal (without the quotes): ``comment_text`` with '"'
    escaped. No other backslash survives ``_printable`` and no "??" survives, so the literal
    holds no escape but \\" and no trigraph; the name reads the same in strings and comments."""
    return comment_text(text, limit).replace('"', '\\"')


def c_identifiers(names: tuple[str, ...] | list[str], limit: int = 24) -> list[str]:
    """Upper-case identifier fragments for names, unique after cleaning.

    Runs of anything but A-Z and 0-9 become one '_'. Names that collide after cleaning get
    their index appended ("_3"); a name carrying its own unique index cannot collide again.
    """
    base = []
    for name in names:
        cleaned = re.sub(r"[^A-Z0-9]+", "_", name.upper()[:256]).strip("_")[:limit].strip("_")
        base.append(cleaned or "X")
    result = list(base)
    suffixed = [False] * len(base)
    while True:
        seen: dict[str, list[int]] = {}
        for i, ident in enumerate(result):
            seen.setdefault(ident, []).append(i)
        clashes = [i for group in seen.values() if len(group) > 1 for i in group if not suffixed[i]]
        if not clashes:
            return result
        for i in clashes:
            result[i] = f"{base[i]}_{i}"
            suffixed[i] = True
