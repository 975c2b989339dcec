"""The checkpoint reader's caps, over every checkpoint the hostile corpus builds (issue 24).

Memory: one child process reads each corpus checkpoint (and the bundled ones) with
checkpoint.load, and its peak resident size (VmHWM) stays under 512 MiB. Time: each read runs under a
10 s alarm, and the child under a timeout, so a hang fails the test; this is a hang guard, not a
measurement of speed (the real guarantee is the work bounds: MAX_PICKLE_OPS opcodes, a walk that
visits each object once, MAX_PLAIN_SIZE). The child's address space is capped at 3 GiB, so a
regression fails with a MemoryError instead of taking the shared machine's memory.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hcexport.formats import checkpoint

from conftest import REPO

sys.path.insert(0, str(REPO / "tests" / "hostile"))
from cases import Env, all_cases  # noqa: E402

from factories import random_checkpoint  # noqa: E402

PEAK_RSS_MIB = 512
PER_FILE_S = 10
ADDRESS_SPACE = 3 * 1024 ** 3

CHILD = r"""
import json, resource, signal, sys, traceback
limit = int(sys.argv[1])
if limit:
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from hcexport.errors import BadCheckpoint
from hcexport.formats import checkpoint

class Hang(Exception):
    pass

def alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, alarm)
per_file = int(sys.argv[2])
out = {"read": 0, "refused": 0, "hangs": [], "errors": []}
for path in json.loads(sys.stdin.read()):
    signal.alarm(per_file)
    try:
        checkpoint.load(path)
        out["read"] += 1
    except BadCheckpoint as e:
        if "MemoryError" in str(e):  # the reader turns it into a refusal; here it is the cap failing
            out["errors"].append([path, str(e)[-300:]])
        else:
            out["refused"] += 1
    except Hang:
        out["hangs"].append(path)
    except BaseException as e:
        out["errors"].append([path, traceback.format_exception_only(type(e), e)[-1].strip()[:300]])
    finally:
        signal.alarm(0)
# VmHWM, the peak resident size of this process's own memory: ru_maxrss would carry over the
# parent's peak (Linux keeps the larger across fork and exec, and pytest has torch loaded)
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM:"))
out["peak_rss_mib"] = int(hwm.split()[1]) / 1024
print(json.dumps(out))
"""


def corpus_checkpoints(folder: Path) -> list[Path]:
    """Every checkpoint file the corpus builds: each checkpoint-* and reader-* case built once (its
    compile variant) in a folder of its own, and the bundled examples."""
    good = random_checkpoint(folder / "good.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=7)
    paths = sorted((REPO / "examples").glob("*.pt"))
    for case in all_cases():
        if case.id.startswith(("checkpoint-", "reader-")) and case.id.endswith("-compile"):
            tmp = folder / case.id
            tmp.mkdir()
            argv = case.build(Env(tmp, good, folder / "no-artifact"))
            path = Path(argv[1])
            if path.is_file() and path != Path("/dev/null"):
                paths.append(path)
    return paths


def read_all(paths: list[Path], limit: int = ADDRESS_SPACE, timeout: float = 120) -> dict:
    """Run CHILD over ``paths``: what it read and refused, its hangs, errors and peak RSS."""
    r = subprocess.run([sys.executable, "-c", CHILD, str(limit), str(PER_FILE_S)], input=json.dumps(list(map(str, paths))),
                       capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    paths = corpus_checkpoints(tmp_path_factory.mktemp("corpus"))
    assert len(paths) > 60, len(paths)
    names = {p.parent.name for p in paths}
    assert {"reader-stride_zero_tensor-compile", "reader-doubling_lists-compile",
            "reader-long4_integer-compile"} <= names
    try:
        return read_all(paths) | {"files": len(paths)}
    except subprocess.TimeoutExpired:
        pytest.fail("the reader hung: the child reading the corpus checkpoints ran past 120 s")


def test_every_corpus_checkpoint_is_read_in_bounded_memory(report):
    """N4 read every element of a stride-[0, 0] tensor into 4 GiB; now no corpus checkpoint takes
    the reader past 512 MiB, and none raises anything but a BadCheckpoint."""
    assert report["errors"] == [], report["errors"]
    assert report["read"] + report["refused"] + len(report["hangs"]) + len(report["errors"]) == report["files"]
    assert report["read"] >= 4  # the bundled examples at least
    assert report["peak_rss_mib"] < PEAK_RSS_MIB, report


def test_every_corpus_checkpoint_is_read_without_hanging(report):
    """N5 walked every path of a 44-level DAG (2^44 of them) in training; now each corpus
    checkpoint is read under a 10 s alarm and none reaches it."""
    assert report["hangs"] == [], report["hangs"]


def test_the_walk_does_work_by_objects_not_paths():
    """The deterministic bound behind the hang guard: plain_nodes looks at each of the 45 lists of
    the 44-level DAG once (where every path is 2^45 visits) and stops at its budget."""
    import payloads

    seen: list[int] = []
    value = payloads.doubling_lists(44)
    with pytest.raises(checkpoint.PlainDataProblem, match="expands to more than"):
        checkpoint.plain_nodes(value, check=lambda v: seen.append(id(v)))
    assert len(seen) == len(set(seen)) <= 45
    seen.clear()
    assert checkpoint.plain_nodes(payloads.doubling_lists(20), check=lambda v: seen.append(id(v))) == 2 ** 21 - 1
    assert len(seen) == 21
