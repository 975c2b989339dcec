"""A tree gate (hcexport.tree) as a self-contained ONNX model that onnxruntime runs.

    obs [N, n] --ai.onnx.ml TreeEnsembleClassifier--> label [N], scores [N, d_G]
    obs --IsNaN, IsInf, Or, Cast, ReduceMax--> bad [N]   (any non-finite element in the row)
    subpolicy = Where(bad, -1, label)                     int64 [N]: k, or -1 (NAME_ERR_NONFINITE_INPUT)
    logits    = Where(bad, 0, scores)                     float [N, d_G]: 1 at k, 0 elsewhere

The classifier holds one tree: every internal node a BRANCH_LEQ (x[feature] <= value goes to
the "true" node, as hcexport.tree's left), with the tree's float32 thresholds stored in the
FLOATS attribute ``nodes_values`` bit for bit, and ``nodes_missing_value_tracks_true`` 0. Each
leaf carries a weight for every class, 1 for its sub-policy and 0 for the others, so the scores
are the tree's one-hot choice and onnxruntime's two-class shortcut (one weight column) never
applies. onnxruntime compares a float input with float thresholds in float32, so its choice is
the numpy reference's and the C's exactly; tests/test_distill.py checks it at every threshold
and the float32 values on either side of it.

Non-finite rows are refused inside the graph, like the C refuses them, so a runtime that uses
gate.onnx alone returns the same error code; the outputs keep the MLP gate's names and types
(``logits`` float [N, d_G], ``subpolicy`` int64 [N]). The model is checked by onnx.checker
with full_check and never holds external data.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from hcexport import __version__
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.tree import ERR_NONFINITE_INPUT, RULE, TreeGate

ML_OPSET = 3
"""ai.onnx.ml opset of TreeEnsembleClassifier-3 (float thresholds in nodes_values)."""
MIN_OPSET = 13
"""ReduceMax, Where, IsInf and Or as used here are all in opset 13 (ReduceMax's axes is an
attribute up to opset 17 and an input from 18: both are written)."""


def _tree_attributes(tree: TreeGate, num_subpolicies: int) -> dict:
    internal = ~tree.is_leaf
    modes = ["BRANCH_LEQ" if internal[j] else "LEAF" for j in range(tree.nodes)]
    leaves = np.nonzero(tree.is_leaf)[0]
    class_nodeids, class_ids, class_weights = [], [], []
    for j in leaves:
        for c in range(num_subpolicies):
            class_nodeids.append(int(j))
            class_ids.append(c)
            class_weights.append(1.0 if c == int(tree.leaf[j]) else 0.0)
    return {
        "nodes_treeids": [0] * tree.nodes,
        "nodes_nodeids": list(range(tree.nodes)),
        "nodes_featureids": [int(f) if internal[j] else 0 for j, f in enumerate(tree.feature)],
        "nodes_values": [float(t) for t in tree.threshold],  # float32 values: the FLOATS attribute holds them exactly
        "nodes_modes": modes,
        "nodes_truenodeids": [int(c) if internal[j] else 0 for j, c in enumerate(tree.left)],
        "nodes_falsenodeids": [int(c) if internal[j] else 0 for j, c in enumerate(tree.right)],
        "nodes_missing_value_tracks_true": [0] * tree.nodes,
        "class_treeids": [0] * len(class_ids),
        "class_nodeids": class_nodeids,
        "class_ids": class_ids,
        "class_weights": class_weights,
        "classlabels_int64s": list(range(num_subpolicies)),
        "post_transform": "NONE",
    }


def tree_model(policy: PiecewiseLinearPolicy, opset: int) -> onnx.ModelProto:
    """The gate graph of a tree-gated ``policy`` (module docstring); passes onnx.checker."""
    tree = policy.tree
    if tree is None:
        raise BadInput("tree_model needs a tree-gated policy")
    if not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise BadInput(f"ONNX opset {opset} is not supported for a tree gate; expected {MIN_OPSET}.."
                       f"{onnx.defs.onnx_opset_version()}")
    d = policy.num_subpolicies
    inits = [numpy_helper.from_array(np.array(ERR_NONFINITE_INPUT, np.int64), "err_nonfinite"),
             numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
             numpy_helper.from_array(np.array(1, np.int64).reshape(1), "row_axis")]
    nodes = [
        helper.make_node("TreeEnsembleClassifier", ["obs"], ["label", "scores"], name="tree", domain="ai.onnx.ml",
                         **_tree_attributes(tree, d)),
        helper.make_node("IsNaN", ["obs"], ["is_nan"], name="is_nan"),
        helper.make_node("IsInf", ["obs"], ["is_inf"], name="is_inf"),
        helper.make_node("Or", ["is_nan", "is_inf"], ["nonfinite"], name="nonfinite"),
        helper.make_node("Cast", ["nonfinite"], ["nonfinite_f"], name="nonfinite_f", to=TensorProto.FLOAT),
    ]
    if opset >= 18:
        nodes.append(helper.make_node("ReduceMax", ["nonfinite_f", "row_axis"], ["bad_f"], name="bad_f", keepdims=1))
    else:
        nodes.append(helper.make_node("ReduceMax", ["nonfinite_f"], ["bad_f"], name="bad_f", axes=[1], keepdims=1))
    nodes += [
        helper.make_node("Greater", ["bad_f", "zero"], ["bad_col"], name="bad_col"),  # [N, 1]
        helper.make_node("Where", ["bad_col", "zero", "scores"], ["logits"], name="logits"),
        helper.make_node("Squeeze", ["bad_col", "row_axis"], ["bad"], name="bad"),
        helper.make_node("Where", ["bad", "err_nonfinite", "label"], ["subpolicy"], name="subpolicy"),
    ]
    graph = helper.make_graph(
        nodes, "hcexport_tree_gate",
        inputs=[helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", policy.obs_dim])],
        outputs=[helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", d]),
                 helper.make_tensor_value_info("subpolicy", TensorProto.INT64, ["N"])],
        initializer=inits,
    )
    opsets = [helper.make_opsetid("", opset), helper.make_opsetid("ai.onnx.ml", ML_OPSET)]
    model = helper.make_model(
        graph, opset_imports=opsets, producer_name="hcexport", producer_version=__version__,
        ir_version=helper.find_min_ir_version_for(opsets),
        doc_string=(f"Decision-tree gate of an hcexport piecewise-linear policy for {policy.env!r}, from checkpoint "
                    f"sha256 {policy.source_sha256}: depth {tree.depth}, {tree.leaves} leaves; {RULE}. "
                    "action = low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 * (high - low), with "
                    "coefficients.npy and bias.npy beside this file."),
    )
    helper.set_model_props(model, {"hcexport_version": __version__, "source_sha256": policy.source_sha256,
                                   "env": policy.env, "gate": "tree"})
    onnx.checker.check_model(model, full_check=True)
    return model


def model_bytes(policy: PiecewiseLinearPolicy, opset: int) -> bytes:
    return tree_model(policy, opset).SerializeToString()
