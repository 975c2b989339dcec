"""`hcexport sweep`: a grid of runs (task x seed x d_G), each cell one Ray task.

    hcexport sweep --envs cartpole_swingup,walker_walk --seeds 0-4 --subpolicies 4,8,64 --steps N -o DIR

A cell trains with snapshots (hcexport.learn.train, DIR/cells/ID/model.pt and its
model.snapshot.pt), then compiles the checkpoint to C, verifies it in MuJoCo and evaluates it,
and writes DIR/cells/ID/result.json last, atomically. A worker killed mid-cell is retried by
Ray (``max_retries``), and the retry resumes from the snapshot.

Running the same command again reuses a finished cell only when what it reuses checks out
(``reusable``): result.json is a well-formed record (CELL_FORMAT) of this cell, made with this
sweep's settings (``config_sha256``: the cell's TrainConfig, --verify-episodes and the hcexport
version), and model.pt and artifact/ are the files it records (``model_sha256``, which
checkpoint.load recomputes from the bytes it checks; ``artifact_sha256``, the manifest's, which
artifact.load checks every other file against), the artifact being the checkpoint's own arrays.
Its verification and evaluation are then run again (``recheck``: both deterministic) and must
give the figures it records. Anything else (another run's result, a forged one, a missing or
replaced file, `{}`, garbage, a symlink) is one line, "cell ID: WHY; running it again", and the
cell is trained again from scratch. Unfinished cells resume from their snapshots.

With no ``address``, ``ray.init()`` starts a local cluster on this machine; with one, it joins
that cluster. Ray is imported here only, inside ``run``, and says nothing: its C++ core and its
Python loggers stay off the terminal, a local cluster gets a fresh token in RAY_AUTH_TOKEN
rather than writing ~/.ray/auth_token (and saying so), and the workers' output stays in Ray's
session logs.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hcexport.commands.sweep.cells import FIGURES as FIGURES
from hcexport.commands.sweep.cells import RESULT_KEYS as RESULT_KEYS
from hcexport.commands.sweep.cells import _read_attempts as _read_attempts
from hcexport.commands.sweep.cells import _read_json, _summary, _Unusable, reusable, run_cell
from hcexport.commands.sweep.cells import cell_dir as cell_dir
from hcexport.commands.sweep.cells import recheck as recheck
from hcexport.commands.sweep.cells import settings as settings
from hcexport.commands.sweep.cells import settings_sha256 as settings_sha256
from hcexport.commands.sweep.options import CELL_FORMAT as CELL_FORMAT
from hcexport.commands.sweep.options import MAX_CELLS as MAX_CELLS
from hcexport.commands.sweep.options import MAX_RETRIES, Cell, SweepOptions, check
from hcexport.commands.sweep.options import MAX_STATE_BYTES as MAX_STATE_BYTES
from hcexport.commands.sweep.options import SWEPT as SWEPT
from hcexport.commands.sweep.options import config as config
from hcexport.commands.sweep.options import parse_envs as parse_envs
from hcexport.commands.sweep.options import parse_seeds as parse_seeds
from hcexport.commands.sweep.options import parse_subpolicies as parse_subpolicies
from hcexport.errors import BadInput, HcexportError, short_repr

# ----------------------------------------------------------------------------- the grid

CONNECT_TIMEOUT = 5.0
"""Seconds to wait for an --address to accept a TCP connection before giving up on it."""
_LABEL = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
"""One label of a host name (RFC 1123): letters, digits and inner hyphens, at most 63."""


def split_address(address: str) -> tuple[str, int]:
    """(host, port) of an --address HOST:PORT or ray://HOST:PORT; the host a DNS name, an IPv4
    address or an IPv6 address in brackets. One line for anything else (never an encoder's error)."""
    shown = short_repr(address, 60)
    text = address.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not port or not host:
        raise BadInput(f"--address {shown}: expected HOST:PORT (or ray://HOST:PORT)")
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and 1 <= int(port) <= 65535):
        raise BadInput(f"--address {shown}: port {short_repr(port, 20)} is not a number from 1 to 65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise BadInput(f"--address {shown}: {short_repr(host, 50)} is not an IPv6 address") from None
        return host[1:-1], int(port)
    if len(host) > 253:
        raise BadInput(f"--address {shown}: the host is {len(host)} characters long; a host name has at most 253")
    name = host[:-1] if host.endswith(".") else host
    if not all(_LABEL.fullmatch(label) for label in name.split(".")):
        raise BadInput(f"--address {shown}: {short_repr(host, 50)} is not a host name (letters, digits, '-' and "
                       "'.', labels of at most 63 characters), an IPv4 address or an [IPv6] address")
    return host, int(port)


def _reachable(address: str) -> None:
    """Refuse an --address nothing answers at, before Ray would retry it for minutes."""
    import socket

    host, port = split_address(address)
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT):
            pass
    except (OSError, UnicodeError, ValueError) as e:
        text = e.strerror if isinstance(e, OSError) and e.strerror else " ".join(str(e).split())[:120]
        raise BadInput(f"cannot reach the Ray cluster at {short_repr(address, 60)}: {text}") from None


def _quiet_ray(local: bool) -> None:
    """Keep Ray off the terminal, before it is imported. RAY_BACKEND_LOG_LEVEL is left alone: its
    C++ core logs "Set ray log level from environment variable ..." to stderr whenever it is set,
    and says nothing without it. A local cluster's token authentication gets a fresh token for
    this process in RAY_AUTH_TOKEN (inherited by the cluster's processes), unless the user set one:
    otherwise Ray writes ~/.ray/auth_token and logs that it did."""
    if local and not any(k in os.environ for k in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE")):
        import secrets

        os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)


def _init_ray(address: str | None, num_cpus: int | None) -> Any:
    if address:
        _reachable(address)
    _quiet_ray(local=not address)
    import ray

    try:  # the workers' output stays in the session's logs; Ray's Python loggers say errors only
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    except Exception as e:  # noqa: BLE001  (Ray raises ConnectionError, RuntimeError, ValueError...)
        ray.shutdown()
        where = f"the Ray cluster at {short_repr(address, 60)}" if address else "a local Ray cluster"
        first = " ".join(str(e).split())[:160]
        raise BadInput(f"cannot reach {where}: {first}") from None
    return ray


def run(opts: SweepOptions, on_update: Callable[[dict[str, str]], None] | None = None,
        on_note: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Run every cell (reusable ones are checked and read back, not retrained); return their
    results in grid order. ``on_update(status per cell id)`` is called as cells progress;
    ``on_note(line)`` once for each finished cell that is run again, saying why."""
    check(opts)
    out = Path(opts.output)
    cells = opts.cells()
    note = on_note or (lambda line: None)
    if (out / "cells").is_dir():
        for c in cells:  # said before anything starts; each worker decides again (reusable, then recheck)
            why = reusable(opts, c)[1]
            if why:
                note(f"cell {c.id}: {why}; running it again")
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
                    results[cell.id], line = ray.get(ref)
                except Exception as e:  # noqa: BLE001  (a cell's own error, wrapped by Ray)
                    failures[cell.id] = " ".join(str(getattr(e, "cause", None) or e).split())[:200]
                    continue
                if line:
                    note(line)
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


def _status_text(path: Path) -> str:
    """What a cell's status.json says it is doing ("pending" if it says nothing readable)."""
    try:
        text = _read_json(path).get("status")
    except (_Unusable, AttributeError):
        return "pending"
    return "".join(ch for ch in text if ch.isprintable())[:80] if isinstance(text, str) else "pending"


def statuses(out: Path, cells: list[Cell], results: dict, failures: dict) -> dict[str, str]:
    """Per cell: done (with its return), failed, or what its status file says."""
    st = {}
    for c in cells:
        if c.id in results:
            st[c.id] = f"done: {_summary(results[c.id])}"
        elif c.id in failures:
            st[c.id] = "failed"
        else:
            st[c.id] = _status_text(out / "cells" / c.id / "status.json")
    return st
