"""hcexport sweep on a real Ray local cluster: a tiny grid, a worker killed mid-cell (Ray retries
the cell and it resumes from its snapshot, ending byte-identical to an uninterrupted run), a
rerun that reuses finished cells after checking them and runs a forged one again, all with
nothing on stderr, and the bad input it refuses before Ray starts.

What a rerun reuses (sweep.reusable) is tested without Ray on a cell run in this process: every
kind of stale, forged or malformed cell folder is "no result, run it again", in one line."""

import dataclasses
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hcexport.commands.sweep import run as sweep
from hcexport.errors import BadInput
from hcexport.learn.config import TrainConfig

from conftest import REPO

TINY = ["--seed-steps", "100", "--eval-every", "300", "--eval-episodes", "1", "--final-eval-episodes", "1",
        "--snapshot-every", "100", "--gate-hidden", "8", "--logstd-hidden", "16", "--critic-hidden", "16,16",
        "--batch-size", "32", "--verify-episodes", "1", "--quiet"]


def test_bad_grids_are_refused_in_one_line():
    with pytest.raises(BadInput, match=r"--seeds '5-2': the range runs backwards \(5 > 2\); write it as 2-5"):
        sweep.parse_seeds("5-2")
    with pytest.raises(BadInput, match=r"--subpolicies '4,0' holds 0; every d_G must be >= 1"):
        sweep.parse_subpolicies("4,0")
    with pytest.raises(BadInput, match="cartpol_swingup"):
        sweep.parse_envs("cartpole_swingup,cartpol_swingup")
    assert sweep.parse_seeds("0-2") == (0, 1, 2) and sweep.parse_seeds("3,7") == (3, 7)


def test_an_unreachable_address_leaves_nothing_behind(tmp_path, capsys):
    from hcexport.cli import main

    rc = main(["sweep", "--envs", "cartpole_swingup", "--seeds", "0", "--subpolicies", "2", "--steps", "200",
               "-o", str(tmp_path / "sw"), "--address", "127.0.0.1:1", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == ["hcexport sweep: error: cannot reach the Ray cluster at '127.0.0.1:1': Connection refused"]
    assert not (tmp_path / "sw").exists()


def _cell_dirs(out: Path) -> list[Path]:
    return sorted((out / "cells").glob("*")) if (out / "cells").is_dir() else []


def test_a_killed_worker_is_retried_and_the_cell_resumes(tmp_path):
    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "hcexport", "sweep", "--envs", "cartpole_swingup", "--seeds", "0-1",
            "--subpolicies", "2", "--steps", "600", "-o", str(out), *TINY]
    home = tmp_path / "home"  # a fresh one: Ray would write ~/.ray/auth_token there, and say so
    home.mkdir()
    import matplotlib

    env = {**os.environ, "MUJOCO_GL": "disable", "HOME": str(home),
           "MPLCONFIGDIR": matplotlib.get_cachedir()}  # its font cache, not rebuilt (and announced) in the new home
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        for d in _cell_dirs(out):
            try:
                st = json.loads((d / "status.json").read_text())
            except (OSError, ValueError):
                continue
            if st["status"].startswith("training") and (st["step"] or 0) >= 200 and (d / "model.snapshot.pt").exists():
                os.kill(st["pid"], signal.SIGKILL)
                killed = d.name
                break
        time.sleep(0.2)
    stdout, stderr = proc.communicate(timeout=400)
    assert killed is not None, f"no cell reached a snapshot to kill: {stderr[-500:]}"
    assert proc.returncode == 0, stderr[-2000:]
    assert stderr == "", stderr[-2000:]  # Ray says nothing, not even of the worker it retried
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["cell"] for r in rows] == ["cartpole_swingup-seed0-hc2", "cartpole_swingup-seed1-hc2"]
    victim = next(r for r in rows if r["cell"] == killed)
    assert victim["attempts"] == 2 and victim["resumed"] is True
    assert all(r["verify"] == "PASS" for r in rows)
    for name in ("summary.md", "return_vs_subpolicies.png", "return_vs_distinct.png"):
        assert (out / name).stat().st_size > 0
    # the resumed cell's checkpoint is the one an uninterrupted run writes, byte for byte (in a
    # fresh process, as a cell runs: pickle's memo follows object identity, which a long-lived
    # process such as this one can share differently)
    fresh = tmp_path / "fresh" / "model.pt"
    fresh.parent.mkdir()
    script = ("import json, sys\n"
              "from hcexport.commands.sweep import run as sweep\n"
              "from hcexport.learn.train import train\n"
              "v = json.loads(sys.argv[1])\n"
              "opts = sweep.SweepOptions(envs=(v['env'],), seeds=(v['seed'],), subpolicies=(v['subpolicies'],),\n"
              "    steps=v['steps'], output=sys.argv[2], train={k: x for k, x in v['config'].items() if k not in sweep.SWEPT})\n"
              "train(sweep.config(opts, sweep.Cell(v['env'], v['seed'], v['subpolicies'])), sys.argv[3],\n"
              "      command='hcexport sweep cell ' + v['cell'])\n")
    subprocess.run([sys.executable, "-c", script, json.dumps(victim), str(out), str(fresh)], cwd=REPO, env=env,
                   check=True, capture_output=True, timeout=300)
    assert fresh.read_bytes() == (out / "cells" / killed / "model.pt").read_bytes()
    # run again, with the other cell's record forged as only its figures can be: return 9999 and
    # verify PASS, every hash in it recomputed (settings, checkpoint, artifact). The killed cell is
    # checked (its verification and evaluation run again) and read back; the forged one is run again
    # from scratch, and what is reported is its checkpoint's real figures.
    before = (out / "results.jsonl").read_text().splitlines()
    honest = next(r for r in rows if r["cell"] != killed)
    record = out / "cells" / honest["cell"] / "result.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "returns": [9999.0], "mean_return": 9999.0,
                                  "verify": "PASS"}))
    again = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stderr == "", again.stderr[-2000:]
    assert again.stdout.splitlines()[0] == (
        f"cell {honest['cell']}: result.json records return 9999.0, verify PASS, its checkpoint gives return "
        f"{honest['mean_return']:.1f}, verify PASS; ran it again"), again.stdout
    after = (out / "results.jsonl").read_text().splitlines()
    assert after[rows.index(victim)] == before[rows.index(victim)]  # read back, byte for byte
    redone = json.loads(after[rows.index(honest)])
    assert {k: redone[k] for k in sweep.FIGURES} == {k: honest[k] for k in sweep.FIGURES}
    assert redone["attempts"] == 1 and redone["resumed"] is False and redone["model_sha256"] == honest["model_sha256"]
    assert "9999.0" not in (out / "summary.md").read_text()
    assert not (home / ".ray").exists()



# ----------------------------------------------------------------------------- what a rerun reuses

SMALL = {"seed_steps": 100, "eval_every": 300, "eval_episodes": 1, "final_eval_episodes": 1, "snapshot_every": 100,
         "gate_hidden": [8], "logstd_hidden": [16], "critic_hidden": [16, 16], "batch_size": 32}
"""TINY's training flags, as SweepOptions.train (the sweep's other TrainConfig fields at their defaults)."""
CELL = sweep.Cell("cartpole_swingup", 0, 2)


def small_opts(out: Path, **changes) -> sweep.SweepOptions:
    train = {f.name: getattr(TrainConfig(), f.name) for f in dataclasses.fields(TrainConfig) if f.name not in sweep.SWEPT}
    return dataclasses.replace(sweep.SweepOptions(envs=(CELL.env,), seeds=(CELL.seed,), subpolicies=(CELL.subpolicies,),
                                                  steps=200, output=out, verify_episodes=1,
                                                  train={**train, **SMALL}), **changes)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A sweep folder holding one finished cell, run in this process as a Ray worker runs it."""
    out = tmp_path_factory.mktemp("finished") / "sw"
    result, note = sweep.run_cell(small_opts(out), CELL)
    assert note is None and result["verify"] == "PASS"
    return out


def planted(finished: Path, tmp_path: Path, edit=None, **changes):
    """reusable() on a copy of the finished sweep folder after ``edit(cell folder)``."""
    out = tmp_path / "sw"
    shutil.copytree(finished, out, symlinks=True)
    d = out / "cells" / CELL.id
    if edit is not None:
        edit(d)
    return sweep.reusable(small_opts(out, **changes), CELL)


def rewrite(change):
    """An edit of result.json: ``change(record)`` edits the record in place."""
    def edit(d: Path) -> None:
        r = json.loads((d / "result.json").read_text())
        change(r)
        (d / "result.json").write_text(json.dumps(r))
    return edit


def holding(value):
    """result.json replaced by the JSON ``value``."""
    return lambda d: (d / "result.json").write_text(json.dumps(value))


def test_a_finished_cell_is_reused_and_an_unfinished_one_is_not_a_rerun(finished, tmp_path):
    r, why = planted(finished, tmp_path)
    assert why == "" and r is not None and r["format"] == sweep.CELL_FORMAT
    d = tmp_path / "sw" / "cells" / CELL.id
    assert r["model_sha256"] == hashlib.sha256((d / "model.pt").read_bytes()).hexdigest()
    assert r["artifact_sha256"] == hashlib.sha256((d / "artifact" / "manifest.json").read_bytes()).hexdigest()
    assert r["config_sha256"] == sweep.settings_sha256(sweep.settings(small_opts(tmp_path / "sw"), CELL))
    assert planted(finished, tmp_path / "b", lambda d: (d / "result.json").unlink()) == (None, "")


def _other_model(d: Path) -> None:
    shutil.copyfile(REPO / "examples" / "cartpole_swingup_hc8.pt", d / "model.pt")


def _edit_header(d: Path) -> None:
    h = d / "artifact" / "hc_policy.h"
    h.write_bytes(h.read_bytes().replace(b"#include", b"#include ", 1))


def _edit_consistently(d: Path) -> None:
    """A coefficient changed, with the manifest's hash of it and result.json's of the manifest."""
    import numpy as np

    art = d / "artifact"
    c = np.load(art / "coefficients.npy")
    c[0, 0, 0] += 1.0
    np.save(art / "coefficients.npy", c, allow_pickle=False)
    m = json.loads((art / "manifest.json").read_text())
    m["files"]["coefficients.npy"] = hashlib.sha256((art / "coefficients.npy").read_bytes()).hexdigest()
    m["stats"] = m["stats"]  # unchanged: the stats are of the sign pattern, the check below is of the bits
    (art / "manifest.json").write_text(json.dumps(m, indent=2))
    rewrite(lambda r: r.update(artifact_sha256=hashlib.sha256((art / "manifest.json").read_bytes()).hexdigest()))(d)


def _symlinked_result(d: Path) -> None:
    real = d.parent.parent / "elsewhere.json"
    (d / "result.json").rename(real)
    (d / "result.json").symlink_to(real)


FORGERIES = {
    # a record that is not this sweep's, or whose files are not the ones it records
    "forged-return": (rewrite(lambda r: r.update(returns=[9999.0], mean_return=9999.0, verify="PASS",
                                                 model_sha256="0" * 64)),
                      r"model\.pt is not the checkpoint result\.json records \(sha256 [0-9a-f]{12}\.\.\., recorded 0{12}"),
    "other-run": (rewrite(lambda r: r["config"].update(steps=5, lr=1.0)),
                  r"does not match this sweep \(steps 5, this sweep 200; lr 1\.0, this sweep 0\.0003\)$"),
    "other-verify-episodes": (None, r"does not match this sweep \(verify_episodes 1, this sweep 2\)"),
    "other-version": (rewrite(lambda r: r.update(hcexport_version="0.0.9")),
                      r"hcexport_version '0\.0\.9', this sweep '0\.1\.0'"),
    "settings-hash": (rewrite(lambda r: r.update(config_sha256="1" * 64)),
                      "config_sha256 is not that of this sweep's settings"),
    "other-cell": (rewrite(lambda r: r.update(seed=1)), r"is the record of .* seed 1, .*not of this cell"),
    "old-record": (rewrite(lambda r: r.pop("format")),
                   r"result\.json has no 'format'; expected a cell's record of format 'hcexport-sweep-cell/1'$"),
    "missing-model": (lambda d: (d / "model.pt").unlink(), r"^model\.pt is missing$"),
    "model-replaced": (_other_model, r"model\.pt is not the checkpoint result\.json records"),
    "model-garbage": (lambda d: (d / "model.pt").write_bytes(b"\x80\x02c__builtin__\neval\n"),
                      r"model\.pt cannot be loaded \(.*pickle|zip"),
    "model-symlink": (lambda d: ((d / "model.pt").rename(d / "real.pt"), (d / "model.pt").symlink_to(d / "real.pt")),
                      r"^model\.pt is a symlink$"),
    "artifact-missing": (lambda d: shutil.rmtree(d / "artifact"), r"^artifact/ is missing$"),
    "artifact-edited": (_edit_header, r"artifact/ cannot be loaded \(.*hc_policy\.h: sha256 is .* the file was changed"),
    "artifact-edited-consistently": (_edit_consistently, r"artifact/ is not model\.pt's: coefficients of sub-policy 0"),
    "artifact-rehashed-only": (rewrite(lambda r: r.update(artifact_sha256="2" * 64)),
                               r"artifact/ is not the one result\.json records"),
    # malformed records: no result, never a traceback
    "empty-object": (holding({}), r"result\.json has no 'format'"),
    "list": (holding([]), r"^result\.json holds a list, not a cell's record \(a JSON object\)$"),
    "string": (holding("x"), r"result\.json holds a string, not"),
    "null": (holding(None), r"result\.json holds null, not"),
    "wrong-types": (rewrite(lambda r: r.update(returns=["a"])), r"'returns' is \['a'\], expected a list of numbers"),
    "bool-for-int": (rewrite(lambda r: r.update(attempts=True)), r"'attempts' is True, expected an integer"),
    "text-for-number": (rewrite(lambda r: r.update(mean_return="9999")), r"'mean_return' is '9999', expected a number"),
    "negative-usage": (rewrite(lambda r: r.update(usage=[-5, 1005])), r"'usage' is \[-5, 1005\], expected a list"),
    "mean-not-of-returns": (rewrite(lambda r: r.update(mean_return=9999.0)), r"mean_return 9999\.0 is not the mean"),
    "unknown-key": (rewrite(lambda r: r.update(extra=1)), r"has unknown keys 'extra'$"),
    "nan": (lambda d: (d / "result.json").write_text('{"mean_return": NaN}'), r"result\.json is not JSON \(NaN"),
    "not-json": (lambda d: (d / "result.json").write_bytes(b"\xff\xfe garbage"), r"result\.json is not JSON"),
    "deep": (lambda d: (d / "result.json").write_text("[" * 100_000), r"result\.json is (nested too deeply|not JSON)"),
    "huge": (lambda d: (d / "result.json").write_bytes(b" " * (sweep.MAX_STATE_BYTES + 1)), r"over the 1048576-byte"),
    "symlink": (_symlinked_result, r"^result\.json is a symlink$"),
    "fifo": (lambda d: ((d / "result.json").unlink(), os.mkfifo(d / "result.json")),
             r"^result\.json is not a regular file$"),
}


@pytest.mark.parametrize("name", FORGERIES)
def test_a_stale_forged_or_malformed_cell_is_not_reused(finished, tmp_path, name):
    edit, says = FORGERIES[name]
    r, why = planted(finished, tmp_path, edit, **({"verify_episodes": 2} if name == "other-verify-episodes" else {}))
    assert r is None and re.search(says, why), why
    assert "\n" not in why and len(why) < 400


def test_a_garbled_attempts_or_status_file_reads_as_nothing(tmp_path):
    for garbage in (b"", b"x", b"-3", b"9" * 40, b"\xff", b"1e9"):
        (tmp_path / "attempts").write_bytes(garbage)
        assert sweep._read_attempts(tmp_path / "attempts") == 0
    (tmp_path / "attempts").write_bytes(b"2\n")
    assert sweep._read_attempts(tmp_path / "attempts") == 2
    cells = [CELL]
    d = tmp_path / "cells" / CELL.id
    d.mkdir(parents=True)
    for garbage in (b"[]", b'"x"', b'{"status": 5}', b"\xff", b"{", b'{"status": "\\u001b[2Jtraining"}'):
        (d / "status.json").write_bytes(garbage)
        st = sweep.statuses(tmp_path, cells, {}, {})[CELL.id]
        assert st in ("pending", "[2Jtraining"), (garbage, st)


def test_cells_written_through_a_symlink_are_refused(tmp_path):
    out = tmp_path / "sw"
    (out / "cells").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (out / "cells" / CELL.id).symlink_to(tmp_path / "elsewhere")
    with pytest.raises(BadInput, match=r"cells/cartpole_swingup-seed0-hc2 is a symlink; a sweep writes its cells"):
        sweep.check(small_opts(out))
