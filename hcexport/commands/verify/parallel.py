"""The independent parts of a verify run in forked worker processes.

verify steps three episodes per task seed (torch's open loop and one closed loop per exported
backend), and no seed's episodes depend on another's. ``forked(job, args, n)`` runs ``job(a)``
for every ``a`` in ``n`` worker processes forked from this one when it is entered, so the caller
goes on with other work (the self-test, the reachability verdicts, the comparisons) and reads the
results, in the order of ``args``, when it needs them.

A worker is a fork: it inherits what this process built (the ctypes library of the checked C,
the onnxruntime session, torch's actor, any test's monkeypatches), so nothing but the argument
and the result is pickled. Each job is a deterministic function of its argument, so the results
are those of the serial loop whatever the number of workers (tests/test_verify_parallel.py);
with ``n`` = 1 nothing is forked and each job runs when its result is read. A worker that dies
(a crashing backend) is one line naming its job (VerificationFailed), never a wait. Leaving the
block cancels the jobs that have not started; leaving it on an error ends the workers.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from hcexport.errors import VerificationFailed

A = TypeVar("A")
T = TypeVar("T")

_JOB: Callable[[Any], Any] | None = None
"""The job of this worker process (set by _start; None in the parent)."""


def available_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _openblas() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    """(get, set) of the thread count of every OpenBLAS this process has loaded (numpy's), found
    in /proc/self/maps; [] where there is none or no such file (another BLAS is left alone)."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix, suffix in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"), ("openblas", "")):
            get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
            put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
                found.append((get, put))
                break
    return found


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's BLAS on one thread for the block (the previous count restored after). verify's
    matrices are small (the gate's, a few thousand rows at most) and its parallelism is its
    processes: on two cores, OpenBLAS's second thread spins against them (measured: the
    reachability verdicts of the bundled cartpole took 0.4-0.65 s on one thread, 0.8-2.0 s on
    two, each fourth process on the machine). One thread in every process, whatever the number
    of workers, also keeps every sum in one order, so the report cannot depend on it."""
    libs = _openblas()
    before = [get() for get, _ in libs]
    for _, put in libs:
        put(1)
    try:
        yield
    finally:
        for (_, put), n in zip(libs, before):
            put(n)


def _start(job: Callable[[Any], Any]) -> None:
    global _JOB
    _JOB = job
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    torch = sys.modules.get("torch")
    if torch is not None:  # one thread per worker: the workers are the parallelism
        torch.set_num_threads(1)


def _run(arg: Any) -> Any:
    assert _JOB is not None
    return _JOB(arg)


@contextlib.contextmanager
def forked(job: Callable[[A], T], args: Sequence[A], n_workers: int,
           what: Callable[[A], str]) -> Iterator[Iterator[T]]:
    """``job(a)`` for every ``a`` of ``args``, in that order, in up to ``n_workers`` forked
    processes; ``what(a)`` names a job whose process died."""
    if n_workers <= 1 or not args:
        yield (job(a) for a in args)
        return
    # Forked, so the job is inherited and never pickled (it may hold ctypes handles and lambdas).
    pool = ProcessPoolExecutor(min(n_workers, len(args)), mp_context=multiprocessing.get_context("fork"), initializer=_start,
                               initargs=(job,))
    try:
        futures = [pool.submit(_run, a) for a in args]

        def results() -> Iterator[T]:
            for a, f in zip(args, futures):
                try:
                    yield f.result()
                except BrokenProcessPool:
                    raise VerificationFailed(f"the process computing {what(a)} died (a backend crashed it)") from None
        yield results()
    except BaseException:
        # the run failed (or was interrupted): end the workers instead of waiting for their jobs
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
