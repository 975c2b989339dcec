"""Planted faults in a compiled artifact. Each rewrites the manifest's hashes too, so that only
a behavioural comparison (not the hash check) can catch it. And faults planted in the trainer's
C kernels (``c_kernels_with``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from hcexport.formats.fsutil import sha256_file


def rehash(art: Path) -> None:
    m = json.loads((art / "manifest.json").read_text())
    m["files"] = {name: sha256_file(art / name) for name in m["files"]}
    (art / "manifest.json").write_text(json.dumps(m, indent=2))


def _edit_npy(art: Path, name: str, fn) -> None:
    a = np.load(art / name, allow_pickle=False)
    np.save(art / name, fn(a.copy()).astype("<f4"), allow_pickle=False)
    rehash(art)


def swap_subpolicies(art: Path, i: int = 0, j: int = 1) -> None:
    def fn(c):
        c[[i, j]] = c[[j, i]]
        return c
    _edit_npy(art, "coefficients.npy", fn)


def perturb_coefficient(art: Path, delta: float = 1e-3, index: tuple = (0, 0, 0), all_subpolicies: bool = True) -> None:
    def fn(c):
        if all_subpolicies:
            c[:, index[1], index[2]] += np.float32(delta)
        else:
            c[index] += np.float32(delta)
        return c
    _edit_npy(art, "coefficients.npy", fn)


def drop_bias(art: Path) -> None:
    _edit_npy(art, "bias.npy", lambda b: np.zeros_like(b))


def alter_c_coefficient_literal(art: Path, header: str = "hc_policy.h", factor: float = 1.01) -> str:
    """Scale every literal of the coefficient table in the C header, in both of its spellings
    (the hexadecimal tables C reads and the decimal ones C++11/14 read)."""
    path = art / header
    text = path.read_text()
    found = list(re.finditer(r"(_coefficients\s*\[[^\]]*\]\s*\[[^\]]*\]\s*\[[^\]]*\]\s*=\s*\{)", text))
    assert found, "coefficient array not found in the header"

    def scale(mm: re.Match) -> str:
        v = float.fromhex(mm.group(1)) if mm.group(1).lower().startswith(("0x", "-0x")) else float(mm.group(1))
        return f"{float(np.float32(v * factor + 0.01)).hex()}f"

    for m in reversed(found):  # from the end, so earlier offsets stay valid
        start = m.end()
        end = text.index(";", start)
        body = text[start:end]
        new_body = re.sub(r"(-?0x[0-9a-fA-F.]+p[+-]?\d+|-?\d+\.\d*(?:e[+-]?\d+)?)f", scale, body)
        assert new_body != body
        text = text[:start] + new_body + text[end:]
    path.write_text(text)
    rehash(art)
    return header


def c_kernels_with(monkeypatch, old: str, new: str) -> None:
    """The trainer's C kernels (learn/kernels) built from their source with ``old``, which must
    occur once, replaced by ``new``, for the rest of the test."""
    from hcexport.learn import kernels

    text = kernels.source_text()
    assert text.count(old) == 1, old
    mutant = text.replace(old, new)
    monkeypatch.setattr(kernels, "library", lambda: kernels.load(mutant))
