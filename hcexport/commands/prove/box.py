"""`prove --box`: the box a proof is over, and where it came from.

    training               the policy's training ranges (the default)
    episodes:N[:SEED]      the range of N episodes of the policy in its task, task seeds SEED ..
                           SEED + N - 1 (SEED 0 by default): the first ceil(N / 2) deterministic,
                           the rest with action noise, the recipe of compile --ranges-from-episodes
                           (hcexport.sim.ranges), so episodes:20 is the bundled checkpoints'
                           training box again
    union:BOX,BOX,...      the smallest box holding every BOX listed, each any form above but a
                           union (a union is flat: the commas are its own)
    FILE.json              a list of [lo, hi] per feature, or an object of feature name: [lo, hi]

A file whose name starts with ``episodes:`` or ``union:``, or equals ``training``, is named with a
folder in front (``./union:1.json``); a file inside a union cannot have a comma in its name.
Everything is parsed and every file read before any episode runs, so a bad spec costs nothing.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.analysis import domain as dm
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sim import envs

MAX_BOX_BYTES = 1 << 20
MAX_EPISODES = 10_000
"""As compile --ranges-from-episodes (hcexport.sim.ranges.MAX_EPISODES)."""
MAX_UNION = 64
"""Boxes one union may list."""
FORMS = "training, episodes:N[:SEED], union:BOX,... or a JSON file"
_FORM = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*:")

FLOAT32_MAX = float(np.finfo(np.float32).max)
"""The largest bound a box may give: an observation is float32, so a bound beyond its range
describes no observation (and would overflow the analysis's float64 products and samplers)."""
MAX_INT_DIGITS = 39
"""The most digits an integer bound may have (FLOAT32_MAX has 39); a longer one is refused as
text, before Python converts it (json's own limit, 4,300 digits, raises)."""


@dataclass(frozen=True)
class BoxSpec:
    """One parsed ``--box`` form; a file's bounds are read when it is parsed."""

    text: str
    kind: str
    """"training", "episodes", "file" or "union"."""
    episodes: int = 0
    seed: int = 0
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    parts: tuple[BoxSpec, ...] = ()


def _bounded_int(text: str) -> int:
    """json's parse_int: refuse an integer too long for any float32 before converting it."""
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise BadInput(f"--box holds an integer of {digits} digits, outside float32's range "
                       f"(|bound| <= {FLOAT32_MAX:.8g}): an observation is float32")
    return int(text)


def _finite_pair(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise BadInput(f"{where} is {json.dumps(value)[:40]}, expected [lo, hi]")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise BadInput(f"{where} holds {json.dumps(v)[:40]}, expected a number")
        if isinstance(v, float) and not math.isfinite(v):
            raise BadInput(f"{where} holds {v!r}, expected a finite number")
        if abs(v) > FLOAT32_MAX:  # an int is compared exactly, never converted first
            raise BadInput(f"{where} holds {float(v):.8g}, outside float32's range (|bound| <= {FLOAT32_MAX:.8g}): "
                           "an observation is float32")
        out.append(float(v))
    if out[0] > out[1]:
        raise BadInput(f"{where} has lo {out[0]!r} > hi {out[1]!r}")
    return out[0], out[1]


def read_box(path: Path, policy: PiecewiseLinearPolicy) -> tuple[np.ndarray, np.ndarray]:
    """A box file: a JSON list of one [lo, hi] per feature, in order, or an object mapping every
    feature name to [lo, hi]."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise BadInput(f"--box {str(path)!r}: {e.strerror or e}") from None
    if len(raw) > MAX_BOX_BYTES:
        raise BadInput(f"--box {str(path)!r} is {len(raw)} bytes, over the limit of {MAX_BOX_BYTES}")

    def constant(name: str) -> float:
        raise BadInput(f"--box {str(path)!r} holds {name}, expected finite numbers")

    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=constant, parse_int=_bounded_int)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise BadInput(f"--box {str(path)!r} is not JSON: {str(e).splitlines()[0][:80]}") from None
    names = policy.feature_names
    if isinstance(data, dict):
        unknown = sorted(str(k) for k in data if k not in names)
        if unknown:
            raise BadInput(f"--box names feature {unknown[0][:40]!r}, which the policy does not have")
        missing = [n for n in names if n not in data]
        if missing:
            raise BadInput(f"--box gives {len(data)} of the policy's {len(names)} features; {missing[0]!r} is missing")
        pairs = [_finite_pair(data[n], f"--box feature {n!r}") for n in names]
    elif isinstance(data, list):
        if len(data) != len(names):
            raise BadInput(f"--box gives {len(data)} features; the policy has {len(names)}")
        pairs = [_finite_pair(v, f"--box feature {i} ({names[i]!r})") for i, v in enumerate(data)]
    else:
        raise BadInput(f"--box {str(path)!r} is a JSON {type(data).__name__}, expected a list of [lo, hi] "
                       "or an object of feature name: [lo, hi]")
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _count(text: str, what: str, value: str, low: int, high: int) -> int:
    """An integer written in plain digits, low <= it <= high (its digits are counted before
    Python converts it, so a 5,000-digit N costs nothing)."""
    if not re.fullmatch(r"[0-9]{1,20}", value) or not low <= int(value) <= high:
        raise BadInput(f"--box {text[:60]!r}: {what} is {value[:24]!r}, expected an integer in {low} .. {high}")
    return int(value)


def _episodes(text: str) -> BoxSpec:
    parts = text.split(":")
    if len(parts) < 2 or len(parts) > 3:
        raise BadInput(f"--box {text[:60]!r}: expected episodes:N or episodes:N:SEED")
    n = _count(text, "N", parts[1], 1, MAX_EPISODES)
    seed = _count(text, "SEED", parts[2], 0, envs.MAX_SEED - n + 1) if len(parts) == 3 else 0
    return BoxSpec(text, "episodes", episodes=n, seed=seed)


def parse(text: object, policy: PiecewiseLinearPolicy) -> BoxSpec:
    """The ``--box`` value, checked (every file read) before anything runs."""
    if not isinstance(text, str) or not text:
        raise BadInput(f"--box is {text!r}, expected {FORMS}")
    if text.startswith("union:") or text == "union":
        items = text[len("union:"):].split(",") if text != "union" else []
        if not any(items):
            raise BadInput(f"--box {text[:60]!r} names no box; expected union:BOX,BOX,..., each training, "
                           "episodes:N[:SEED] or a JSON file")
        if len(items) > MAX_UNION:
            raise BadInput(f"--box {text[:60]!r} lists {len(items)} boxes, over the limit of {MAX_UNION}")
        parts = []
        for i, item in enumerate(items, 1):
            if not item:
                raise BadInput(f"--box {text[:60]!r}: box {i} of the union is empty")
            if item.startswith("union:") or item == "union":
                raise BadInput(f"--box union: box {i} of the union, {item[:200]!r}, is a union itself; "
                               "a union is flat (list every box in one union:BOX,BOX,...)")
            parts.append(_single(item, policy))
        return BoxSpec(text, "union", parts=tuple(parts))
    return _single(text, policy)


def _single(text: str, policy: PiecewiseLinearPolicy) -> BoxSpec:
    if text == "training":
        policy.need_ranges("a proof over the training box")
        return BoxSpec(text, "training")
    if text == "episodes" or text.startswith("episodes:"):
        return _episodes(text)
    path = Path(text)
    if _FORM.match(text) and not path.exists():
        raise BadInput(f"--box {text[:60]!r}: unknown form {text.split(':')[0][:24]!r}; expected {FORMS}")
    low, high = read_box(path, policy)
    return BoxSpec(text, "file", low=low, high=high)


def describe(spec: BoxSpec, policy: PiecewiseLinearPolicy) -> str:
    """Where the box came from, in words."""
    if spec.kind == "training":
        r = policy.need_ranges("a proof over the training box")
        return f"training ranges ({r.source})"
    if spec.kind == "episodes":
        n = spec.episodes
        return (f"the range of episodes:{n} (task seeds {spec.seed} .. {spec.seed + n - 1}: {(n + 1) // 2} "
                f"deterministic, {n // 2} with action noise; the recipe of compile --ranges-from-episodes)")
    if spec.kind == "file":
        return f"box file {Path(spec.text).name}"
    return "the smallest box holding " + "; ".join(describe(p, policy) for p in spec.parts)


def name(spec: BoxSpec) -> str:
    """The box in a few words, for every verdict line."""
    if spec.kind == "training":
        return "the training box"
    if spec.kind == "file":
        return f"the box of {Path(spec.text).name}"
    return f"the box {spec.text[:80]}" if spec.kind == "union" else f"the box of {spec.text[:80]}"


def bounds(spec: BoxSpec, policy: PiecewiseLinearPolicy) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """(low, high, one record per part: its spec, source and bounds), running any episodes."""
    if spec.kind == "union":
        got = [bounds(p, policy) for p in spec.parts]
        low = np.min([g[0] for g in got], axis=0)
        high = np.max([g[1] for g in got], axis=0)
        return low, high, [g[2][0] for g in got]
    if spec.kind == "training":
        r = policy.need_ranges("a proof over the training box")
        low, high = r.min.astype(np.float64), r.max.astype(np.float64)
    elif spec.kind == "episodes":
        from hcexport.sim import ranges

        m = ranges.measure(policy, spec.episodes, spec.seed)
        low, high = m.min.astype(np.float64), m.max.astype(np.float64)
    else:
        assert spec.low is not None and spec.high is not None
        low, high = spec.low, spec.high
    return low, high, [{"box": spec.text, "source": describe(spec, policy), "low": low.tolist(),
                        "high": high.tolist()}]


def check_runnable(spec: BoxSpec, policy: PiecewiseLinearPolicy) -> None:
    """A box of episodes needs the policy's own task, with its observation contract."""
    kinds = {spec.kind} | {p.kind for p in spec.parts}
    if "episodes" in kinds:
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)


def domain(spec: BoxSpec, policy: PiecewiseLinearPolicy,
           circles: tuple[tuple[int, int], ...]) -> tuple[dm.Domain, list[dict[str, Any]]]:
    """The domain of the proof, with the task's cos/sin pairs on the unit circle, and its parts."""
    low, high, parts = bounds(spec, policy)
    return dm.Domain(low, high, tuple(dm.Circle(i, j) for i, j in circles), describe(spec, policy)), parts
