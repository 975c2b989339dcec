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


class PlantNotApplied(AssertionError):
    """A planted fault that changed nothing: its search text is gone or its edit is a no-op. A test
    that fails with this has not shown anything about the behaviour it is there to check."""


def replace_once(text: str, old: str, new: str) -> str:
    """``text`` with its one occurrence of ``old`` replaced (PlantNotApplied if there is not
    exactly one, or if the replacement changes nothing)."""
    if text.count(old) != 1 or old == new:
        raise PlantNotApplied(f"{text.count(old)} occurrences of the plant's text {old[:60]!r}; expected 1")
    return text.replace(old, new)


def _edit_npy(art: Path, name: str, fn) -> None:
    a = np.load(art / name, allow_pickle=False)
    b = fn(a.copy()).astype("<f4")
    if a.shape == b.shape and np.array_equal(a.view(np.uint32), b.view(np.uint32)):
        raise PlantNotApplied(f"the edit of {name} left every value as it was")
    np.save(art / name, b, allow_pickle=False)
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
    if not found:
        raise PlantNotApplied("coefficient array not found in the header")

    def scale(mm: re.Match) -> str:
        v = float.fromhex(mm.group(1)) if mm.group(1).lower().startswith(("0x", "-0x")) else float(mm.group(1))
        return f"{float(np.float32(v * factor + 0.01)).hex()}f"

    for m in reversed(found):  # from the end, so earlier offsets stay valid
        start = m.end()
        end = text.index(";", start)
        body = text[start:end]
        new_body = re.sub(r"(-?0x[0-9a-fA-F.]+p[+-]?\d+|-?\d+\.\d*(?:e[+-]?\d+)?)f", scale, body)
        if new_body == body:
            raise PlantNotApplied("no literal of the coefficient table was changed")
        text = text[:start] + new_body + text[end:]
    path.write_text(text)
    rehash(art)
    return header


C_KERNEL_FAULTS = {
    # name: (text of c_runtime/learn/sac_kernels.c, what the fault puts in its place)
    "entropy bonus left out of the gradient": ("g_p[m] = lambda_assig * (", "g_p[m] = 0.0f * ("),
    "tanh correction's gradient of the wrong sign": ("(-r / sd + 2.0f - 4.0f * sigmoid",
                                                     "(-r / sd - 2.0f + 4.0f * sigmoid"),
    "the squashing's gradient left out of the action's": ("* (1.0f - act * act)", "* 1.0f"),
    "mu's own gradient through r left out": ("float g_mu = g_logp * (r / sd) + g_u;", "float g_mu = g_u;"),
    "std's gradient without the noise path": ("+ g_u * noise[o];", ";"),
    "log-sigma's squashing left out": ("* (1.0f - t * t);", ";"),
    "softmax's backward left out (the hard one-hot's gradient)":
        ("gl[m] = s[m] * (g_onehot[m] - dot) / tau;", "gl[m] = g_onehot[m] / tau;"),
    "temperature left out": ("(g_onehot[m] - dot) / tau;", "(g_onehot[m] - dot);"),
    "the Gaussian's constant left out of the log-probability":
        ("s1 += -0.5f * r * r - logf(sd) - half_log_2pi;", "s1 += -0.5f * r * r - logf(sd);"),
    "a tie's gradient all to Q1": ("q1[b] == q2[b] ? g / 2.0f : 0.0f;\n        grad_q[B + b]",
                                   "q1[b] == q2[b] ? g : 0.0f;\n        grad_q[B + b]"),
    "alpha's gradient of the wrong sign": ("*g_log_alpha = alpha *", "*g_log_alpha = -alpha *"),
    "TD target without the entropy term": ("(tq - alpha * next_logp[b])", "(tq)"),
    "Adam's second bias correction left out": ("(sqrtf(vi) / bc2_sqrt + e)", "(sqrtf(vi) + e)"),
    "Adam's weight decay left out": ("float gi = wd != 0.0f ? g[i] + wd * p[i] : g[i];", "float gi = g[i];"),
    "Adam's step counts: only the first kept": ("for (long s = 0; s < S; s++) steps[s] += 1.0f;",
                                                "steps[0] += 1.0f;"),
    "Polyak step that keeps all of the target": ("const float keep = 1.0f - tau;", "const float keep = 1.0f;"),
}


def c_kernels_with(monkeypatch, fault: str) -> None:
    """The trainer's C kernels (learn/kernels) built, for the rest of the test, from their source
    with C_KERNEL_FAULTS[fault] planted (its text must occur once)."""
    from hcexport.learn import kernels

    old, new = C_KERNEL_FAULTS[fault]
    mutant = replace_once(kernels.source_text(), old, new)
    monkeypatch.setattr(kernels, "library", lambda: kernels.load(mutant))
