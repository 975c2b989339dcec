"""hcexport verify: passes on a faithful export, fails (exit 1) on each planted fault."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hcexport.cli import main
from hcexport.compile import compile_file

import faults
from factories import random_checkpoint

QUICK = ["--episodes", "2", "--max-steps", "150", "--quiet"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("m") / "cartpole_random.pt", obs_dim=5, act_dim=1,
                             num_subpolicies=8, gate_hidden=(64, 64), seed=3)


@pytest.fixture
def art(tmp_path, model):
    out = tmp_path / "art"
    compile_file(model, out, target="c")
    return out


def run_verify(model, art, tmp_path, *extra):
    report = tmp_path / "report.json"
    args = ["verify", "--env", "cartpole_swingup", "--model", str(model), "--json", str(report), *QUICK, *extra]
    if art is not None:
        args += ["--artifact", str(art)]
    rc = main(args)
    return rc, (json.loads(report.read_text()) if report.exists() else None)


def test_faithful_export_passes_with_the_report_keys(tmp_path, model, art):
    rc, r = run_verify(model, art, tmp_path, "--plots", str(tmp_path / "plots"))
    assert rc == 0 and r["passed"]
    for key in ("passed", "env", "episodes", "steps", "reference_returns", "backends"):
        assert key in r
    assert r["steps"] == 300 and set(r["backends"]) == {"onnx", "c"}
    for b in r["backends"].values():
        for key in ("subpolicy_agreement", "max_abs_action_diff", "flips_within_bound", "flips_unexplained",
                    "returns", "first_divergence"):
            assert key in b
        assert b["flips_unexplained"] == 0 and b["max_abs_action_diff"] <= 1e-5
        assert len(b["returns"]) == 2
        # the rounding actually met lies inside the certified bound
        assert 0 < b["max_abs_logit_diff"] < b["max_flip_bound"]
    # the closed-loop returns are real episode returns, close to torch's
    np.testing.assert_allclose(r["backends"]["c"]["returns"], r["reference_returns"], rtol=1e-3, atol=1e-3)
    for png in ("subpolicy_sequence.png", "actions.png"):
        assert (tmp_path / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_artifact_it_compiles_into_a_temporary_folder(tmp_path, model):
    rc, r = run_verify(model, None, tmp_path, "--backends", "torch,numpy,onnx,c")
    assert rc == 0 and set(r["backends"]) == {"numpy", "onnx", "c"}


def first_subpolicy(model):
    """The sub-policy torch uses at the first step of episode 0 (task seed 0)."""
    from hcexport import checkpoint, envs
    from hcexport.backends import TorchPolicy

    ckpt = checkpoint.load(model)
    ts = envs.load("cartpole_swingup", seed=0).reset()
    return int(TorchPolicy(ckpt).act(envs.flatten(ts.observation, ckpt.task.observation_keys))[1][0])


FAULTS = {
    # swap the sub-policy in use with another one: a swap of two unvisited ones is invisible
    # to any episode, which is why compile's agreement tests also use random observations
    "swapped_subpolicies": lambda a, k: faults.swap_subpolicies(a, k, (k + 1) % 8),
    "perturbed_weight": lambda a, k: faults.perturb_coefficient(a, 1e-3),
    "dropped_bias": lambda a, k: faults.drop_bias(a),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_planted_faults_in_the_arrays_fail_with_the_step_and_values(tmp_path, model, art, fault):
    FAULTS[fault](art, first_subpolicy(model))
    rc, r = run_verify(model, art, tmp_path, "--backends", "onnx")
    assert rc == 1 and not r["passed"]
    f = r["backends"]["onnx"]["first_failure"]
    assert f["episode"] == 0 and f["step"] >= 0 and len(f["observation"]) == 5
    d = f["first_differing_action"]
    assert d["reference"] != d["backend"]
    assert "episode 0 step" in r["summary"]


def test_altered_c_literals_fail(tmp_path, model, art, capsys):
    faults.alter_c_coefficient_literal(art)
    rc, r = run_verify(model, art, tmp_path)
    assert rc == 1
    assert r["backends"]["onnx"]["first_failure"] is None  # the arrays were not touched
    assert r["backends"]["c"]["first_failure"]["step"] == 0
    assert "c failed at episode 0 step 0" in capsys.readouterr().out.replace("\n", " ")


def test_a_tampered_file_without_rehash_is_named(tmp_path, model, art, capsys):
    (art / "bias.npy").write_bytes((art / "bias.npy").read_bytes()[:-4] + b"\0\0\0\0")
    rc, r = run_verify(model, art, tmp_path)
    assert rc == 1 and r is None
    err = capsys.readouterr().err
    assert "bias.npy" in err and len(err.strip().splitlines()) == 1


def test_artifact_of_another_model_is_refused(tmp_path, model, art, capsys):
    other = random_checkpoint(tmp_path / "other.pt", obs_dim=5, act_dim=1, seed=11)
    rc, _ = run_verify(other, art, tmp_path)
    assert rc == 1
    err = capsys.readouterr().err
    assert "manifest.json" in err and "source_sha256" in err


def test_mismatched_model_and_task(tmp_path, capsys):
    walker_dims = random_checkpoint(tmp_path / "w.pt", obs_dim=24, act_dim=6, env="walker_walk")
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(walker_dims), *QUICK]) == 2
    assert "trained on 'walker_walk'" in capsys.readouterr().err
    wrong_dims = random_checkpoint(tmp_path / "x.pt", obs_dim=7, act_dim=1, env="cartpole_swingup")
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(wrong_dims), *QUICK]) == 2
    assert "obs_dim 7" in capsys.readouterr().err


def test_no_bundled_controller_lists_the_bundled_tasks(capsys):
    assert main(["verify", "--env", "hopper_hop", *QUICK]) == 2
    err = capsys.readouterr().err
    assert "no bundled controller" in err and "cartpole_swingup" in err


def test_bad_flags_exit_2(tmp_path, model, capsys):
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(model), "--backends", "tflite", *QUICK]) == 2
    assert main(["verify", "--env", "cartpole_swingupp", "--model", str(model), *QUICK]) == 2
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(model), "--episodes", "0"]) == 2
    # a comparison with nothing to compare is refused, not passed
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(model), "--backends", "torch", *QUICK]) == 2
    assert "nothing to compare" in capsys.readouterr().err
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(model), "--action-tol", "-1", *QUICK]) == 2


GL_TASKS = {"quadruped_escape"}


def test_a_task_that_needs_gl_says_so(tmp_path, capsys):
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=101, act_dim=12, gate_hidden=(8,), env="quadruped_escape")
    assert main(["verify", "--env", "quadruped_escape", "--model", str(model), *QUICK]) == 2
    assert "MUJOCO_GL=egl" in capsys.readouterr().err


@pytest.mark.parametrize("task", sorted(__import__("hcexport.envs", fromlist=["TASKS"]).TASKS))
def test_verify_runs_on_every_task(tmp_path, task):
    """Every offered task, with a random checkpoint of its dimensions (a few steps of one episode)."""
    from hcexport import envs

    spec = envs.spec(task)
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=spec.obs_dim, act_dim=spec.act_dim, num_subpolicies=4,
                              gate_hidden=(8,), env=task)
    args = ["verify", "--env", task, "--model", str(model), "--episodes", "1", "--max-steps", "10", "--quiet",
            "--json", str(tmp_path / "r.json")]
    if task in GL_TASKS:  # the terrain needs a GL context: software EGL, in a process of its own
        env = {**os.environ, "MUJOCO_GL": "egl"}
        rc = subprocess.run([sys.executable, "-m", "hcexport", *args], env=env, timeout=300).returncode
    else:
        rc = main(args)
    r = json.loads((tmp_path / "r.json").read_text())
    assert rc == 0, r["summary"]
    assert r["steps"] == 10 and r["backends"]["c"]["steps"] == 10


def test_bundled_six_action_walker_verifies(tmp_path):
    """The bundled walker_walk controller (6 actions), by default model, all backends."""
    report = tmp_path / "w.json"
    rc = main(["verify", "--env", "walker_walk", "--episodes", "2", "--max-steps", "300", "--quiet",
               "--backends", "torch,numpy,onnx,c", "--json", str(report)])
    r = json.loads(report.read_text())
    assert rc == 0, r["summary"]
    assert r["model"].endswith("walker_walk_hc8.pt") and r["steps"] == 600
    assert all(b["max_abs_action_diff"] <= 1e-5 for b in r["backends"].values())
