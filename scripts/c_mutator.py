"""A small operator mutator for the hand-written C runtime (c_runtime/hc_runtime.h, hc_runtime_q.h).

Python's mutation testers (scripts/mutation.py runs mutmut) cannot read C, so this one makes the
mutants the trust path cares about, each one edit at one text position of a header:

  cmp     a comparison's strictness flipped: ``<`` <-> ``<=``, ``>`` <-> ``>=`` (tie rules, guards,
          rounding thresholds, loop bounds: ``i < n`` -> ``i <= n`` is the off-by-one)
  start   a loop's start moved by one: ``for (i = 0;`` -> ``for (i = 1;`` (and 1 -> 0)
  const   a rounding constant moved by one: an integer literal next to a shift or in a rounding
          expression (``1 << 30``, ``0.5f``, ``HC_Q_TANH_STEP_BITS - 1``)
  guard   a non-finite guard dropped: the body of ``hc_is_nonfinite``/``hc_q_any_nonfinite``
          answers 0, or an ``if (...nonfinite(...))`` test is made ``if (0)``

Comments, preprocessor lines and string literals are never mutated. Each mutant is identified by
its operator, file and a hash of its edited line (``Mutant.key``), stable when unrelated lines move.
The edit is applied to a copy of the file's text; scripts/mutation.py writes that copy into a
temporary copy of the checkout and runs the C tests there.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from dataclasses import dataclass

HEADERS = ("c_runtime/hc_runtime.h", "c_runtime/hc_runtime_q.h")

_CMP = re.compile(r"(?<![<>=!-])(<=|>=|<|>)(?![<>=])")
_FOR_START = re.compile(r"\bfor \((\w+) = ([01])(u?);")
_ROUNDING = re.compile(r"(?<![\w.])(0\.5f|1(?= << )|(?<=<< )\d+\b|(?<=- )1(?=\)\)))")
_GUARD_IF = re.compile(r"\bif \((hc_q?_any_nonfinite\([^()]*\)|hc_is_nonfinite\([^()]*\))\)")
_GUARD_FN = re.compile(r"(HC_(?:Q_)?INLINE int (?:hc_is_nonfinite|hc_q_any_nonfinite|hc_any_nonfinite)\([^)]*\)\s*\{)")


@dataclass(frozen=True)
class Mutant:
    file: str
    operator: str
    line: int
    start: int
    end: int
    replacement: str
    original_line: str
    mutated_line: str

    @property
    def key(self) -> str:
        """operator:file:hash of (original line, mutated line): stable when other lines move."""
        h = hashlib.sha1(f"{self.original_line.strip()}\n{self.mutated_line.strip()}".encode()).hexdigest()[:10]
        return f"c:{self.file.rsplit('/', 1)[-1]}:{self.operator}:{h}"

    def apply(self, text: str) -> str:
        return text[:self.start] + self.replacement + text[self.end:]

    def diff(self) -> str:
        return f"{self.file}:{self.line}\n- {self.original_line.strip()}\n+ {self.mutated_line.strip()}"


def _code_mask(text: str) -> list[bool]:
    """True for each character of C code: not in a comment, a string/char literal or a
    preprocessor line (a #define's body included, continuation lines too)."""
    mask = [True] * len(text)
    i, n = 0, len(text)
    line_start = True
    in_pp = False
    while i < n:
        c = text[i]
        if line_start and not in_pp:
            j = i
            while j < n and text[j] in " \t":
                j += 1
            in_pp = j < n and text[j] == "#"
        line_start = False
        if text.startswith("/*", i):
            j = text.find("*/", i + 2)
            j = n if j < 0 else j + 2
            for k in range(i, j):
                mask[k] = False
            i = j
            continue
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            for k in range(i, j):
                mask[k] = False
            i = j
            continue
        if c in "\"'":
            j = i + 1
            while j < n and text[j] != c:
                j += 2 if text[j] == "\\" else 1
            for k in range(i, min(j + 1, n)):
                mask[k] = False
            i = j + 1
            continue
        if in_pp:
            mask[i] = False
        if c == "\n":
            line_start = True
            if in_pp and not (i > 0 and text[i - 1] == "\\"):
                in_pp = False
        i += 1
    return mask


def _line_of(text: str, pos: int) -> tuple[int, int, int]:
    """(1-based line number, start, end) of the line holding ``pos``."""
    s = text.rfind("\n", 0, pos) + 1
    e = text.find("\n", pos)
    return text.count("\n", 0, pos) + 1, s, (len(text) if e < 0 else e)


def _make(file: str, text: str, operator: str, start: int, end: int, replacement: str) -> Mutant:
    line, ls, le = _line_of(text, start)
    original = text[ls:le]
    mutated = original[:start - ls] + replacement + original[end - ls:]
    return Mutant(file, operator, line, start, end, replacement, original, mutated)


FLIP = {"<": "<=", "<=": "<", ">": ">=", ">=": ">"}


def mutants(file: str, text: str) -> Iterator[Mutant]:
    """Every mutant of one header's text, in text order per operator."""
    code = _code_mask(text)

    def ok(a: int, b: int) -> bool:
        return all(code[a:b])

    for m in _CMP.finditer(text):
        a, b = m.span(1)
        # "a < b" as a comparison; leave template-looking "<stdint.h>" and the shift operators alone
        line = text[text.rfind("\n", 0, a) + 1:a].lstrip()
        if ok(a, b) and text[a - 1:a] == " " and text[b:b + 1] == " " and not line.startswith("typedef"):
            yield _make(file, text, "cmp", a, b, FLIP[m.group(1)])
    for m in _FOR_START.finditer(text):
        a, b = m.span(2)
        if ok(a, b):
            yield _make(file, text, "start", a, b, "1" if m.group(2) == "0" else "0")
    for m in _ROUNDING.finditer(text):
        a, b = m.span(1)
        if not ok(a, b):
            continue
        v = m.group(1)
        if v == "0.5f":
            yield _make(file, text, "const", a, b, "0.49999997f")
        else:
            yield _make(file, text, "const", a, b, str(int(v) + 1))
    for m in _GUARD_IF.finditer(text):
        a, b = m.span(1)
        if ok(a, b):
            yield _make(file, text, "guard", a, b, "0")
    for m in _GUARD_FN.finditer(text):
        b = m.end(1)  # the function's opening brace: its body starts by answering "finite"
        mu = _make(file, text, "guard", b, b, " return 0;")
        sig = m.group(1).split("(")[0].split()[-1]
        yield Mutant(file, "guard", mu.line, b, b, mu.replacement, f"{sig}(...) {{", f"{sig}(...) {{ return 0;")


if __name__ == "__main__":  # list the mutants: python scripts/c_mutator.py
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    for f in HEADERS:
        ms = list(mutants(f, (root / f).read_text(encoding="ascii")))
        by: dict[str, int] = {}
        for mu in ms:
            by[mu.operator] = by.get(mu.operator, 0) + 1
        print(f, len(ms), by)
        for mu in ms:
            print(" ", mu.key, mu.diff().replace("\n", " | "))
