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
from typing import TYPE_CHECKING

import numpy as np

from hcexport import __version__
from hcexport.errors import BadArtifact, BadInput
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy

if TYPE_CHECKING:
    import onnx

ONNX_OPSET = 17
MIN_OPSET = 12
"""ArgMax's select_last_index attribute first appeared in opset 12."""
IR_VERSION = 8
"""The oldest IR version that can carry opset 17 (onnx.helper.find_min_ir_version_for; tested)."""

TIE_RULE = "first maximal logit (ArgMax select_last_index=0)"
_ARGMAX_ATTRS = {"axis": 1, "keepdims": 0, "select_last_index": 0}
_FLOAT, _INT64 = 1, 7
"""TensorProto.DataType FLOAT and INT64."""
_ATTR_INT = 2
"""AttributeProto.AttributeType INT."""


def _doc(policy: PiecewiseLinearPolicy) -> str:
    return (f"Gate of an hcexport piecewise-linear policy for {policy.env!r}, from "
            f"checkpoint sha256 {policy.source_sha256}. The deployed sub-policy is the "
            f"{TIE_RULE}; action = low + (tanh(coefficients[k] @ obs + bias) + 1) / 2 "
            f"* (high - low), with coefficients.npy and bias.npy beside this file.")


def _props(policy: PiecewiseLinearPolicy) -> dict[str, str]:
    return {"hcexport_version": __version__, "source_sha256": policy.source_sha256, "env": policy.env}


def gate_model(policy: PiecewiseLinearPolicy, opset: int = ONNX_OPSET) -> onnx.ModelProto:
    """Build the gate graph of ``policy`` with onnx.helper; it passes ``onnx.checker`` with
    ``full_check``. (``model_bytes`` writes the same bytes for the default opset without onnx.)"""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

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
        doc_string=_doc(policy),
    )
    helper.set_model_props(model, _props(policy))
    onnx.checker.check_model(model, full_check=True)
    return model


def model_bytes(policy: PiecewiseLinearPolicy, opset: int = ONNX_OPSET) -> bytes:
    """The serialized gate: one self-contained protobuf, never external data.

    For the default opset the bytes are written here, field by field in the order protobuf
    serializes them (field number order; every field gate_model sets, and only those), without
    importing onnx, which costs more than the rest of compile. tests/test_onnx_export.py checks
    that they equal gate_model(policy).SerializeToString() byte for byte (so they pass the checker
    gate_model runs) on gates of many shapes and names; verify reads every gate.onnx back through
    onnx.checker. Any other opset goes through onnx.helper."""
    if opset != ONNX_OPSET:
        return gate_model(policy, opset).SerializeToString()
    nodes, inits = [], []
    x = "obs"
    last = len(policy.gate) - 1
    for i, layer in enumerate(policy.gate):
        w, b = f"gate.{i}.weight", f"gate.{i}.bias"
        inits += [_tensor(w, layer.weight), _tensor(b, layer.bias)]
        y = "logits" if i == last else f"gemm_{i}"
        nodes.append(_node("Gemm", [x, w, b], [y], f"gemm_{i}", {"transB": 1}))
        if i != last:
            x = f"relu_{i}"
            nodes.append(_node("Relu", [y], [x], f"relu_{i}", {}))
    nodes.append(_node("ArgMax", ["logits"], ["subpolicy"], "argmax", _ARGMAX_ATTRS))
    d = policy.num_subpolicies
    graph = (b"".join(_msg(1, n) for n in nodes) + _str(2, "hcexport_gate") + b"".join(_msg(5, t) for t in inits)
             + _msg(11, _value_info("obs", _FLOAT, ["N", policy.obs_dim]))
             + _msg(12, _value_info("logits", _FLOAT, ["N", d])) + _msg(12, _value_info("subpolicy", _INT64, ["N"])))
    props = b"".join(_msg(14, _str(1, k) + _str(2, v)) for k, v in _props(policy).items())
    return (_int(1, IR_VERSION) + _str(2, "hcexport") + _str(3, __version__) + _str(6, _doc(policy))
            + _msg(7, graph) + _msg(8, _str(1, "") + _int(2, opset)) + props)


# -- protobuf wire format (https://protobuf.dev/programming-guides/encoding/) ----------------

def _varint(v: int) -> bytes:
    if v < 0:
        v += 1 << 64  # int64 as two's complement, ten bytes
    out = bytearray()
    while True:
        byte, v = v & 0x7F, v >> 7
        out.append(byte | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _int(field: int, v: int) -> bytes:
    return _varint(field << 3) + _varint(v)


def _bytes(field: int, data: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(data)) + data


def _str(field: int, text: str) -> bytes:
    return _bytes(field, text.encode("utf-8"))


_msg = _bytes


def _tensor(name: str, a: np.ndarray) -> bytes:
    """TensorProto as numpy_helper.from_array writes a float32 array: dims, data_type, name, raw_data."""
    a = np.ascontiguousarray(a, dtype="<f4")
    return (b"".join(_int(1, d) for d in a.shape) + _int(2, _FLOAT) + _str(8, name)
            + _bytes(9, a.tobytes()))


def _node(op: str, inputs: list[str], outputs: list[str], name: str, attrs: dict[str, int]) -> bytes:
    """NodeProto as helper.make_node writes it, integer attributes sorted by name."""
    return (b"".join(_str(1, i) for i in inputs) + b"".join(_str(2, o) for o in outputs) + _str(3, name)
            + _str(4, op) + b"".join(_msg(5, _str(1, k) + _int(3, v) + _int(20, _ATTR_INT))
                                     for k, v in sorted(attrs.items())))


def _value_info(name: str, elem: int, shape: list[str | int]) -> bytes:
    """ValueInfoProto of a tensor, as helper.make_tensor_value_info writes it."""
    dims = b"".join(_msg(1, _str(2, d) if isinstance(d, str) else _int(1, d)) for d in shape)
    return _str(1, name) + _msg(2, _msg(1, _int(1, elem) + _msg(2, dims)))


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
    from onnx import TensorProto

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
    from onnx import helper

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
    from onnx import TensorProto, numpy_helper

    if name not in inits:
        raise bad(f"Gemm input {name!r} is not an initializer")
    t = inits[name]
    if t.data_type != TensorProto.FLOAT:
        raise bad(f"initializer {name!r} has data type "
                  f"{TensorProto.DataType.Name(t.data_type)}; expected FLOAT")
    return numpy_helper.to_array(t)


def _check_io(g: onnx.GraphProto, layers: list[DenseLayer], bad) -> None:
    """The declared input and output types must match the layers: [N, n] -> [N, d_G], [N]."""
    from onnx import TensorProto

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
