"""hcexport verify: passes on a faithful export, fails (exit 1) on each planted fault."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hcexport.cli import main
from hcexport.commands.compile import compile_file

import faults
from conftest import REPO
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
    # a random checkpoint holds no training ranges: no domain to prove over, and the report says so
    assert "needs the training ranges" in r["reachability"]["skipped"] and not r["reachability"]["verdicts"]
    assert "witness" not in r["coverage"]["probes"]["counts"]
    # the closed-loop returns are real episode returns, close to torch's
    np.testing.assert_allclose(r["backends"]["c"]["returns"], r["reference_returns"], rtol=1e-3, atol=1e-3)
    for png in ("subpolicy_sequence.png", "actions.png"):
        assert (tmp_path / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_artifact_it_compiles_into_a_temporary_folder(tmp_path, model):
    rc, r = run_verify(model, None, tmp_path, "--backends", "torch,numpy,onnx,c")
    assert rc == 0 and set(r["backends"]) == {"numpy", "onnx", "c"}


def first_subpolicy(model):
    """The sub-policy torch uses at the first step of episode 0 (task seed 0)."""
    from hcexport.backends import TorchPolicy
    from hcexport.formats import checkpoint
    from hcexport.sim import envs

    ckpt = checkpoint.load(model)
    ts = envs.load("cartpole_swingup", seed=0).reset()
    return int(TorchPolicy(ckpt).act(envs.flatten(ts.observation, ckpt.task.observation_keys))[1][0])


FAULTS = {
    # swap the sub-policy in use with another one: a swap of two unvisited ones is invisible
    # to any episode, which is why verify also probes and forces every sub-policy
    "swapped_subpolicies": (lambda a, k: faults.swap_subpolicies(a, k, (k + 1) % 8), "coefficients of sub-policy"),
    "perturbed_weight": (lambda a, k: faults.perturb_coefficient(a, 1e-3), "coefficients of sub-policy 0"),
    "dropped_bias": (lambda a, k: faults.drop_bias(a), "bias differs from the checkpoint's"),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_planted_faults_in_the_arrays_are_named_against_the_checkpoint(tmp_path, model, art, fault, capsys):
    """Arrays edited consistently (hashes rewritten, C regenerated to match): the artifact is
    self-consistent, so only the bit-for-bit comparison with the checkpoint can catch it."""
    from hcexport.commands.compile import compile_policy
    from hcexport.formats import artifact

    edit, message = FAULTS[fault]
    edit(art, first_subpolicy(model))
    consistent = tmp_path / "consistent"
    compile_policy(artifact.load(art).policy, consistent)  # NAME.h etc. now match the edited arrays
    rc, r = run_verify(model, consistent, tmp_path, "--backends", "onnx")
    err = capsys.readouterr().err
    assert rc == 1 and r is None
    assert message in err and "is not the policy of" in err and len(err.strip().splitlines()) == 1


def planted(monkeypatch, model, edit):
    """Make verify run a faulty policy as if its artifact had passed the artifact checks, so
    that only the behavioural comparison (episodes, probes, forced sub-policies) stands
    between the fault and a PASS."""
    import dataclasses

    from hcexport import trusted
    from hcexport.commands.verify import run as verify
    from hcexport.formats import checkpoint
    from hcexport.formats.checkpoint import to_policy
    from hcexport.sim import contract

    good = to_policy(checkpoint.load(model))
    bad = dataclasses.replace(good, sensors=contract.for_policy(good), **edit(good))
    monkeypatch.setattr(verify, "open_artifact", lambda path, ckpt, reference: trusted.from_policy(bad))


def negate(k: int):
    """A policy edit for ``planted``: sub-policy k's coefficients negated."""
    def edit(p):
        c = p.coefficients.copy()
        c[k] = -c[k]
        return {"coefficients": c}
    return edit


@pytest.mark.parametrize("backend", ["onnx", "c"])
def test_a_fault_in_a_visited_subpolicy_fails_with_the_step_and_values(tmp_path, model, monkeypatch, backend):
    planted(monkeypatch, model, negate(first_subpolicy(model)))
    rc, r = run_verify(model, None, tmp_path, "--backends", backend)
    assert rc == 1 and not r["passed"]
    f = r["backends"][backend]["first_failure"]
    assert f["episode"] == 0 and f["step"] >= 0 and len(f["observation"]) == 5
    d = f["first_differing_action"]
    assert d["reference"] != d["backend"]
    assert "episode 0 step" in r["summary"]


@pytest.mark.parametrize("backend", ["onnx", "c"])
def test_a_fault_in_a_subpolicy_no_episode_visits_is_caught(tmp_path, model, monkeypatch, backend):
    """Sub-policy j is never chosen in the episodes: only the probes and the forced
    sub-policies can see its coefficients negated."""
    rc, r = run_verify(model, None, tmp_path, "--backends", backend)
    assert rc == 0
    unvisited = [j for j in range(8) if j not in r["subpolicies_visited"]]
    assert unvisited, "the test needs a sub-policy that the episodes do not visit"
    j = unvisited[0]
    planted(monkeypatch, model, negate(j))
    rc, r = run_verify(model, None, tmp_path, "--backends", backend)
    assert rc == 1 and not r["passed"]
    b = r["backends"][backend]
    assert b["first_failure"] is None  # the episodes saw nothing
    assert b["forced"]["first_failure"]["forced_subpolicy"] == j
    assert b["probe"]["first_failure"] is not None  # the probes choose j somewhere
    assert r["coverage"]["exercised"] == 8 and j in r["coverage"]["chosen_on_probes"]


def test_a_backend_that_ignores_the_forced_subpolicy_is_not_counted_as_exercising_it(tmp_path, model, monkeypatch):
    """coverage.exercised counts the sub-policies that torch and every backend ran when forced:
    8 of 8 here, and fewer once the C's act_subpolicy plays the gate's choice instead (which also
    fails the forced comparison)."""
    from hcexport.targets.c.build import CPolicy

    rc, r = run_verify(model, None, tmp_path, "--backends", "c")
    assert rc == 0 and r["coverage"]["exercised"] == 8 and r["coverage"]["forced"] == list(range(8))
    monkeypatch.setattr(CPolicy, "act_subpolicy", lambda self, j, x: self.act(x))
    (tmp_path / "ignored").mkdir()
    rc, r = run_verify(model, None, tmp_path / "ignored", "--backends", "c")
    assert rc == 1 and r["backends"]["c"]["forced"]["first_failure"] is not None
    assert r["coverage"]["exercised"] < 8 and r["coverage"]["exercised"] == len(r["coverage"]["forced"])


def test_a_gate_fault_for_an_unvisited_subpolicy_is_caught_by_the_probes(tmp_path, model, monkeypatch):
    """The logit row of an unvisited sub-policy raised: its region grows, but no episode state
    falls in it; the probe observations see flips far outside the rounding bound."""
    rc, r = run_verify(model, None, tmp_path, "--backends", "onnx")
    j = [j for j in range(8) if j not in r["subpolicies_visited"]][0]

    def edit(p):
        from hcexport.policy import DenseLayer

        last = p.gate[-1]
        b = last.bias.copy()
        b[j] += 0.5
        return {"gate": (*p.gate[:-1], DenseLayer(last.weight, b))}

    planted(monkeypatch, model, edit)
    rc, r = run_verify(model, None, tmp_path, "--backends", "onnx")
    b = r["backends"]["onnx"]
    assert rc == 1 and b["probe"]["flips_unexplained"] > 0
    assert b["probe"]["first_failure"]["backend_subpolicy"] == j
    # arbitrated exactly: at the fault's flips torch (the checkpoint's gate) chose the true argmax
    # (the backend is right only at near-ties inside the bound, which a raised row does not make)
    a = b["probe"]["flips_arbitrated"]
    assert a["torch_right"] >= b["probe"]["flips_unexplained"] - a["neither"] > 0
    assert a["backend_right"] <= b["probe"]["flips_within_bound"]
    assert sum(a.values()) == b["probe"]["flips_within_bound"] + b["probe"]["flips_unexplained"]


def test_altered_c_literals_are_refused_before_anything_is_built(tmp_path, model, art, capsys):
    faults.alter_c_coefficient_literal(art)
    rc, r = run_verify(model, art, tmp_path)
    assert rc == 1 and r is None
    err = capsys.readouterr().err
    assert "hc_policy.h: differs from what hcexport" in err and len(err.strip().splitlines()) == 1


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
    assert "is not the policy of other.pt" in err and "coefficients of sub-policy 0 differ" in err


def test_a_consistent_artifact_from_another_checkpoint_with_rewritten_provenance_is_refused(tmp_path, model,
                                                                                             capsys):
    """D2: another checkpoint's artifact whose source_sha256 and provenance were rewritten to
    claim ``model``: every file regenerates and every hash matches, but the tensors differ."""
    import dataclasses

    from hcexport.commands.compile import compile_policy
    from hcexport.formats import artifact, checkpoint
    from hcexport.formats.checkpoint import to_policy

    other = to_policy(checkpoint.load(random_checkpoint(tmp_path / "o.pt", obs_dim=5, act_dim=1, seed=12)))
    claim = checkpoint.load(model)
    forged = dataclasses.replace(other, source_sha256=claim.sha256, provenance=to_policy(claim).provenance)
    compile_policy(forged, tmp_path / "forged")
    assert artifact.load(tmp_path / "forged").policy.source_sha256 == claim.sha256
    rc, _ = run_verify(model, tmp_path / "forged", tmp_path)
    err = capsys.readouterr().err
    assert rc == 1 and "is not the policy of" in err and "coefficients of sub-policy 0 differ" in err


def test_the_selftest_runs_in_a_subprocess_and_is_reported(tmp_path, model, art):
    rc, r = run_verify(model, art, tmp_path)
    assert rc == 0
    st = r["selftest"]
    assert st["vectors"] == 32 and st["failed"] == 0 and st["header"] == "hc_policy_selftest.h"
    # the files it checked are the folder's, every one (each compared byte for byte with its regeneration)
    assert r["artifact_check"]["files"] == sorted(p.name for p in art.iterdir())
    assert not r["artifact_check"]["compiled_in_memory"]


def test_a_failing_selftest_fails_verify(tmp_path, model, art, monkeypatch):
    """Plant a self-test header whose expected actions are wrong (as if the header had been
    generated from other arrays): verify builds and runs it, and fails."""
    from hcexport.targets.c import selftest_header as ondevice

    real = ondevice.vectors

    def wrong(policy, *a, **k):
        obs, ks, actions, ratio = real(policy, *a, **k)
        actions = actions.copy()
        actions[:5] += 0.5
        return obs, ks, actions, ratio

    monkeypatch.setattr(ondevice, "vectors", wrong)  # compile and the regeneration both use it
    compile_file(model, tmp_path / "wrong", target="c")
    rc, r = run_verify(model, tmp_path / "wrong", tmp_path)
    assert rc == 1 and r["selftest"]["failed"] == 5 and r["selftest"]["first_failure"] == 0
    assert "hc_policy_selftest.h failed 5 of 32 vectors" in r["summary"]


def test_mismatched_model_and_task(tmp_path, capsys):
    walker_dims = random_checkpoint(tmp_path / "w.pt", obs_dim=24, act_dim=6, env="walker_walk")
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(walker_dims), *QUICK]) == 2
    assert "trained on 'walker_walk'" in capsys.readouterr().err
    wrong_dims = random_checkpoint(tmp_path / "x.pt", obs_dim=7, act_dim=1, env="cartpole_swingup")
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(wrong_dims), *QUICK]) == 2
    assert "reads 7 features" in capsys.readouterr().err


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


@pytest.mark.parametrize("task", sorted(__import__("hcexport.sim.envs", fromlist=["TASKS"]).TASKS))
def test_verify_runs_on_every_task(tmp_path, task):
    """Every offered task, with a random checkpoint of its dimensions (a few steps of one episode)."""
    from hcexport.sim import envs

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
    # a dm_control episode runs to its time limit; a Gymnasium task's ends where the random policy
    # falls (InvertedPendulum: after a few steps), and every backend is compared on the same steps
    expected = r["steps"] if task.startswith("gym:") else 10
    assert 1 <= r["steps"] == expected <= 10 and r["backends"]["c"]["steps"] == r["steps"]


def test_bundled_six_action_walker_verifies(tmp_path):
    """The bundled walker_walk controller (6 actions), by default model, all backends."""
    report = tmp_path / "w.json"
    rc = main(["verify", "--env", "walker_walk", "--episodes", "2", "--max-steps", "300", "--quiet",
               "--backends", "torch,numpy,onnx,c", "--json", str(report)])
    r = json.loads(report.read_text())
    assert rc == 0, r["summary"]
    assert r["model"].endswith("walker_walk_hc8.pt") and r["steps"] == 600
    assert all(b["max_abs_action_diff"] <= 1e-5 for b in r["backends"].values())


# -- reachability witnesses (hcexport.analysis.reach) ---------------------------------------

BUNDLED_CARTPOLE = REPO / "examples" / "cartpole_swingup_hc8.pt"


def test_every_reachable_subpolicy_is_chosen_by_every_backend_at_its_witness(tmp_path, capsys):
    """The bundled cartpole: 7 sub-policies proven reachable over the training domain, 1 proven
    unreachable; each witness is in the probe set and every backend chooses its sub-policy there."""
    rc, r = run_verify(BUNDLED_CARTPOLE, None, tmp_path, "--backends", "torch,numpy,onnx,c")
    out = capsys.readouterr().out
    assert rc == 0, r["summary"]
    reach = r["reachability"]
    assert reach["skipped"] is None and reach["counts"] == {"reachable": 7, "unreachable": 1, "boundary-only": 0,
                                                            "unknown": 0}
    assert [v["k"] for v in reach["verdicts"] if v["verdict"] == "unreachable"] == [6]
    assert sorted(w["k"] for w in reach["required"]) == [0, 1, 2, 3, 4, 5, 7]
    assert set(reach["backends"]) == {"torch", "numpy", "onnx", "c"}
    for at in reach["backends"].values():
        assert at == {"required": True, "witnesses": 7, "chosen": 7, "first_miss": None}
    assert r["coverage"]["probes"]["counts"]["witness"] == 7
    assert r["coverage"]["probes"]["chosen"]["witness"] == [0, 1, 2, 3, 4, 5, 7]
    assert "seconds" in reach and "reachability" in r["seconds"]
    assert ("proven reachable 7, unreachable 1; every reachable one chosen by every backend at its witness)"
            in out)
    assert "7 reachability witnesses" in out
    # issue 31: the probes in the training domain (physical) apart from the others, which a verdict
    # over that domain says nothing about; no physical probe point chooses the unreachable 6
    cov = r["coverage"]
    inside = cov["probes"]["in_domain"]
    assert inside["witness"] == 7 and 0 < sum(inside.values()) < sum(cov["probes"]["counts"].values())
    assert 6 not in cov["chosen_on_physical_probes"] and set(cov["chosen_on_physical_probes"]) <= {0, 1, 2, 3, 4, 5, 7}
    physical = len(cov["chosen_on_physical_probes"])
    assert (f"{physical} at the {sum(inside.values())} physical probe points (in the training domain: the box, each "
            f"cos/sin pair on the circle), {len(cov['chosen'])} with all {sum(cov['probes']['counts'].values())} "
            "probe points and the episodes") in " ".join(out.split())


def lowered_at_witness(good):
    """A policy edit for ``planted``: the logit of the first sub-policy proven reachable lowered
    by more than its margin at its witness, so a backend built from it chooses another there."""
    from hcexport.pipeline.reachability import reachability
    from hcexport.policy import DenseLayer

    w = reachability(good)
    k = int(w.k[0])
    margin = next(v.witness_margin for v in w.verdicts if v.k == k)
    last = good.gate[-1]
    b = last.bias.copy()
    b[k] -= np.float32(margin + 1.0)
    return k, {"gate": (*good.gate[:-1], DenseLayer(last.weight, b))}


@pytest.mark.parametrize("backend", ["c", "onnx"])
def test_a_backend_that_chooses_otherwise_at_a_witness_fails(tmp_path, monkeypatch, backend):
    """A C (or ONNX) build of the bundled cartpole with one reachable sub-policy's gate row
    lowered. With --bound-scale 1e9 every flip counts as explained by rounding, so only the
    certified witness stands between the fault and a PASS: it fails, naming the backend, the
    sub-policy and the observation."""
    from hcexport.formats import checkpoint
    from hcexport.formats.checkpoint import to_policy

    k, edit = lowered_at_witness(to_policy(checkpoint.load(BUNDLED_CARTPOLE)))
    planted(monkeypatch, BUNDLED_CARTPOLE, lambda p: edit)
    rc, r = run_verify(BUNDLED_CARTPOLE, None, tmp_path, "--backends", f"torch,{backend}", "--bound-scale", "1e9")
    assert rc == 1 and not r["passed"]
    b = r["backends"][backend]
    assert not b["passed"] and b["flips_unexplained"] == 0 and b["probe"]["flips_unexplained"] == 0
    at = r["reachability"]["backends"][backend]
    assert at["chosen"] == 6 and at["first_miss"]["subpolicy"] == k
    assert r["reachability"]["backends"]["torch"]["chosen"] == 7  # the reference itself is right
    s = r["summary"]
    assert s.startswith(f"{backend} chose sub-policy {at['first_miss']['backend_subpolicy']} at the witness of "
                        f"sub-policy {k}") and "observation [" in s and "\n" not in s
    witness = next(w["witness"] for w in r["reachability"]["required"] if w["k"] == k)
    assert at["first_miss"]["observation"] == witness


def test_without_the_witnesses_the_same_fault_passes(tmp_path, monkeypatch):
    """Control for the test above: the same fault and --bound-scale, with reachability switched
    off, passes; the witness check is what caught it."""
    from hcexport.analysis.probes import Witnesses
    from hcexport.commands.verify import run as verify
    from hcexport.formats import checkpoint
    from hcexport.formats.checkpoint import to_policy

    _, edit = lowered_at_witness(to_policy(checkpoint.load(BUNDLED_CARTPOLE)))
    planted(monkeypatch, BUNDLED_CARTPOLE, lambda p: edit)
    monkeypatch.setattr(verify, "reachability", lambda policy: Witnesses(skipped="switched off"))
    rc, r = run_verify(BUNDLED_CARTPOLE, None, tmp_path, "--backends", "torch,c", "--bound-scale", "1e9")
    assert rc == 0 and r["passed"] and r["reachability"]["skipped"] == "switched off"
