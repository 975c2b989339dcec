"""hcexport sweep on a real Ray local cluster: a tiny grid, a worker killed mid-cell (Ray retries
the cell and it resumes from its snapshot, ending byte-identical to an uninterrupted run), a
rerun that skips finished cells, and the bad input it refuses before Ray starts."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hcexport.commands.sweep import run as sweep
from hcexport.errors import BadInput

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
    env = {**os.environ, "MUJOCO_GL": "disable"}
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
    # run again: every cell is read back, none retrained
    before = (out / "results.jsonl").read_bytes()
    again = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (out / "results.jsonl").read_bytes() == before

