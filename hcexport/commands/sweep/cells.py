"""One sweep cell: its record (result.json, checked key by key and against its files before it is
reused, ``reusable``, then measured again, ``recheck``) and its run (``run_cell``: train with
snapshots, compile, verify, evaluate, the record written last), inside a Ray worker."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import stat
import time
from pathlib import Path
from typing import Any

from hcexport import __version__
from hcexport.commands.sweep.options import CELL_FORMAT, MAX_STATE_BYTES, Cell, SweepOptions, config
from hcexport.errors import HcexportError, short_repr
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.learn.config import TrainConfig

# ----------------------------------------------------------------------------- one cell's record

FIGURES = ("returns", "mean_return", "std_return", "distinct_subpolicies", "usage", "verify")
"""What a cell measures of its checkpoint (recheck recomputes them for a reused cell)."""
_NUMBER, _INT, _TEXT, _HASH = "a number", "an integer", "a string", "a sha256 (64 hex digits)"
RESULT_KEYS = {"format": _TEXT, "hcexport_version": _TEXT, "cell": _TEXT, "env": _TEXT, "seed": _INT,
               "subpolicies": _INT, "steps": _INT, "config": "an object", "verify_episodes": _INT,
               "config_sha256": _HASH, "model_sha256": _HASH, "artifact_sha256": _HASH,
               "returns": "a list of numbers", "mean_return": _NUMBER, "std_return": _NUMBER,
               "distinct_subpolicies": _INT, "usage": "a list of integers", "verify": _TEXT,
               "train_seconds": _NUMBER, "wall_seconds": _NUMBER, "updates_per_s": "a number or null",
               "resumed": "true or false", "attempts": _INT, "pid": _INT}
"""result.json's keys, each with what its value must be (a record with any other key is not reused)."""


class _Unusable(Exception):
    """Why a cell's files cannot be reused (one line, said by the caller)."""


def cell_dir(opts: SweepOptions, cell: Cell) -> Path:
    return Path(opts.output) / "cells" / cell.id


def settings(opts: SweepOptions, cell: Cell) -> dict[str, Any]:
    """Everything besides the code that a cell's result depends on: its TrainConfig, verify's
    episodes, and the hcexport version (evaluate's seed and verify's other options are fixed)."""
    return {"format": CELL_FORMAT, "config": dataclasses.asdict(config(opts, cell)),
            "verify_episodes": opts.verify_episodes, "hcexport_version": __version__}


def settings_sha256(s: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of ``settings`` (sorted keys, no spaces, no NaN)."""
    text = json.dumps(s, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _read_small(path: Path, limit: int = MAX_STATE_BYTES) -> bytes:
    """The bytes of a regular file in a cell's folder, never through a symlink, at most ``limit``."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise _Unusable(f"{path.name} is missing") from None
    except OSError as e:
        raise _Unusable(f"{path.name} cannot be read ({e.strerror})") from None
    if stat.S_ISLNK(st.st_mode):
        raise _Unusable(f"{path.name} is a symlink")
    if not stat.S_ISREG(st.st_mode):
        raise _Unusable(f"{path.name} is not a regular file")
    if st.st_size > limit:
        raise _Unusable(f"{path.name} is {st.st_size} bytes, over the {limit}-byte limit")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise _Unusable(f"{path.name} cannot be read ({e.strerror})") from None
    if len(data) > limit:
        raise _Unusable(f"{path.name} is over the {limit}-byte limit")
    return data


def _read_json(path: Path) -> Any:
    def no_constants(c: str) -> None:
        raise ValueError(f"{c} is not JSON")

    data = _read_small(path)
    try:
        return json.loads(data.decode("utf-8"), parse_constant=no_constants)
    except RecursionError:
        raise _Unusable(f"{path.name} is nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as e:
        raise _Unusable(f"{path.name} is not JSON ({' '.join(str(e).split())[:80]})") from None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


def _has_type(v: Any, what: str) -> bool:
    return {_NUMBER: lambda: _is_number(v), _INT: lambda: _is_int(v), _TEXT: lambda: isinstance(v, str),
            _HASH: lambda: isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v) is not None,
            "an object": lambda: isinstance(v, dict),
            "a list of numbers": lambda: isinstance(v, list) and all(_is_number(x) for x in v),
            "a list of integers": lambda: isinstance(v, list) and all(_is_int(x) and x >= 0 for x in v),
            "a number or null": lambda: v is None or _is_number(v),
            "true or false": lambda: isinstance(v, bool)}[what]()


def _show(v: Any) -> str:
    return short_repr(v, 40)


def _setting_differences(r: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """'steps 5, this sweep 300' for each setting a record was made with that this sweep has not."""
    out = []
    was = r["config"] if isinstance(r.get("config"), dict) else {}
    for k, v in now["config"].items():
        if k not in was:
            out.append(f"no {k}, this sweep {_show(v)}")
        elif json.dumps(was[k]) != json.dumps(v):  # 1 and true differ, as do 1 and 1.0
            out.append(f"{k} {_show(was[k])}, this sweep {_show(v)}")
    out += [f"{_show(k)} {_show(v)}, which this sweep has not" for k, v in was.items() if k not in now["config"]]
    for k in ("verify_episodes", "hcexport_version"):
        if k in r and json.dumps(r[k]) != json.dumps(now[k]):
            out.append(f"{k} {_show(r[k])}, this sweep {_show(now[k])}")
    return out


def _check_record(r: Any, opts: SweepOptions, cell: Cell) -> dict[str, Any]:
    """``r`` (result.json's value) as a record of this cell made with this sweep's settings."""
    if not isinstance(r, dict):
        kind = {list: "a list", str: "a string", bool: "true or false"}.get(type(r), "null" if r is None else "a number")
        raise _Unusable(f"result.json holds {kind}, not a cell's record (a JSON object)")
    now = settings(opts, cell)
    if isinstance(r.get("config"), dict):
        diff = _setting_differences(r, now)
        if diff:
            more = f"; and {len(diff) - 3} more" if len(diff) > 3 else ""
            raise _Unusable(f"result.json does not match this sweep ({'; '.join(diff[:3])}{more})")
    if "format" not in r:
        raise _Unusable(f"result.json has no 'format'; expected a cell's record of format {CELL_FORMAT!r}")
    if r["format"] != CELL_FORMAT:
        raise _Unusable(f"result.json has format {_show(r['format'])}, not {CELL_FORMAT!r}")
    missing = [repr(k) for k in RESULT_KEYS if k not in r]
    unknown = sorted(_show(k) for k in r if k not in RESULT_KEYS)
    if missing or unknown:
        said = ([f"lacks {', '.join(missing[:4])}"] if missing else []) + \
            ([f"has unknown keys {', '.join(unknown[:4])}"] if unknown else [])
        raise _Unusable(f"result.json {' and '.join(said)}")
    for k, what in RESULT_KEYS.items():
        if not _has_type(r[k], what):
            raise _Unusable(f"result.json's {k!r} is {_show(r[k])}, expected {what}")
    got = (r["cell"], r["env"], r["seed"], r["subpolicies"], r["steps"])
    want = (cell.id, cell.env, cell.seed, cell.subpolicies, opts.steps)
    if got != want:
        raise _Unusable(f"result.json is the record of {_show(r['cell'])} ({r['env']}, seed {r['seed']}, d_G "
                        f"{r['subpolicies']}, steps {r['steps']}), not of this cell")
    for k in ("verify_episodes", "hcexport_version"):
        if r[k] != now[k]:  # _setting_differences compared them; a forged config hides nothing here
            raise _Unusable(f"result.json's {k} is {_show(r[k])}, this sweep's {_show(now[k])}")
    if r["config_sha256"] != settings_sha256(now):
        raise _Unusable("result.json's config_sha256 is not that of this sweep's settings")
    returns = r["returns"]
    if len(returns) != now["config"]["final_eval_episodes"]:
        raise _Unusable(f"result.json holds {len(returns)} returns, not {now['config']['final_eval_episodes']}")
    if not (math.isclose(r["mean_return"], float(sum(returns)) / len(returns), rel_tol=1e-9, abs_tol=1e-9)):
        raise _Unusable(f"result.json's mean_return {r['mean_return']!r} is not the mean of its returns")
    usage = r["usage"]
    if len(usage) != cell.subpolicies or r["distinct_subpolicies"] != sum(1 for u in usage if u > 0):
        raise _Unusable(f"result.json's usage {_show(usage)} is not of {cell.subpolicies} sub-policies, "
                        f"{r['distinct_subpolicies']} of them used")
    if r["verify"][:4] not in ("PASS", "FAIL") or len(r["verify"]) > 1000:
        raise _Unusable(f"result.json's verify is {_show(r['verify'])}, expected PASS or FAIL...")
    if min(r["std_return"], r["train_seconds"], r["wall_seconds"], r["attempts"] - 1, r["pid"]) < 0:
        raise _Unusable("result.json holds a negative std_return, time, attempts or pid")
    return r


def _within(e: Exception, d: Path) -> str:
    """A reader's message with the cell's folder left out of the paths it names."""
    return str(e).replace(f"checkpoint {str(d / 'model.pt')!r}: ", "").replace(str(d) + os.sep, "")[:200]


def _check_files(d: Path, r: dict[str, Any], cell: Cell) -> None:
    """model.pt and artifact/ are the files ``r`` records: the checkpoint loads through
    checkpoint.load (a safe, valid checkpoint of this task and d_G) with the recorded sha256; the
    artifact loads through artifact.load (each file against its manifest), its manifest has the
    recorded sha256, and its arrays are the checkpoint's, bit for bit."""
    from hcexport.formats import artifact, checkpoint

    model, art_dir = d / "model.pt", d / "artifact"
    for p in (model, art_dir):
        if p.is_symlink():
            raise _Unusable(f"{p.name}{'/' if p == art_dir else ''} is a symlink")
        if not p.exists():
            raise _Unusable(f"{p.name}{'/' if p == art_dir else ''} is missing")
    try:
        ckpt = checkpoint.load(model)
    except HcexportError as e:
        raise _Unusable(f"model.pt cannot be loaded ({_within(e, d)})") from None
    if ckpt.sha256 != r["model_sha256"]:
        raise _Unusable(f"model.pt is not the checkpoint result.json records (sha256 {ckpt.sha256[:12]}..., "
                        f"recorded {r['model_sha256'][:12]}...)")
    if (ckpt.task.env, ckpt.arch.num_subpolicies) != (cell.env, cell.subpolicies):
        raise _Unusable(f"model.pt is a checkpoint of {ckpt.task.env} with d_G {ckpt.arch.num_subpolicies}")
    try:
        art = artifact.load(art_dir)
    except HcexportError as e:
        raise _Unusable(f"artifact/ cannot be loaded ({_within(e, art_dir)})") from None
    digest = hashlib.sha256(art.files[artifact.MANIFEST]).hexdigest()
    if digest != r["artifact_sha256"]:
        raise _Unusable(f"artifact/ is not the one result.json records (manifest sha256 {digest[:12]}..., "
                        f"recorded {r['artifact_sha256'][:12]}...)")
    diff = artifact.differences(checkpoint.to_policy(ckpt), art.policy)
    if diff:
        raise _Unusable(f"artifact/ is not model.pt's: {diff[0][:160]}")


def reusable(opts: SweepOptions, cell: Cell) -> tuple[dict[str, Any] | None, str]:
    """(the cell's record, "") when its result.json, model.pt and artifact/ check out for this
    sweep; (None, why not) when a result.json is there but they do not; (None, "") when there is
    no result.json (an unfinished cell). Never raises for what the folder holds."""
    path = cell_dir(opts, cell) / "result.json"
    if not os.path.lexists(path):
        return None, ""
    try:
        r = _check_record(_read_json(path), opts, cell)
        _check_files(path.parent, r, cell)
    except _Unusable as e:
        return None, str(e)
    except Exception as e:  # noqa: BLE001  (whatever else the folder holds: a reason to rerun, not a traceback)
        return None, f"result.json cannot be checked ({type(e).__name__}: {' '.join(str(e).split())[:120]})"
    return r, ""


def _figures(opts: SweepOptions, cell: Cell, cfg: TrainConfig, d: Path) -> dict[str, Any]:
    """Verify the artifact against the checkpoint, evaluate the checkpoint: the cell's FIGURES.
    Both are deterministic (fixed task seeds), so a reused cell's are recomputed exactly."""
    from hcexport.commands.verify.run import VerifyOptions
    from hcexport.commands.verify.run import run as verify
    from hcexport.pipeline.evaluate import checkpoint_returns

    model = d / "model.pt"
    try:
        ver = verify(VerifyOptions(env=cell.env, model=model, artifact=d / "artifact", episodes=opts.verify_episodes))
        verdict = "PASS" if ver.report["passed"] else "FAIL"
    except HcexportError as e:
        verdict = f"FAIL: {e}"
    ev = checkpoint_returns(str(model), env=cell.env, episodes=cfg.final_eval_episodes, seed=0)
    return {"returns": ev["returns"], "mean_return": ev["mean"], "std_return": ev["std"],
            "distinct_subpolicies": int(sum(1 for u in ev["usage"] if u > 0)), "usage": ev["usage"],
            "verify": verdict}


def _summary(f: dict[str, Any]) -> str:
    return f"return {f['mean_return']:.1f}, verify {f['verify'][:4]}"


def recheck(opts: SweepOptions, cell: Cell, r: dict[str, Any]) -> str | None:
    """Run a reusable cell's verification and evaluation again; None if they give the figures
    its record holds, else why not (one line)."""
    import torch

    cfg = config(opts, cell)
    torch.set_num_threads(cfg.threads)  # as train left it when the cell measured them
    now = _figures(opts, cell, cfg, cell_dir(opts, cell))
    same = (len(now["returns"]) == len(r["returns"])
            and all(math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-9) for a, b in zip(now["returns"], r["returns"]))
            and now["usage"] == r["usage"] and now["verify"][:4] == r["verify"][:4])
    return None if same else f"result.json records {_summary(r)}, its checkpoint gives {_summary(now)}"


# ----------------------------------------------------------------------------- one cell

def _status(d: Path, text: str, step: int | None = None) -> None:
    """The cell's status file: what it is doing, its step, and the worker's pid."""
    atomic_write_bytes(d / "status.json",
                       json.dumps({"status": text, "step": step, "pid": os.getpid(), "time": time.time()}).encode())


def _read_attempts(path: Path) -> int:
    """The attempts a cell has had (0 for a missing or garbled attempts file)."""
    try:
        text = _read_small(path, 32).decode("ascii").strip()
    except (_Unusable, UnicodeDecodeError):
        return 0
    return min(int(text), 10**6) if text.isdigit() else 0


def run_cell(opts: SweepOptions, cell: Cell) -> tuple[dict[str, Any], str | None]:
    """(the cell's result, a line to tell the user or None). A reusable cell (``reusable``, then
    ``recheck``) is read back; any other is trained (resuming from its snapshot unless a stale
    record was found: then from scratch), compiled, verified and evaluated, and its result.json
    written last. Runs inside a Ray worker."""
    from hcexport.formats import snapshot
    from hcexport.formats.fsutil import sha256_file
    from hcexport.learn.train import train
    from hcexport.pipeline.compile import compile_file

    d = cell_dir(opts, cell)
    d.mkdir(parents=True, exist_ok=True)
    done = d / "result.json"
    old, why = reusable(opts, cell)
    note = None
    if old is not None:
        again = recheck(opts, cell, old)
        if again is None:
            return old, None
        why, note = again, f"cell {cell.id}: {again}; ran it again"
    cfg = config(opts, cell)
    model = d / "model.pt"
    attempts_file = d / "attempts"
    if why:  # a stale or forged record: nothing of that run is resumed or counted (a retry resumes this one)
        done.unlink(missing_ok=True)
        snapshot.path_for(model).unlink(missing_ok=True)
        attempts_file.unlink(missing_ok=True)
    resumed = snapshot.path_for(model).exists()
    attempts = _read_attempts(attempts_file) + 1
    atomic_write_bytes(attempts_file, str(attempts).encode())
    t0 = time.perf_counter()

    def progress(step: int, row: dict[str, Any] | None) -> None:
        if step % 200 == 0 or row is not None:
            _status(d, f"training {step}/{cfg.steps}", step)

    row = train(cfg, model, command=f"hcexport sweep cell {cell.id}", progress=progress, resume=resumed)
    train_s = time.perf_counter() - t0
    _status(d, "compiling")
    compile_file(model, d / "artifact", target="c", force=True)
    _status(d, "verifying and evaluating")
    figures = _figures(opts, cell, cfg, d)
    now = settings(opts, cell)
    result = {"format": CELL_FORMAT, "hcexport_version": __version__, "cell": cell.id, "env": cell.env,
              "seed": cell.seed, "subpolicies": cell.subpolicies, "steps": cfg.steps, "config": now["config"],
              "verify_episodes": opts.verify_episodes, "config_sha256": settings_sha256(now),
              "model_sha256": sha256_file(model), "artifact_sha256": sha256_file(d / "artifact" / "manifest.json"),
              **figures, "train_seconds": round(train_s, 1), "wall_seconds": round(time.perf_counter() - t0, 1),
              "updates_per_s": row.get("updates_per_s"), "resumed": resumed, "attempts": attempts,
              "pid": os.getpid()}
    atomic_write_bytes(done, (json.dumps(result, indent=2) + "\n").encode())
    _status(d, "done")
    return result, note
