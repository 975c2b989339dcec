"""Run every case of the hostile corpus (cases.py) through the command line, in process.

For each: the documented exit code, exactly one line on stderr naming what was wrong (no
traceback, no warning), nothing executed (the canary file is absent), nothing half-written
(no output folder, no report, no staging or temporary file anywhere in the case's folder),
and anything that existed before left as it was.
"""

from __future__ import annotations

import re
import warnings

import pytest
from cases import Env, all_cases

from hcexport.cli import main
from hcexport.commands.compile import compile_file

from factories import random_checkpoint

CASES = all_cases()


def test_the_corpus_holds_at_least_250_cases():
    assert len(CASES) >= 250, len(CASES)
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    ckpt = random_checkpoint(d / "good.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=7)
    compile_file(ckpt, d / "art", target="c")
    return ckpt, d / "art"


def _snapshot(root, keep):
    return {k: ((root / k).read_bytes() if (root / k).is_file() else None) for k in keep}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input(case, good, tmp_path, capfd):
    env = Env(tmp_path, *good)
    argv = case.build(env)
    before = _snapshot(tmp_path, case.keeps)
    listing_before = {p for p in tmp_path.rglob("*")}
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse's own errors
            rc = e.code
    out, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert rc == case.rc, f"exit {rc}, expected {case.rc}; stderr: {err!r}"
    assert len(lines) == 1, f"stderr is not one line: {err!r}"
    assert "Traceback" not in err and "Warning" not in err, err
    assert not caught, [str(w.message) for w in caught]
    assert re.search(case.says, lines[0]), f"{lines[0]!r} does not say {case.says!r}"
    assert "weights_only=False" not in err and "root:" not in err  # no unsafe advice, no leaked file
    assert not env.canary.exists(), "a payload ran"
    assert not env.report.exists(), "a report was written for a failed run"
    if not case.keeps or "out" not in " ".join(case.keeps):
        assert not env.out.exists() or env.out.is_symlink(), "an output folder was left behind"
    assert _snapshot(tmp_path, case.keeps) == before, "an existing file was changed"
    new = {p for p in tmp_path.rglob("*")} - listing_before
    leftovers = [p for p in new if re.search(r"\.(partial|old|tmp)$", p.name) or p.name.startswith(".")]
    assert not leftovers, leftovers
