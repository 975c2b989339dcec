"""`hcexport sweep`: a grid of runs (task x seed x d_G), each cell one Ray task.

    hcexport sweep --envs cartpole_swingup,walker_walk --seeds 0-4 --subpolicies 4,8,64 --steps N -o DIR

A cell trains with snapshots (hcexport.learn.train, DIR/cells/ID/model.pt and its
model.snapshot.pt), then compiles the checkpoint to C, verifies it in MuJoCo and evaluates it,
and writes DIR/cells/ID/result.json last, atomically. Running the same command again skips
cells with a result and resumes the others from their snapshots; a worker killed mid-cell is
retried by Ray (``max_retries``), and the retry resumes from the snapshot too. With no
``address``, ``ray.init()`` starts a local cluster on this machine; with one, it joins that
cluster. Ray is imported here only, inside ``run``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hcexport.errors import BadInput, HcexportError
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.learn.config import TrainConfig
from hcexport.sim import envs

SWEPT = ("env", "seed", "subpolicies", "steps", "threads")
"""TrainConfig fields the sweep sets itself (every other field is a flag shared by all cells)."""
MAX_RETRIES = 3
"""Times Ray reruns a cell whose worker died (each retry resumes from the snapshot)."""
MAX_CELLS = 10_000


@dataclass(frozen=True)
class Cell:
    env: str
    seed: int
    subpolicies: int

    @property
    def id(self) -> str:
        return f"{self.env}-seed{self.seed}-hc{self.subpolicies}"


@dataclass(frozen=True)
class SweepOptions:
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    subpolicies: tuple[int, ...]
    steps: int
    output: Path
    address: str | None = None
    cpus_per_trial: float = 1.0
    verify_episodes: int = 2
    train: dict[str, Any] = field(default_factory=dict)
    """Every other TrainConfig field, the same for all cells."""

    def cells(self) -> list[Cell]:
        return [Cell(e, s, d) for e in self.envs for s in self.seeds for d in self.subpolicies]


def parse_seeds(text: str) -> tuple[int, ...]:
    """"0-4" (inclusive) or "0,3,7"."""
    text = text.strip()
    m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", text)
    if m:
        lo, hi = int(m.group(1)), int(m.group(2))
        if lo > hi:
            raise BadInput(f"--seeds {text!r}: the range runs backwards ({lo} > {hi}); write it as {hi}-{lo}")
        seeds = tuple(range(lo, hi + 1))
    else:
        try:
            seeds = tuple(int(w) for w in text.split(",") if w.strip())
        except ValueError:
            raise BadInput(f"--seeds {text!r}: expected a range A-B or comma-separated integers") from None
    if not seeds:
        raise BadInput("--seeds is empty")
    if len(set(seeds)) != len(seeds):
        raise BadInput(f"--seeds {text!r} repeats a seed")
    for s in seeds:
        envs.check_seeds(s, 1, "--seeds")
    return seeds


def parse_subpolicies(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(w) for w in text.split(",") if w.strip())
    except ValueError:
        raise BadInput(f"--subpolicies {text!r}: expected comma-separated integers") from None
    if not out:
        raise BadInput("--subpolicies is empty")
    bad = next((d for d in out if d < 1), None)
    if bad is not None:
        raise BadInput(f"--subpolicies {text!r} holds {bad}; every d_G must be >= 1")
    if len(set(out)) != len(out):
        raise BadInput(f"--subpolicies {text!r} repeats a value")
    return out


def parse_envs(text: str) -> tuple[str, ...]:
    out = tuple(w.strip() for w in text.split(",") if w.strip())
    if not out:
        raise BadInput("--envs is empty")
    for e in out:
        envs.resolve(e)  # one line naming an unknown task
    if len(set(out)) != len(out):
        raise BadInput(f"--envs {text!r} repeats a task")
    return out


def config(opts: SweepOptions, cell: Cell) -> TrainConfig:
    threads = max(1, int(math.floor(opts.cpus_per_trial)))
    return TrainConfig(**{**opts.train, "env": cell.env, "seed": cell.seed, "subpolicies": cell.subpolicies,
                          "steps": opts.steps, "threads": threads})


def check(opts: SweepOptions) -> None:
    """Refuse a bad grid before Ray starts (each cell's TrainConfig is validated as train does)."""
    from hcexport.learn.train import _validate as validate

    if isinstance(opts.cpus_per_trial, bool) or not isinstance(opts.cpus_per_trial, (int, float)) \
            or not math.isfinite(opts.cpus_per_trial) or opts.cpus_per_trial <= 0:
        raise BadInput(f"--cpus-per-trial is {opts.cpus_per_trial!r}, expected a number > 0")
    if isinstance(opts.verify_episodes, bool) or not isinstance(opts.verify_episodes, int) or opts.verify_episodes < 1:
        raise BadInput(f"--verify-episodes is {opts.verify_episodes!r}, expected an integer >= 1")
    cells = opts.cells()
    if len(cells) > MAX_CELLS:
        raise BadInput(f"the grid has {len(cells)} cells, over the limit of {MAX_CELLS}")
    for cell in cells:
        validate(config(opts, cell))
    out = Path(opts.output)
    if out.exists() and not out.is_dir():
        raise BadInput(f"-o {str(out)!r} exists and is not a folder")
    if not out.parent.is_dir():
        raise BadInput(f"-o {str(out)!r}: folder {str(out.parent)!r} does not exist")


# ----------------------------------------------------------------------------- one cell

def _status(cell_dir: Path, text: str, step: int | None = None) -> None:
    """The cell's status file: what it is doing, its step, and the worker's pid."""
    atomic_write_bytes(cell_dir / "status.json",
                       json.dumps({"status": text, "step": step, "pid": os.getpid(), "time": time.time()}).encode())


def run_cell(opts: SweepOptions, cell: Cell) -> dict[str, Any]:
    """Train (resuming from a snapshot if one is there), compile, verify, evaluate; write
    result.json. Runs inside a Ray worker; returns the result."""
    from hcexport.commands import evaluate
    from hcexport.commands.compile import compile_file
    from hcexport.commands.verify.run import VerifyOptions
    from hcexport.commands.verify.run import run as verify
    from hcexport.formats import snapshot
    from hcexport.learn.train import train

    cell_dir = Path(opts.output) / "cells" / cell.id
    cell_dir.mkdir(parents=True, exist_ok=True)
    done = cell_dir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    cfg = config(opts, cell)
    model = cell_dir / "model.pt"
    resumed = snapshot.path_for(model).exists()
    attempts_file = cell_dir / "attempts"
    attempts = int(attempts_file.read_text()) + 1 if attempts_file.exists() else 1
    atomic_write_bytes(attempts_file, str(attempts).encode())
    t0 = time.perf_counter()

    def progress(step: int, row: dict[str, Any] | None) -> None:
        if step % 200 == 0 or row is not None:
            _status(cell_dir, f"training {step}/{cfg.steps}", step)

    row = train(cfg, model, command=f"hcexport sweep cell {cell.id}", progress=progress, resume=resumed)
    train_s = time.perf_counter() - t0
    _status(cell_dir, "compiling")
    compile_file(model, cell_dir / "artifact", target="c", force=True)
    _status(cell_dir, "verifying")
    try:
        ver = verify(VerifyOptions(env=cell.env, model=model, artifact=cell_dir / "artifact",
                                   episodes=opts.verify_episodes))
        verdict = "PASS" if ver.report["passed"] else "FAIL"
    except HcexportError as e:
        verdict = f"FAIL: {e}"
    _status(cell_dir, "evaluating")
    ev = evaluate.run(str(model), env=cell.env, episodes=cfg.final_eval_episodes, seed=0)
    result = {"cell": cell.id, "env": cell.env, "seed": cell.seed, "subpolicies": cell.subpolicies,
              "steps": cfg.steps, "config": dataclasses.asdict(cfg),
              "returns": ev["returns"], "mean_return": ev["mean"], "std_return": ev["std"],
              "distinct_subpolicies": int(sum(1 for u in ev["usage"] if u > 0)), "usage": ev["usage"],
              "verify": verdict, "train_seconds": round(train_s, 1),
              "wall_seconds": round(time.perf_counter() - t0, 1), "updates_per_s": row.get("updates_per_s"),
              "resumed": resumed, "attempts": attempts, "pid": os.getpid()}
    atomic_write_bytes(done, (json.dumps(result, indent=2) + "\n").encode())
    _status(cell_dir, "done")
    return result


# ----------------------------------------------------------------------------- the grid

CONNECT_TIMEOUT = 5.0
"""Seconds to wait for an --address to accept a TCP connection before giving up on it."""


def _reachable(address: str) -> None:
    """Refuse an --address nothing answers at, before Ray would retry it for minutes."""
    import socket

    text = address.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise BadInput(f"--address {address!r}: expected HOST:PORT (or ray://HOST:PORT)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT):
            pass
    except OSError as e:
        raise BadInput(f"cannot reach the Ray cluster at {address!r}: {e.strerror or e}") from None


def _init_ray(address: str | None, num_cpus: int | None) -> Any:
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")  # no INFO lines from Ray's C++ core
    if address:
        _reachable(address)
    import ray

    try:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    except Exception as e:  # noqa: BLE001  (Ray raises ConnectionError, RuntimeError, ValueError...)
        ray.shutdown()
        where = f"the Ray cluster at {address!r}" if address else "a local Ray cluster"
        first = " ".join(str(e).split())[:160]
        raise BadInput(f"cannot reach {where}: {first}") from None
    return ray


def run(opts: SweepOptions, on_update: Callable[[dict[str, str]], None] | None = None) -> list[dict[str, Any]]:
    """Run every cell (finished ones are read back, not rerun); return their results in grid
    order. ``on_update(status per cell id)`` is called as cells progress."""
    check(opts)
    out = Path(opts.output)
    cells = opts.cells()
    ray = _init_ray(opts.address, None)
    try:
        out.mkdir(exist_ok=True)
        remote = ray.remote(num_cpus=opts.cpus_per_trial, max_retries=MAX_RETRIES)(run_cell)
        pending = {remote.remote(opts, c): c for c in cells}
        results: dict[str, dict[str, Any]] = {}
        failures: dict[str, str] = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    results[cell.id] = ray.get(ref)
                except Exception as e:  # noqa: BLE001  (a cell's own error, wrapped by Ray)
                    failures[cell.id] = " ".join(str(getattr(e, "cause", None) or e).split())[:200]
            if on_update:
                on_update(statuses(out, cells, results, failures))
    finally:
        ray.shutdown()
    from hcexport.commands.sweep import report

    report.write(out, cells, results, failures)
    if failures:
        first = next(iter(failures))
        raise HcexportError(f"{len(failures)} of {len(cells)} cells failed; {first}: {failures[first]}")
    return [results[c.id] for c in cells]


def statuses(out: Path, cells: list[Cell], results: dict, failures: dict) -> dict[str, str]:
    """Per cell: done (with its return), failed, or what its status file says."""
    st = {}
    for c in cells:
        if c.id in results:
            st[c.id] = f"done: return {results[c.id]['mean_return']:.1f}, verify {results[c.id]['verify'][:4]}"
        elif c.id in failures:
            st[c.id] = "failed"
        else:
            f = out / "cells" / c.id / "status.json"
            try:
                st[c.id] = json.loads(f.read_text())["status"]
            except (OSError, ValueError, KeyError):
                st[c.id] = "pending"
    return st
