"""The tree gate (hcexport.tree), `hcexport distill`, and a tree-gated policy through every stage.

Every check here is shown to fail on the fault it exists for: a threshold one ulp off at a decision
boundary, a leaf naming a swapped sub-policy, a reversed <= in the C or the ONNX, a tampered tree
in the artifact, a perturbed coefficient.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import numpy as np
import onnx
import pytest
import torch

from hcexport import reference, trusted
from hcexport.analysis import domain as dm
from hcexport.analysis import tree_reach
from hcexport.backends import NumpyPolicy, OnnxPolicy
from hcexport.cli import main
from hcexport.commands.compile import compile_file
from hcexport.commands.distill.run import DistillOptions, distill, fit
from hcexport.errors import BadArtifact, BadCheckpoint, BadInput
from hcexport.formats import artifact, checkpoint, onnx_tree
from hcexport.resources import examples_dir
from hcexport.sim import contract
from hcexport.targets.c.build import CPolicy
from hcexport.tree import ERR_NONFINITE_INPUT, TreeGate, float32_threshold, from_nested

import faults

BUNDLED = examples_dir() / "cartpole_swingup_hc8.pt"
F32 = np.float32

# A hand-written swing-up tree over cartpole's features (1: pole_angle_cos, 4: pole_angular_velocity,
# 2: pole_angle_sin): upright -> B1, else by the angular velocity and the side the pole is on.
SWING = ("split", 1, F32(0.9), ("split", 4, F32(-1.5), ("leaf", 3), ("split", 2, F32(0.0), ("leaf", 4), ("leaf", 5))),
         ("leaf", 1))


def same_bits(a, b) -> bool:
    """The same dtype, shape and bytes: equal bit for bit."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def swing_tree() -> TreeGate:
    return from_nested(SWING)


@pytest.fixture(scope="module")
def tree_ckpt(tmp_path_factory):
    out = tmp_path_factory.mktemp("tree") / "tree.pt"
    checkpoint.save_tree(BUNDLED, swing_tree(), {"method": "hand-written for the tests"}, out)
    return out


@pytest.fixture(scope="module")
def tree_art(tree_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("art") / "art"
    compile_file(tree_ckpt, out, target="c")
    return out


def _next(x, direction):
    return np.nextafter(F32(x), F32(direction))


# ----------------------------------------------------------------------------- thresholds

def test_the_float32_threshold_decides_every_float32_as_the_float64_one():
    rng = np.random.default_rng(0)
    a = rng.standard_normal(2000).astype(F32)
    b = np.nextafter(a, F32(np.inf))  # neighbouring float32s: sklearn's midpoints lie between them
    t64 = np.concatenate([(a.astype(np.float64) + b) / 2, a.astype(np.float64), [0.0, -0.0, 1e-45, -1e-45, 3e38]])
    for t in t64:
        t32 = float32_threshold(t)
        assert float(t32) <= t and float(np.nextafter(t32, F32(np.inf))) > t  # the largest float32 <= t
        for x in (t32, _next(t32, np.inf), _next(t32, -np.inf), F32(t)):
            assert (x <= t32) == (float(x) <= t), (t, x)


def test_sklearn_and_the_tree_decide_alike_at_every_threshold_and_an_ulp_off_is_caught():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((400, 5)).astype(F32)
    k = (x[:, 0] > 0.3).astype(int) + 2 * (x[:, 3] > -0.2)
    from sklearn.tree import DecisionTreeClassifier

    clf = DecisionTreeClassifier(max_depth=4, random_state=0).fit(x, k)
    tree = fit(x, k, None, 4, 0)
    t = clf.tree_
    probes = []
    for j in np.nonzero(t.children_left >= 0)[0]:
        t32 = float32_threshold(t.threshold[j])
        for v in (t32, _next(t32, np.inf), _next(t32, -np.inf)):
            p = x.copy()
            p[:, t.feature[j]] = v
            probes.append(p)
    probes = np.concatenate(probes)
    assert np.array_equal(tree.choose(probes), clf.predict(probes))
    # planted: one threshold one ulp above its float32 value (what rounding to nearest can give)
    j = int(np.nonzero(~tree.is_leaf)[0][0])
    bumped = dataclasses.replace(tree, threshold=np.where(np.arange(tree.nodes) == j,
                                                          np.nextafter(tree.threshold, F32(np.inf)), tree.threshold))
    assert not np.array_equal(bumped.choose(probes), clf.predict(probes))


# ----------------------------------------------------------------------------- the description

def test_choose_goes_left_on_equal_and_refuses_non_finite_rows_like_the_c():
    tree = swing_tree()
    x = np.zeros((5, 5), F32)
    x[0, 1] = F32(0.9)  # equal: left
    x[1, 1] = _next(0.9, np.inf)  # one ulp above: right -> B1
    x[2, 4] = np.nan
    x[3, 0] = np.inf
    x[4, 1], x[4, 4] = F32(0.0), F32(-1.5)
    k = tree.choose(x)
    assert k[1] == 1 and k[0] != 1
    assert k[2] == k[3] == ERR_NONFINITE_INPUT == -1
    assert k[4] == 3  # -1.5 <= -1.5 goes left


@pytest.mark.parametrize("arrays, says", [
    (dict(feature=[0, -1, -1], threshold=[0.0, 0, 0], left=[1, -1, -1], right=[1, -1, -1], leaf=[-1, 0, 1]),
     "reached twice"),
    (dict(feature=[0, -1, 0], threshold=[0.0, 0, 0], left=[1, -1, 0], right=[2, -1, 1], leaf=[-1, 0, -1]),
     "outside 1 .. 2"),
    (dict(feature=[0, -1, -1, -1], threshold=[0.0, 0, 0, 0], left=[1, -1, -1, -1], right=[2, -1, -1, -1],
          leaf=[-1, 0, 1, 2]), "node 3 is not reached"),
    (dict(feature=[0, -1, -1], threshold=[np.nan, 0, 0], left=[1, -1, -1], right=[2, -1, -1], leaf=[-1, 0, 1]),
     "thresholds must be finite"),
    (dict(feature=[0, -1, -1], threshold=[0.0, 0, 0], left=[1, -1, -1], right=[2, -1, -1], leaf=[-1, 0, -3]),
     "chooses sub-policy -3"),
    (dict(feature=[0, -1, -1], threshold=[0.0, 0, 0], left=[1, -1, -1], right=[2, -1, -1], leaf=[2, 0, 1]),
     "only a leaf chooses"),
])
def test_a_malformed_tree_is_refused_on_construction(arrays, says):
    a = {k: np.asarray(v, F32 if k == "threshold" else np.int64) for k, v in arrays.items()}
    with pytest.raises(BadInput, match=says):
        TreeGate(**a)


def test_float64_thresholds_and_policy_mismatches_are_refused():
    t = swing_tree()
    with pytest.raises(BadInput, match="expected float32"):
        TreeGate(t.feature, t.threshold.astype(np.float64), t.left, t.right, t.leaf)
    assert t.problems(5, 8) is None
    assert "chooses sub-policy 4; the policy has 4 (0 .. 3)" in t.problems(5, 4)
    assert "compares feature 4; the policy has 3 features" in t.problems(3, 8)


def test_the_reference_applies_the_tree_and_the_unchanged_sub_policies(tree_ckpt):
    tree_policy = checkpoint.to_policy(checkpoint.load(tree_ckpt))
    neural = checkpoint.to_policy(checkpoint.load(BUNDLED))
    for name in ("coefficients", "bias"):  # bit for bit the neural policy's
        assert getattr(tree_policy, name).tobytes() == getattr(neural, name).tobytes()
    x = np.random.default_rng(2).standard_normal((300, 5)).astype(F32)
    actions, k = reference.act(tree_policy, x)
    assert np.array_equal(k, swing_tree().choose(x))
    assert np.array_equal(actions, reference.act_subpolicy(neural, k, x))
    x[0, 2] = np.nan
    a, k = reference.act(tree_policy, x[:1])
    assert k[0] == -1 and a[0, 0] == tree_policy.safe_action[0]


# ----------------------------------------------------------------------------- the checkpoint

def _rewritten(src, out, fn):
    d = torch.load(src, weights_only=True)
    fn(d)
    torch.save(d, out)
    return out


@pytest.mark.parametrize("edit, says", [
    (lambda d: d["tree"].__setitem__("feature_names", ["a", "b", "c", "d", "e"]), "does not read this policy's features"),
    (lambda d: d["tree"]["nodes"]["leaf"].__setitem__(2, 8), "chooses sub-policy 8; the policy has 8"),
    (lambda d: d["tree"]["nodes"]["threshold"].__setitem__(0, float("nan")), "thresholds must be finite"),
    (lambda d: d["tree"]["nodes"]["right"].__setitem__(0, 1), "reached twice"),
    (lambda d: d["tree"]["nodes"]["threshold"].__setitem__(0, 0.1), "0.1, which is not a float32 value"),
    (lambda d: d.__setitem__("gate", "forest"), "expected 'tree'"),
    (lambda d: d.pop("gate"), "has 'tree' without 'gate'"),
    (lambda d: d["tree"].__setitem__("num_subpolicies", 4), "the policy has 8 sub-policies"),
])
def test_a_bad_tree_checkpoint_is_refused_in_one_line(tree_ckpt, tmp_path, edit, says):
    bad = _rewritten(tree_ckpt, tmp_path / "bad.pt", edit)
    with pytest.raises(BadCheckpoint, match=says):
        checkpoint.load(bad)


def test_a_tree_checkpoint_keeps_the_actor_and_records_its_source(tree_ckpt):
    c = checkpoint.load(tree_ckpt)
    n = checkpoint.load(BUNDLED)
    assert c.tree_info["distilled_from"] == n.sha256
    assert all(same_bits(c.actor[k], n.actor[k]) for k in n.actor)
    with pytest.raises(BadInput, match="already a distilled"):
        checkpoint.save_tree(tree_ckpt, swing_tree(), {}, tree_ckpt.parent / "again.pt")


# ----------------------------------------------------------------------------- distill

def test_distill_runs_dagger_and_writes_a_tree_checkpoint(tmp_path):
    out = tmp_path / "t.pt"
    o = DistillOptions(model=BUNDLED, output=out, max_depth=2, iterations=2, episodes=1, select_episodes=1,
                       eval_episodes=1, max_steps=60, weighting="margin")
    r = distill(o)
    c = checkpoint.load(out)
    assert c.tree is not None and c.tree.depth <= 2
    rec = c.tree_info["distillation"]
    assert len(rec["history"]) == 2 and rec["weighting"] == "margin"
    assert rec["chosen_iteration"] == max(range(2), key=lambda i: (rec["history"][i]["selection_return"], -i))
    assert rec["eval_return"] == pytest.approx(np.mean(r.eval_returns))
    assert 0.0 <= rec["fidelity_own_states"] <= 1.0
    # the data, selection and evaluation seeds are disjoint
    assert rec["data_seeds"][0] > rec["selection_seeds"][1] > rec["eval_seeds"][1]


@pytest.mark.parametrize("flags, says", [
    (["--max-depth", "0"], r"--max-depth is 0, expected an integer in 1 \.\. 32"),
    (["--max-depth", "-3"], r"--max-depth is -3"),
    (["--max-depth", "2", "--iterations", "0"], "--iterations is 0"),
    (["--max-depth", "2", "--weighting", "q"], "--weighting is 'q'"),
    (["--max-depth", "2", "--select-seed", "5"], "the selection and evaluation seeds overlap"),
])
def test_distill_refuses_bad_flags_with_exit_2(tmp_path, capsys, flags, says):
    rc = main(["distill", str(BUNDLED), *flags, "-o", str(tmp_path / "t.pt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and re.search(says, err[0]), err
    assert not (tmp_path / "t.pt").exists()


# ----------------------------------------------------------------------------- compile: artifact, ONNX, C

def test_a_tree_artifact_is_marked_and_reads_back_bit_for_bit(tree_ckpt, tree_art):
    m = json.loads((tree_art / "manifest.json").read_text())
    assert m["gate"] == "tree" and m["tree"]["depth"] == 3 and m["tree"]["leaves"] == 4
    assert {"tree.json", "neural_gate.onnx", "gate.onnx", "hc_policy.h"} <= set(m["files"])
    art = artifact.load(tree_art)
    ref = dataclasses.replace(checkpoint.to_policy(checkpoint.load(tree_ckpt)))
    assert artifact.differences(ref, art.policy) == []
    assert m["stats"]["macs_per_step"] == 5  # the gate multiplies nothing
    ops = {n.op_type for n in onnx.load_model_from_string(art.files["gate.onnx"]).graph.node}
    assert "TreeEnsembleClassifier" in ops and "Gemm" not in ops


def _edges(policy):
    r = policy.need_ranges("the test")
    return tree_reach.edge_points(policy, r.min, r.max)


def test_numpy_onnx_and_c_agree_exactly_at_every_threshold(tree_art, tmp_path):
    t = trusted.open_artifact(tree_art)
    x = np.concatenate([_edges(t.policy), np.random.default_rng(3).standard_normal((500, 5)).astype(F32)])
    x[-1, 2], x[-2, 0] = np.nan, -np.inf
    want = NumpyPolicy(t.policy).act(x)[1]
    assert (want == -1).sum() == 2
    for name in ("onnx", "c"):
        b = trusted.make_backend(name, t, tmp_path)
        k = b.act(x)[1]
        assert np.array_equal(k, want), name
        lg = b.logits(x)
        assert np.array_equal(lg[want >= 0].argmax(1), want[want >= 0]) and not lg[want < 0].any()


def test_a_reversed_comparison_in_the_c_or_the_onnx_is_caught_at_the_thresholds(tree_art, tmp_path):
    t = trusted.open_artifact(tree_art)
    x = _edges(t.policy)
    want = NumpyPolicy(t.policy).act(x)[1]
    c_dir = tmp_path / "c"
    c_dir.mkdir()
    for f in ("hc_policy.h", "hc_runtime.h"):
        (c_dir / f).write_bytes(t.files[f])
    header = (c_dir / "hc_policy.h").read_text()
    assert header.count("] <= hc_policy_tree_threshold[") == 3
    (c_dir / "hc_policy.h").write_text(header.replace("] <= hc_policy_tree_threshold[", "] < hc_policy_tree_threshold["))
    c = CPolicy.build(c_dir, "hc_policy", 5, 1, 8, c_dir / "build")
    assert not np.array_equal(c.act(x)[1], want)
    # and trusted refuses that header before building anything
    bad = tmp_path / "bad"
    shutil.copytree(tree_art, bad)
    (bad / "hc_policy.h").write_bytes((c_dir / "hc_policy.h").read_bytes())
    faults.rehash(bad)
    with pytest.raises(BadArtifact, match="hc_policy.h: differs"):
        trusted.open_artifact(bad)
    model = onnx.load_model_from_string(t.files["gate.onnx"])
    node = next(n for n in model.graph.node if n.op_type == "TreeEnsembleClassifier")
    modes = next(a for a in node.attribute if a.name == "nodes_modes")
    modes.strings[:] = [b"BRANCH_LT" if m == b"BRANCH_LEQ" else m for m in modes.strings]
    lt = OnnxPolicy(model.SerializeToString(), t.policy)
    assert not np.array_equal(lt.act(x)[1], want)
    assert np.array_equal(OnnxPolicy(t.files["gate.onnx"], t.policy).act(x)[1], want)


def test_onnx_tree_has_no_two_class_shortcut(tree_ckpt):
    p = checkpoint.to_policy(checkpoint.load(tree_ckpt))
    last = dataclasses.replace(p.gate[-1], weight=p.gate[-1].weight[:2], bias=p.gate[-1].bias[:2])
    two = dataclasses.replace(p, coefficients=p.coefficients[:2], gate=(*p.gate[:-1], last),
                              tree=from_nested(("split", 1, F32(0.5), ("leaf", 1), ("leaf", 0))))
    x = np.random.default_rng(4).standard_normal((200, 5)).astype(F32)
    o = OnnxPolicy(onnx_tree.model_bytes(two, 17), two)
    assert np.array_equal(o.act(x)[1], two.tree.choose(x))


@pytest.mark.parametrize("fault, says", [
    ("swap_leaf", "sub-policy of leaf"), ("ulp", "bit for bit"), ("coefficient", "coefficients of sub-policy 0"),
])
def test_verify_finds_an_artifact_that_is_not_the_checkpoints_tree(tree_ckpt, tree_art, tmp_path, fault, says):
    p = artifact.load(tree_art).policy
    tree = p.tree
    if fault == "swap_leaf":  # leaf 3 chooses B4: name B0 instead
        p = dataclasses.replace(p, tree=dataclasses.replace(tree, leaf=np.where(tree.leaf == 4, 0, tree.leaf)))
    elif fault == "ulp":
        p = dataclasses.replace(p, tree=dataclasses.replace(tree, threshold=np.where(
            tree.is_leaf, tree.threshold, np.nextafter(tree.threshold, F32(np.inf)))))
    else:
        c = p.coefficients.copy()
        c[0, 0, 0] += F32(1e-3)
        p = dataclasses.replace(p, coefficients=c)
    other = tmp_path / "other"
    from hcexport.commands.compile import compile_policy

    compile_policy(p, other)  # a consistent artifact of another tree: only the comparison finds it
    trusted.open_artifact(other)
    rc = main(["verify", "--env", "cartpole_swingup", "--model", str(tree_ckpt), "--artifact", str(other),
               "--episodes", "1", "--max-steps", "5", "--backends", "onnx", "--quiet"])
    assert rc == 1
    assert any(says in d for d in artifact.differences(checkpoint.to_policy(checkpoint.load(tree_ckpt)), p))


def test_a_tampered_tree_json_is_refused_even_rehashed(tree_art, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tree_art, bad)
    d = json.loads((bad / "tree.json").read_text())
    d["nodes"]["leaf"][-1] = 0  # the upright leaf B1 -> B0
    (bad / "tree.json").write_text(json.dumps(d, separators=(",", ":")) + "\n")
    faults.rehash(bad)
    with pytest.raises(BadArtifact, match="gate.onnx: is not the tree of tree.json"):
        artifact.load(bad)
    rc = main(["explain", str(bad), "-o", str(tmp_path / "x"), "--episodes", "1", "--max-steps", "5"])
    assert rc == 1 and not (tmp_path / "x").exists()


def test_int8_and_torch_are_refused_for_a_tree(tree_ckpt, tree_art, tmp_path):
    with pytest.raises(BadInput, match="a tree only compares float32 values"):
        compile_file(tree_ckpt, tmp_path / "q", precision="int8")
    with pytest.raises(BadInput, match="torch runs the neural actor"):
        trusted.make_backend("torch", trusted.open_artifact(tree_art), tmp_path)


# ----------------------------------------------------------------------------- verify, prove

def test_verify_passes_a_tree_checkpoint_exactly_and_reports_fidelity(tree_ckpt, tmp_path, capsys):
    rc = main(["verify", "--env", "cartpole_swingup", "--model", str(tree_ckpt), "--episodes", "1", "--max-steps", "40",
               "--backends", "onnx,c", "--quiet", "--json", str(tmp_path / "v.json")])
    out = capsys.readouterr().out
    rep = json.loads((tmp_path / "v.json").read_text())
    assert rc == 0 and rep["passed"] and rep["reference_backend"] == "numpy"
    for b in rep["backends"].values():
        assert b["subpolicy_agreement"] == 1.0 and b["probe"]["subpolicy_agreement"] == 1.0
    assert 0 <= rep["fidelity"]["fidelity"] <= 1 and "fidelity to the neural gate" in out
    assert rep["reachability"]["counts"]["reachable"] == 4  # one per leaf: B1, B3, B4, B5


def test_tree_reachability_is_exact_over_the_circle():
    p = checkpoint.to_policy(checkpoint.load(BUNDLED))
    # leaf B2 needs cos > 0.9 and sin > 0.9: off the unit circle, so unreachable although its box is not empty
    t = from_nested(("split", 1, F32(0.9), ("leaf", 0), ("split", 2, F32(0.9), ("leaf", 1), ("leaf", 2))))
    p = dataclasses.replace(p, tree=t)
    d = dm.training_domain(p, contract.circles("cartpole_swingup"))
    result, leaves = tree_reach.decide(p, d)
    v = {x.k: x.verdict for x in result.verdicts}
    assert v[0] == v[1] == "reachable" and v[2] == "unreachable" and v[3] == "unreachable"
    for x in result.verdicts:
        if x.verdict == "reachable":
            assert d.physical32(x.witness[None])[0] and t.choose(x.witness)[0] == x.k
    samples = d.sample(20000, np.random.default_rng(0))  # brute force agrees: nothing physical reaches B2
    assert set(np.unique(t.choose(samples))) == {0, 1}
    # the exact radius: the smallest noise that reaches another sub-policy's box
    x = np.array([[0.0, 0.5, 0.0, 0.0, 0.0]], F32)
    r = tree_reach.exact_radii(p, x, np.ones(5))
    assert r.radius[0] == pytest.approx(0.4, abs=1e-6)  # cos 0.5 -> just past 0.9


def test_prove_runs_the_exact_tree_verdicts_on_every_backend(tree_ckpt, tmp_path):
    rc = main(["prove", str(tree_ckpt), "--episodes", "1", "--max-steps", "20", "--quiet",
               "--json", str(tmp_path / "p.json")])
    rep = json.loads((tmp_path / "p.json").read_text())
    assert rc == 0 and rep["gate"] == "tree" and rep["delta"] == 0.0
    assert set(rep["witness_backends"]) == {"numpy", "onnx", "c"}
    assert rep["counts"]["reachable"] == 4 and rep["counts"]["unknown"] == 0


def test_evaluate_runs_the_tree(tree_ckpt):
    from hcexport.commands import evaluate

    r = evaluate.run(tree_ckpt, episodes=1)
    assert sum(r["usage"]) == 1000 and set(np.nonzero(r["usage"])[0]) <= {1, 3, 4, 5}


def test_explain_draws_the_tree_and_prints_its_rules_with_share_and_fidelity(tree_ckpt, tmp_path):
    from hcexport.commands.explain import run as explain

    s = explain.run(tree_ckpt, tmp_path / "x", episodes=1, max_steps=30)
    assert s["backend"] == "numpy" and {"tree.png", "rules.txt", "card.html"} <= set(s["files"])
    rules = (tmp_path / "x" / "rules.txt").read_text()
    assert rules.startswith("if pole_angle_cos <= 0.9:") and "pole_angular_velocity <= -1.5 [rad/s]:" in rules
    assert rules.count("-> B") == 4 and "% of steps, fidelity" in rules
    use = json.loads((tmp_path / "x" / "usage.json").read_text())
    assert sum(r["steps"] for r in use["tree"]["leaf_rows"]) == 30
    card = (tmp_path / "x" / "card.html").read_text()
    assert "a decision tree" in card and "leaf boxes (exact)" in card


def test_a_tree_of_one_leaf_compiles_and_runs(tmp_path):
    p = checkpoint.to_policy(checkpoint.load(BUNDLED))
    p = dataclasses.replace(p, tree=from_nested(("leaf", 6)), sensors=contract.for_policy(p))
    t = trusted.from_policy(p)
    x = np.random.default_rng(5).standard_normal((50, 5)).astype(F32)
    assert set(trusted.make_backend("c", t, tmp_path).act(x)[1]) == {6}
    assert trusted.run_selftest(t, tmp_path)["failed"] == 0


def test_the_shipped_tree_is_the_bundled_policy_gated_by_a_depth_4_tree_and_keeps_95_percent():
    path = examples_dir() / "cartpole_swingup_hc8_tree.pt"
    c, n = checkpoint.load(path), checkpoint.load(BUNDLED)
    assert c.tree is not None and c.tree.depth <= 4 and c.tree_info["distilled_from"] == n.sha256
    assert all(same_bits(c.actor[k], n.actor[k]) for k in n.actor)  # coefficients, bias, neural gate unchanged
    rec = c.tree_info["distillation"]
    assert rec["eval_seeds"] == [0, 9] and rec["eval_return"] >= 0.95 * 859.0
    assert rec["command"] == "hcexport " + (examples_dir() / "cartpole_swingup_hc8_tree.command.txt").read_text(
    ).split("hcexport ", 1)[1].strip()
    # the record is what the tree does: seed 0, replayed here
    from hcexport.sim.rollout import rollout, single

    p = checkpoint.to_policy(c)
    assert rollout(p.env, 0, single(NumpyPolicy(p)), p.observation_keys).ret == pytest.approx(rec["eval_returns"][0],
                                                                                               abs=1e-9)


def test_the_shipped_walker_tree_keeps_90_percent_at_depth_6():
    """The README's walker figure: depth 6, 51 leaves, 691.3 over task seeds 0-9 against the neural
    policy's 747.5 in the same run (92.5 %), the coefficients and neural gate bit for bit."""
    path = examples_dir() / "walker_walk_hc8_tree.pt"
    c, n = checkpoint.load(path), checkpoint.load(examples_dir() / "walker_walk_hc8.pt")
    assert c.tree is not None and c.tree.depth == 6 and c.tree.leaves == 51
    assert c.tree_info["distilled_from"] == n.sha256
    assert all(same_bits(c.actor[k], n.actor[k]) for k in n.actor)
    rec = c.tree_info["distillation"]
    assert rec["eval_seeds"] == [0, 9] and rec["eval_return"] >= 0.9 * rec["neural_eval_return"]
    assert (round(rec["eval_return"], 1), round(rec["neural_eval_return"], 1)) == (691.3, 747.5)
    assert rec["command"] == (examples_dir() / "walker_walk_hc8_tree.command.txt").read_text().strip()
    from hcexport.sim.rollout import rollout, single

    p = checkpoint.to_policy(c)
    assert rollout(p.env, 0, single(NumpyPolicy(p)), p.observation_keys).ret == pytest.approx(rec["eval_returns"][0],
                                                                                               abs=1e-9)
