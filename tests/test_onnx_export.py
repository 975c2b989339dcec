"""The gate as ONNX: structure, self-containment, and agreement with a float64 forward in ORT."""

from __future__ import annotations

import dataclasses
import itertools
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto

from hcexport.errors import BadArtifact, BadInput
from hcexport.formats.onnx_gate import ONNX_OPSET, gate_model, read_gate
from hcexport.policy import DenseLayer, PiecewiseLinearPolicy, TaskContract
from hcexport.reference import gate_forward

RANDOM_OPS = {"RandomNormal", "RandomNormalLike", "RandomUniform", "RandomUniformLike",
              "Multinomial", "Bernoulli", "Dropout"}


def numpy_policy(obs_dim: int = 5, act_dim: int = 2, num_subpolicies: int = 8,
                 hidden: tuple[int, ...] = (16,), seed: int = 0) -> PiecewiseLinearPolicy:
    """A random policy built without torch (fast): weights ~ N(0, 1/in), so logits are O(1)."""
    rng = np.random.default_rng(seed)
    sizes = [obs_dim, *hidden, num_subpolicies]
    gate = [DenseLayer(rng.standard_normal((o, i)) / np.sqrt(i), rng.normal(0, 0.3, o))
            for i, o in itertools.pairwise(sizes)]
    task = TaskContract(env="cartpole_swingup", observation_keys=("observations",),
                        feature_names=tuple(f"observations[{i}]" for i in range(obs_dim)),
                        action_names=tuple(f"action[{i}]" for i in range(act_dim)),
                        action_low=-np.ones(act_dim), action_high=np.ones(act_dim))
    return PiecewiseLinearPolicy(
        task=task, gate=gate,
        coefficients=rng.standard_normal((num_subpolicies, act_dim, obs_dim)),
        bias=rng.normal(0, 0.3, act_dim), source_sha256="ab" * 32)


def session(model: onnx.ModelProto) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def forward64(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> np.ndarray:
    x = obs.astype(np.float64)
    for i, layer in enumerate(policy.gate):
        x = x @ layer.weight.astype(np.float64).T + layer.bias.astype(np.float64)
        if i < len(policy.gate) - 1:
            x = np.maximum(x, 0.0)
    return x


def test_structure_checker_and_io():
    p = numpy_policy(obs_dim=5, num_subpolicies=8, hidden=(16, 16))
    m = gate_model(p)
    onnx.checker.check_model(m, full_check=True)
    assert [(o.domain, o.version) for o in m.opset_import] == [("", ONNX_OPSET)]
    (inp,) = m.graph.input
    logits, sub = m.graph.output

    def shape(vi):
        return [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]

    assert (inp.name, inp.type.tensor_type.elem_type, shape(inp)) == ("obs", TensorProto.FLOAT, ["N", 5])
    assert (logits.name, logits.type.tensor_type.elem_type, shape(logits)) == \
        ("logits", TensorProto.FLOAT, ["N", 8])
    assert (sub.name, sub.type.tensor_type.elem_type, shape(sub)) == ("subpolicy", TensorProto.INT64, ["N"])
    assert [n.op_type for n in m.graph.node] == ["Gemm", "Relu", "Gemm", "Relu", "Gemm", "ArgMax"]
    argmax = m.graph.node[-1]
    assert {a.name: onnx.helper.get_attribute_value(a) for a in argmax.attribute} == \
        {"axis": 1, "keepdims": 0, "select_last_index": 0}
    for n in m.graph.node:
        if n.op_type == "Gemm":
            assert {a.name: a.i for a in n.attribute} == {"transB": 1}
    assert not RANDOM_OPS & {n.op_type for n in m.graph.node}
    props = {q.key: q.value for q in m.metadata_props}
    assert props["source_sha256"] == "ab" * 32 and props["env"] == "cartpole_swingup"
    assert "hcexport_version" in props and "ab" * 32 in m.doc_string


def test_self_contained_file_runs_alone(tmp_path):
    p = numpy_policy()
    m = gate_model(p)
    for t in m.graph.initializer:
        assert t.data_location == TensorProto.DEFAULT and not t.external_data and t.raw_data
        assert t.data_type == TensorProto.FLOAT
    path = tmp_path / "a" / "gate.onnx"
    path.parent.mkdir()
    path.write_bytes(m.SerializeToString())
    alone = tmp_path / "b"
    alone.mkdir()
    shutil.copy(path, alone / "gate.onnx")  # nothing beside it
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(str(alone / "gate.onnx"), so, providers=["CPUExecutionProvider"])
    logits, _ = s.run(None, {"obs": np.zeros((3, p.obs_dim), np.float32)})
    assert logits.shape == (3, p.num_subpolicies)


def test_read_gate_round_trips_bits():
    p = numpy_policy(hidden=(7, 3))
    w = np.array(p.gate[0].weight)
    w[0, :3] = [np.float32(1e-45), -0.0, np.finfo(np.float32).max]
    gate = (DenseLayer(w, p.gate[0].bias),) + p.gate[1:]
    p = dataclasses.replace(p, gate=gate)
    back = read_gate(onnx.load_model_from_string(gate_model(p).SerializeToString()))
    assert len(back) == 3
    for a, b in zip(p.gate, back):
        assert np.array_equal(a.weight.view(np.uint32), b.weight.view(np.uint32))
        assert np.array_equal(a.bias.view(np.uint32), b.bias.view(np.uint32))


@pytest.mark.parametrize("d_g,n,hidden", [
    (1, 5, (16,)), (2, 17, (32, 32)), (8, 24, (64, 64)), (64, 5, (64, 32, 16)), (8, 17, (128,)),
])
def test_ort_agrees_with_float64_forward(d_g, n, hidden):
    p = numpy_policy(obs_dim=n, num_subpolicies=d_g, hidden=hidden, seed=d_g * 100 + n)
    obs = (np.random.default_rng(n).standard_normal((10_000, n)) * 2.0).astype(np.float32)
    logits, sub = session(gate_model(p)).run(None, {"obs": obs})
    assert logits.dtype == np.float32 and sub.dtype == np.int64 and sub.shape == (10_000,)
    gf = gate_forward(p, obs)
    np.testing.assert_array_equal(forward64(p, obs), gf.logits)
    outside = np.argwhere(np.abs(logits - gf.logits) > gf.error_bound)
    assert outside.size == 0, f"logit {outside[0].tolist()} outside the certified bound"
    assert gf.admissible(sub).all()  # every choice explained by rounding
    np.testing.assert_array_equal(sub, np.argmax(logits, axis=1))  # ORT's own logits, first max


def test_exact_tie_goes_to_lower_index():
    p = numpy_policy(num_subpolicies=6, hidden=(8,), seed=3)
    last = p.gate[-1]
    w, b = np.array(last.weight), np.array(last.bias)
    w[4], b[4] = w[1], b[1]  # sub-policies 1 and 4 always get identical logits
    b[1] = b[4] = 100.0      # ... and the largest ones
    p = dataclasses.replace(p, gate=(p.gate[0], DenseLayer(w, b)))
    obs = np.random.default_rng(0).standard_normal((1000, p.obs_dim)).astype(np.float32)
    logits, sub = session(gate_model(p)).run(None, {"obs": obs})
    assert np.array_equal(logits[:, 1].view(np.uint32), logits[:, 4].view(np.uint32))
    assert (sub == 1).all()
    # All logits equal (zero last layer): index 0.
    z = DenseLayer(np.zeros_like(w), np.zeros_like(b))
    _, sub = session(gate_model(dataclasses.replace(p, gate=(p.gate[0], z)))).run(None, {"obs": obs})
    assert (sub == 0).all()


def test_opset_range():
    with pytest.raises(BadInput, match="opset 11"):
        gate_model(numpy_policy(), opset=11)
    # the oldest opset hcexport writes computes what the default one does, bit for bit
    p = numpy_policy(hidden=(8,))
    obs = np.random.default_rng(5).standard_normal((500, p.obs_dim)).astype(np.float32)
    old, new = session(gate_model(p, opset=13)).run(None, {"obs": obs}), session(gate_model(p)).run(None, {"obs": obs})
    assert np.array_equal(old[0].view(np.uint32), new[0].view(np.uint32)) and np.array_equal(old[1], new[1])


def _mutated(fn) -> onnx.ModelProto:
    m = gate_model(numpy_policy(hidden=(8,)))
    fn(m)
    return m


@pytest.mark.parametrize("mutate,match", [
    (lambda m: m.graph.node[-1].attribute[2].__setattr__("i", 1), "ArgMax attributes"),
    (lambda m: m.graph.node[0].attribute[0].__setattr__("i", 0), "transB=1"),
    (lambda m: m.graph.node[1].__setattr__("op_type", "Sigmoid"), "expected Gemm"),
    (lambda m: m.graph.node.insert(0, onnx.helper.make_node("RandomNormal", [], ["r"], shape=[1])),
     "expected Gemm"),
    (lambda m: m.graph.initializer[0].CopyFrom(onnx.numpy_helper.from_array(
        np.zeros((8, 5), np.float64), "gate.0.weight")), "expected FLOAT"),
    (lambda m: m.graph.initializer.append(onnx.numpy_helper.from_array(
        np.zeros(1, np.float32), "spare")), "unused initializers"),
])
def test_read_gate_refuses_other_graphs(mutate, match):
    with pytest.raises(BadArtifact, match=f"gate.onnx: .*{match}"):
        read_gate(_mutated(mutate))


def test_read_gate_refuses_external_data(tmp_path):
    m = gate_model(numpy_policy())
    onnx.save_model(m, tmp_path / "gate.onnx", save_as_external_data=True,
                    all_tensors_to_one_file=True, location="gate.onnx.data", size_threshold=0)
    ext = onnx.load_model(tmp_path / "gate.onnx", load_external_data=False)
    with pytest.raises(BadArtifact, match="gate.onnx: tensor 'gate.0.weight' uses external data"):
        read_gate(ext)


# -- model_bytes: the default opset's protobuf written field by field, without onnx ---------------

SHAPES = [dict(obs_dim=1, act_dim=1, num_subpolicies=1, hidden=()), dict(obs_dim=5, num_subpolicies=8, hidden=(64, 64)),
          dict(obs_dim=24, act_dim=6, num_subpolicies=16, hidden=(256, 256)), dict(obs_dim=300, num_subpolicies=2,
                                                                                    hidden=(3, 200, 17, 1))]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"n{s['obs_dim']}-h{'x'.join(map(str, s['hidden']))}")
def test_model_bytes_are_onnx_helpers_bytes(shape):
    """Byte for byte what onnx.helper builds and SerializeToString writes (which passes the full
    checker in gate_model), for gates of every depth and width, lengths past one varint byte,
    and special float values: -0, subnormals, the largest float (raw_data is copied, never converted)."""
    from hcexport.formats.onnx_gate import IR_VERSION, model_bytes

    p = numpy_policy(**shape)
    w = p.gate[0].weight.copy()
    w.flat[: min(4, w.size)] = [-0.0, 1e-45, 3.4028235e38, -1.1754942e-38][: min(4, w.size)]
    p = dataclasses.replace(p, gate=(DenseLayer(w, p.gate[0].bias), *p.gate[1:]))
    assert model_bytes(p) == gate_model(p).SerializeToString()
    assert IR_VERSION == onnx.helper.find_min_ir_version_for([onnx.helper.make_opsetid("", ONNX_OPSET)])


@pytest.mark.parametrize("env,sha", [("cartpole_swingup", "00" * 32), ("ünïcode ✓ " * 40, "f" * 64),
                                     ("a\nb\x00c", "")])
def test_model_bytes_with_any_text(env, sha):
    from hcexport.formats.onnx_gate import model_bytes

    p = numpy_policy()
    p = dataclasses.replace(p, task=dataclasses.replace(p.task, env=env), source_sha256=sha)
    assert model_bytes(p) == gate_model(p).SerializeToString()


def test_model_bytes_at_other_opsets_go_through_onnx():
    from hcexport.formats.onnx_gate import model_bytes

    p = numpy_policy()
    for opset in (12, 16, 18):
        assert model_bytes(p, opset) == gate_model(p, opset).SerializeToString()
    with pytest.raises(BadInput, match="not supported"):
        model_bytes(p, 99)


def test_a_planted_encoder_fault_is_seen(monkeypatch):
    """The comparison above can fail: attributes in another order, or one varint wrong."""
    from hcexport.formats import onnx_gate

    p = numpy_policy()
    good = onnx_gate.model_bytes(p)
    monkeypatch.setattr(onnx_gate, "_ARGMAX_ATTRS", {"select_last_index": 0, "keepdims": 0, "axis": 1})
    assert onnx_gate.model_bytes(p) == good  # make_node sorts by name; so does the encoder
    monkeypatch.setattr(onnx_gate, "IR_VERSION", 7)
    assert onnx_gate.model_bytes(p) != gate_model(p).SerializeToString()
