"""The gate of a piecewise-linear policy as a self-contained ONNX model, and the way back.

The graph is written with onnx.helper straight from the frozen float32 layers (torch is never
involved, so no tracing quirks and no stray Gumbel noise can reach it):

    obs [N, n] --Gemm(transB=1)--Relu-- ... --Gemm(transB=1)--> logits [N, d_G]
                                                                   |--ArgMax(axis=1, keepdims=0,
                                                                   |   select_last_index=0)--> subpolicy [N] int64

Gemm with transB=1 takes the weight in torch's [out, in] layout unchanged, so the initializers
hold exactly the policy's bits (numpy_helper.from_array copies the raw float32 bytes).
``select_last_index=0`` makes ONNX break ties like numpy, torch and the C code: the first
maximal logit wins. Every initializer is stored inline; external data is never written and
is refused on reading (ONNX external-data paths have had traversal and symlink CVEs).

``read_gate`` accepts exactly the structure ``gate_model`` writes and nothing else, so a
loaded artifact cannot smuggle in another graph under the same file name.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from hcexport import __version__
from hcexport.errors import BadArtifact, BadInput
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy

ONNX_OPSET = 17
MIN_OPSET = 12
"""ArgMax's select_last_index attribute first appeared in opset 12."""

TIE_RULE = "first maximal logit (ArgMax select_last_index=0)"
_ARGMAX_ATTRS = {"axis": 1, "keepdims": 0, "select_last_index": 0}


def gate_model(policy: PiecewiseLinearPolicy, opset: int = ONNX_OPSET) -> onnx.ModelProto:
    """Build the gate graph of ``policy``; it passes ``onnx.checker`` with ``full_check``."""
    if not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise BadInput(f"ONNX opset {opset} is not supported; expected {MIN_OPSET}.."
                       f"{onnx.defs.onnx_opset_version()}")
    nodes, inits = [], []
    x = "obs"
    last = len(policy.gate) - 1
    for i, layer in enumerate(policy.gate):
        w, b = f"gate.{i}.weight", f"gate.{i}.bias"
        inits += [numpy_helper.from_array(layer.weight, w), numpy_helper.from_array(layer.bias, b)]
        y = "logits" if i == last else f"gemm_{i}"
        nodes.append(helper.make_node("Gemm", [x, w, b], [y], name=f"gemm_{i}", transB=1))
        if i != last:
            x = f"relu_{i}"
            nodes.append(helper.make_node("Relu", [y], [x], name=f"relu_{i}"))
    nodes.append(helper.make_node("ArgMax", ["logits"], ["subpolicy"], name="argmax",
                                  axis=1, keepdims=0, select_last_index=0))
    d = policy.num_subpolicies
    graph = helper.make_graph(
        nodes, "hcexport_gate",
        inputs=[helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", policy.obs_dim])],
        outputs=[helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", d]),
                 helper.make_tensor_value_info("subpolicy", TensorProto.INT64, ["N"])],
        initializer=inits,
    )
    opsets = [helper.make_opsetid("", opset)]
    model = helper.make_model(
        graph, opset_imports=opsets, producer_name="hcexport", producer_version=__version__,
        # The oldest IR version that can carry this opset, so older runtimes can load it too.
        ir_version=helper.find_min_ir_version_for(opsets),
        doc_string=(f"Gate of an hcexport piecewise-linear policy for {policy.env!r}, from "
                    f"checkpoint sha256 {policy.source_sha256}. The deployed sub-policy is the "
                    f"{TIE_RULE}; action = low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 "
                    f"* (high - low), with coefficients.npy and bias.npy beside this file."),
    )
    helper.set_model_props(model, {"hcexport_version": __version__,
                                   "source_sha256": policy.source_sha256, "env": policy.env})
    onnx.checker.check_model(model, full_check=True)
    return model


def model_bytes(policy: PiecewiseLinearPolicy, opset: int = ONNX_OPSET) -> bytes:
    """The serialized gate: one self-contained protobuf, never external data."""
    return gate_model(policy, opset).SerializeToString()


def tensors(graph: onnx.GraphProto) -> Iterator[onnx.TensorProto]:
    """Every tensor a graph holds: initializers, sparse ones, node attributes, subgraphs."""
    yield from graph.initializer
    for sp in graph.sparse_initializer:
        yield from (sp.values, sp.indices)
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("sparse_tensor"):
                yield from (attr.sparse_tensor.values, attr.sparse_tensor.indices)
            for g in ([attr.g] if attr.HasField("g") else []) + list(attr.graphs):
                yield from tensors(g)


def refuse_external_data(model: onnx.ModelProto, source: str = "gate.onnx") -> None:
    """Raise BadArtifact if any tensor points at data outside the file (checked before anything
    else touches the model, so no path in it is ever opened)."""
    for t in tensors(model.graph):
        if t.data_location == TensorProto.EXTERNAL or len(t.external_data):
            raise BadArtifact(f"{source}: tensor {t.name!r} uses external data; "
                              "expected a self-contained model with every initializer inline")


def read_gate(model: onnx.ModelProto, source: str = "gate.onnx") -> tuple[DenseLayer, ...]:
    """Read the gate layers back from a model written by ``gate_model``.

    The graph must be exactly the Gemm/Relu chain ending in ArgMax, with the attributes,
    names, dtypes and initializers ``gate_model`` writes; anything else is a BadArtifact
    naming ``source``.
    """
    def bad(what: str) -> BadArtifact:
        return BadArtifact(f"{source}: {what}")

    refuse_external_data(model, source)
    g = model.graph
    if model.functions or g.sparse_initializer:
        raise bad("holds functions or sparse initializers; expected a plain Gemm/Relu chain")
    if [i.name for i in g.input] != ["obs"]:
        raise bad(f"inputs are {[i.name for i in g.input]}; expected ['obs']")
    if [o.name for o in g.output] != ["logits", "subpolicy"]:
        raise bad(f"outputs are {[o.name for o in g.output]}; expected ['logits', 'subpolicy']")
    inits = {t.name: t for t in g.initializer}
    if len(inits) != len(g.initializer):
        raise bad("has two initializers with the same name")
    nodes = list(g.node)
    if not nodes or nodes[-1].op_type != "ArgMax":
        raise bad("does not end in ArgMax")
    chain, argmax = nodes[:-1], nodes[-1]
    expected_ops = ["Relu" if j % 2 else "Gemm" for j in range(len(chain))]
    if [n.op_type for n in chain] != expected_ops or len(chain) % 2 == 0:
        raise bad(f"nodes are {[n.op_type for n in nodes]}; expected Gemm (Relu Gemm)* ArgMax")
    for n in nodes:
        if n.domain not in ("", "ai.onnx"):
            raise bad(f"node {n.name!r} is in domain {n.domain!r}; expected the default domain")
    layers: list[DenseLayer] = []
    x, used = "obs", set()
    for n in chain:
        if n.op_type == "Relu":
            if list(n.input) != [x] or len(n.output) != 1 or n.attribute:
                raise bad(f"Relu node {n.name!r} is not wired as written by hcexport")
            x = n.output[0]
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        if attrs.get("transB") != 1 or attrs.get("transA", 0) != 0 or \
                attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0 or \
                set(attrs) - {"transA", "transB", "alpha", "beta"}:
            raise bad(f"Gemm node {n.name!r} has attributes {attrs}; expected transB=1 only")
        if len(n.input) != 3 or n.input[0] != x or len(n.output) != 1:
            raise bad(f"Gemm node {n.name!r} is not wired as written by hcexport")
        w, b = (_float32(inits, name, bad) for name in n.input[1:])
        used.update(n.input[1:])
        if w.ndim != 2 or b.shape != (w.shape[0],) or (layers and layers[-1].out_dim != w.shape[1]):
            raise bad(f"Gemm node {n.name!r} has weight {w.shape} and bias {b.shape}, "
                      "which do not chain")
        layers.append(DenseLayer(w, b))
        x = n.output[0]
    if x != "logits" or list(argmax.input) != ["logits"] or list(argmax.output) != ["subpolicy"]:
        raise bad("the last Gemm and the ArgMax are not wired to 'logits' and 'subpolicy'")
    attrs = {a.name: helper.get_attribute_value(a) for a in argmax.attribute}
    if attrs != _ARGMAX_ATTRS:
        raise bad(f"ArgMax attributes are {attrs}; expected {_ARGMAX_ATTRS}")
    if set(inits) != used:
        raise bad(f"unused initializers {sorted(set(inits) - used)}")
    _check_io(g, layers, bad)
    return tuple(layers)


def _float32(inits: dict, name: str, bad) -> np.ndarray:
    if name not in inits:
        raise bad(f"Gemm input {name!r} is not an initializer")
    t = inits[name]
    if t.data_type != TensorProto.FLOAT:
        raise bad(f"initializer {name!r} has data type "
                  f"{TensorProto.DataType.Name(t.data_type)}; expected FLOAT")
    return numpy_helper.to_array(t)


def _check_io(g: onnx.GraphProto, layers: list[DenseLayer], bad) -> None:
    """The declared input and output types must match the layers: [N, n] -> [N, d_G], [N]."""
    expected = {"obs": (TensorProto.FLOAT, [None, layers[0].in_dim]),
                "logits": (TensorProto.FLOAT, [None, layers[-1].out_dim]),
                "subpolicy": (TensorProto.INT64, [None])}
    for vi in list(g.input) + list(g.output):
        elem, dims = expected[vi.name]
        tt = vi.type.tensor_type
        got = [d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim]
        if tt.elem_type != elem or not tt.HasField("shape") or got != dims:
            raise bad(f"{vi.name!r} is {TensorProto.DataType.Name(tt.elem_type)} {got}; "
                      f"expected {TensorProto.DataType.Name(elem)} {dims} (None: symbolic batch)")
