"""formats.artifact.differences, tree_differences and the manifest's file list, message by message
(issue 26: the mutation run's survivors in artifact.py were the messages and branches no test
read). verify and compare print these lines when an artifact is not its checkpoint, so each names
the tensor, the sub-policy, the node or the name, and shows what it is against what was expected:
shapes of another policy, gate depth and widths, names differing at an index (40 characters shown)
or in number, the task (60 characters), the source hash (16 hex digits), and every part of a tree
gate, thresholds bit for bit."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from hcexport.commands.compile import compile_file
from hcexport.errors import BadArtifact
from hcexport.formats import artifact, checkpoint
from hcexport.tree import TreeGate

from conftest import REPO
from factories import random_checkpoint

TREE = REPO / "examples" / "cartpole_swingup_hc8_tree.pt"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("diff")

    def policy(name, **kw):
        return checkpoint.to_policy(checkpoint.load(random_checkpoint(d / f"{name}.pt", seed=1, **kw)))

    return {"a": policy("a", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,)),
            "other": policy("o", obs_dim=5, act_dim=2, num_subpolicies=3, gate_hidden=(8, 8)),
            "narrow": policy("n", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(6,)),
            "tree": checkpoint.to_policy(checkpoint.load(TREE))}


def test_identical_policies_have_no_difference(made):
    a = made["a"]
    assert artifact.differences(a, dataclasses.replace(a)) == [] and artifact.policies_identical(a, a)


def test_a_policy_of_other_sizes_is_named_tensor_by_tensor(made):
    a, o = made["a"], made["other"]
    got = artifact.differences(a, o)
    assert got[:5] == ["coefficients have shape [3, 2, 5], expected [4, 1, 5]",
                       "bias differs from the checkpoint's: shape [2], expected [1]",
                       "action_low differs from the checkpoint's: shape [2], expected [1]",
                       "action_high differs from the checkpoint's: shape [2], expected [1]",
                       "gate has 3 layers, expected 2"], got
    assert f"source_sha256 is {o.source_sha256[:16]}..., expected {a.source_sha256[:16]}..." == got[-1]


def test_gate_widths_and_each_logit_row_are_named(made):
    a, n = made["a"], made["narrow"]
    got = [g for g in artifact.differences(a, n) if g.startswith("gate")]
    assert got[:3] == ["gate layer 0 weight has shape [6, 5], expected [8, 5]",
                       "gate layer 0 bias has shape [6], expected [8]",
                       "gate layer 1 weight has shape [4, 6], expected [4, 8]"], got
    assert [g.split(" (its logit)")[0] for g in got[3:]] == [f"gate layer 1 bias of sub-policy {j}" for j in range(4)]


def test_one_value_is_named_with_its_position_and_both_values(made):
    a = made["a"]
    c = np.array(a.coefficients)
    c[3, 0, 4] = np.float32(0.5) if c[3, 0, 4] != 0.5 else np.float32(0.25)
    got = artifact.differences(a, dataclasses.replace(a, coefficients=c))
    assert got == [f"coefficients of sub-policy 3 differ from the checkpoint's: 1 of 5 values differ; first at "
                   f"[0, 4]: {float(c[3, 0, 4])!r}, expected {float(a.coefficients[3, 0, 4])!r}"]


def with_task(p, **changes):
    return dataclasses.replace(p, task=dataclasses.replace(p.task, **changes))


def test_names_differ_at_an_index_or_in_number_and_the_task_and_hash(made):
    a = made["a"]
    t = a.task
    stem = "x" * 39
    ref = with_task(a, feature_names=t.feature_names[:2] + (stem + "A" + "z" * 20,) + t.feature_names[3:])
    cand = with_task(a, feature_names=t.feature_names[:2] + (stem + "B" + "z" * 20,) + t.feature_names[3:],
                     observation_keys=t.observation_keys[:1], env="walker_walk" + "y" * 60)
    cand = dataclasses.replace(cand, source_sha256="f" * 64)
    assert len(t.observation_keys) == 2
    assert artifact.differences(ref, cand) == [
        "observation_keys differ at [1]: 1 names, expected 2",
        f"feature_names differ at [2]: {stem + 'B'!r}, expected {stem + 'A'!r}",
        f"env is {'walker_walk' + 'y' * 49!r}, expected 'cartpole_swingup'",
        f"source_sha256 is {'f' * 16}..., expected {a.source_sha256[:16]}..."]
    assert artifact.differences(cand, a)[-2] == f"env is 'cartpole_swingup', expected {'walker_walk' + 'y' * 49!r}"
    more = with_task(a, action_names=("a" * 41,))
    assert artifact.differences(more, a) == [f"action_names differ at [0]: {t.action_names[0]!r}, expected {'a' * 40!r}"]


def tree_with(tree: TreeGate, **arrays) -> TreeGate:
    fields = {f: np.array(getattr(tree, f)) for f in ("feature", "threshold", "left", "right", "leaf")}
    for name, edit in arrays.items():
        edit(fields[name])
    return TreeGate(**fields)


def test_every_part_of_a_tree_gate_is_named(made):
    p = made["tree"]
    tree = p.tree
    inner = int(np.flatnonzero(tree.left >= 0)[1])
    leaf = int(np.flatnonzero(tree.left < 0)[2])
    assert artifact.tree_differences(None, None) == []
    assert artifact.tree_differences(tree, None) == ["gate is the neural MLP, expected a decision tree"]
    assert artifact.tree_differences(None, tree) == ["gate is a decision tree, expected the neural MLP"]
    assert "gate is the neural MLP, expected a decision tree" in artifact.differences(p, dataclasses.replace(p, tree=None))
    one = TreeGate(feature=[-1], threshold=np.zeros(1, np.float32), left=[-1], right=[-1], leaf=[0])
    assert artifact.tree_differences(tree, one) == [f"tree has 1 nodes, expected {tree.nodes}"]

    def set_at(j, v):
        def edit(x):
            x[j] = v
        return edit

    other_leaf = (int(tree.leaf[leaf]) + 1) % p.num_subpolicies
    other_feature = (int(tree.feature[inner]) + 1) % p.obs_dim
    swapped = tree_with(tree, left=set_at(inner, tree.right[inner]), right=set_at(inner, tree.left[inner]))
    assert artifact.tree_differences(tree, swapped) == [
        f"tree left of node {inner} is {int(tree.right[inner])}, expected {int(tree.left[inner])}",
        f"tree right of node {inner} is {int(tree.left[inner])}, expected {int(tree.right[inner])}"]
    assert artifact.tree_differences(tree, tree_with(tree, leaf=set_at(leaf, other_leaf))) == [
        f"tree sub-policy of leaf {leaf} is {other_leaf}, expected {int(tree.leaf[leaf])}"]
    assert artifact.tree_differences(tree, tree_with(tree, feature=set_at(inner, other_feature))) == [
        f"tree feature of node {inner} is {other_feature}, expected {int(tree.feature[inner])}"]
    up = np.nextafter(tree.threshold[inner], np.float32(np.inf))
    assert artifact.tree_differences(tree, tree_with(tree, threshold=set_at(inner, up))) == [
        f"tree threshold of node {inner} is {float(up)!r}, expected {float(tree.threshold[inner])!r} (bit for bit)"]
    # through differences, as verify calls it
    assert f"tree has 1 nodes, expected {tree.nodes}" in artifact.differences(p, dataclasses.replace(p, tree=one))


# -- the manifest's list of files -----------------------------------------------------------------

@pytest.fixture(scope="module")
def art(tmp_path_factory, made):
    d = tmp_path_factory.mktemp("art")
    compile_file(random_checkpoint(d / "m.pt", obs_dim=5, act_dim=1, num_subpolicies=4, gate_hidden=(8,), seed=2),
                 d / "art", target="c")
    return d / "art"


def edited(art: Path, tmp_path: Path, edit) -> Path:
    out = tmp_path / "e"
    shutil.copytree(art, out)
    m = json.loads((out / artifact.MANIFEST).read_text())
    edit(m, out)
    (out / artifact.MANIFEST).write_text(json.dumps(m, indent=2))
    return out


def _files(value):
    def edit(m, _):
        m["files"] = value
    return edit


def _digest(value):
    def edit(m, _):
        m["files"]["hc_policy.h"] = value
    return edit


def _drop_gate(m, out):
    del m["files"][artifact.GATE]
    (out / artifact.GATE).unlink()


@pytest.mark.parametrize("edit, says", [
    (_files(["hc_policy.h"]), r"manifest.json: 'files' is not an object of file name to sha256$"),
    (_digest("z" * 64), r"manifest.json: sha256 of 'hc_policy.h' is 'zzzz.*'; expected 64 hex digits$"),
    (_digest("abc"), r"manifest.json: sha256 of 'hc_policy.h' is 'abc'; expected 64 hex digits$"),
    (_digest(7), r"manifest.json: sha256 of 'hc_policy.h' is 7; expected 64 hex digits$"),
    (_drop_gate, rf"manifest.json: 'files' does not list {re.escape(artifact.GATE)}$"),
    (_files({"../hc_policy.h": "0" * 64}), r"manifest.json: file name '../hc_policy.h' is not a plain file name inside "
                                           r"the artifact$"),
    (_digest("0" * 64), r"hc_policy.h: sha256 is [0-9a-f]{16}\.\.\. but manifest.json lists 0{16}\.\.\.; the file "
                        r"was changed$"),
])
def test_the_file_list_is_refused_naming_the_manifest_and_the_entry(art, tmp_path, edit, says):
    bad = edited(art, tmp_path, edit)
    with pytest.raises(BadArtifact, match=says) as e:
        artifact.load(bad)
    assert str(e.value).startswith(str(bad)), e.value
