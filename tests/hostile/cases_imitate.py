"""`hcexport imitate`'s teachers and flags (issue 30): a pickle payload in an SB3 zip's policy.pth,
ONNX actors of the wrong shape, type or with external data, a teacher that answers NaN, and bad
flags. Each is one line, exit 2, before any episode is run or any output written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import payloads
from cases import ENV, Case, Env

SAC_DATA = {"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": "gAWVAAAA",
                             "__module__": "stable_baselines3.sac.policies"},
            "policy_kwargs": {}, "use_sde": False}


def imitate_argv(e: Env, teacher: Path, *more: str) -> list[str]:
    return ["imitate", str(teacher), "--env", ENV, "--subpolicies", "2", "--iterations", "1", "--episodes", "1",
            "--epochs", "1", "--eval-episodes", "1", "--max-steps", "5", "--quiet", "-o", str(e.out),
            "--json", str(e.report), *more]


def onnx_teacher(path: Path, n_in: int = 5, n_out: int = 1, elem: int | None = None, weight: float = 0.1,
                 external: bool = False, batch: object = "N") -> Path:
    """y = x @ W (W [n_in, n_out] of ``weight``), self-contained unless ``external``."""
    from onnx import TensorProto, helper, numpy_helper

    elem = TensorProto.FLOAT if elem is None else elem
    w = numpy_helper.from_array(np.full((n_in, n_out), weight, np.float32), "W")
    if external:
        w.data_location = TensorProto.EXTERNAL
        w.ClearField("raw_data")
        entry = w.external_data.add()
        entry.key, entry.value = "location", "../../../../etc/passwd"
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "W"], ["y"])], "actor",
                              [helper.make_tensor_value_info("x", elem, [batch, n_in])],
                              [helper.make_tensor_value_info("y", elem, [batch, n_out])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    path.write_bytes(model.SerializeToString())
    return path


def _onnx(**kw):
    def build(e: Env) -> list[str]:
        return imitate_argv(e, onnx_teacher(e.tmp / "teacher.onnx", **kw))
    return build


def _sb3_payload(e: Env) -> list[str]:
    """An SB3 zip whose policy.pth is a torch zip holding a pickle that would run a command."""
    pth = payloads.with_pickle(e.good_ckpt, e.tmp / "policy.pth", payloads.reduce_protocol2(e.canary))
    z = payloads.write_zip(e.tmp / "teacher.zip", [("data", json.dumps(SAC_DATA).encode()),
                                                   ("policy.pth", pth.read_bytes()),
                                                   ("_stable_baselines3_version", b"2.9.2")])
    pth.unlink()
    return imitate_argv(e, z)


def _sb3_data(data: object):
    def build(e: Env) -> list[str]:
        z = payloads.write_zip(e.tmp / "teacher.zip", [("data", json.dumps(data).encode()), ("policy.pth", b"PK")])
        return imitate_argv(e, z)
    return build


def _flag(*more: str):
    def build(e: Env) -> list[str]:
        return imitate_argv(e, onnx_teacher(e.tmp / "teacher.onnx"), *more)
    return build


def _finetune_side(e: Env) -> list[str]:
    argv = imitate_argv(e, onnx_teacher(e.tmp / "teacher.onnx"), "--finetune-steps", "5")
    i = argv.index("-o")
    argv[i + 1] = str(e.tmp / "student.train.jsonl")
    return argv


def _missing(e: Env) -> list[str]:
    return imitate_argv(e, e.tmp / "nope.zip")


def _garbage(e: Env) -> list[str]:
    (e.tmp / "teacher.onnx").write_bytes(b"\x00\xff not a model" * 10)
    return imitate_argv(e, e.tmp / "teacher.onnx")


def cases() -> list[Case]:
    return [
        Case("imitate-sb3_policy_pth_pickle_payload", _sb3_payload, 2,
             r"teacher .*Stable-Baselines3 zip\): policy\.pth: .*"),
        Case("imitate-sb3_unknown_policy_class", _sb3_data({"policy_class": {"__module__": "evil.policies"}}), 2,
             r"its policy class is from module 'evil\.policies'"),
        Case("imitate-sb3_data_not_json", _sb3_data("x"), 2, r"its 'data' entry is not a JSON object"),
        Case("imitate-sb3_unknown_policy_kwarg",
             _sb3_data({**SAC_DATA, "policy_kwargs": {"net_arch": [8], "features_extractor_class": "Custom"}}), 2,
             r"features extractor 'Custom'; only the default FlattenExtractor"),
        Case("imitate-onnx_wrong_input_size", _onnx(n_in=4), 2,
             r"its input 'x' has shape \['\?', 4\], expected \[batch, 5\] \(the task's observation size 5\)"),
        Case("imitate-onnx_wrong_output_size", _onnx(n_out=3), 2,
             r"its output 'y' has shape \['\?', 3\], expected \[batch, 1\]"),
        Case("imitate-onnx_float64", _onnx(elem=11), 2, r"its input 'x' is of ONNX type 11, expected float32"),
        Case("imitate-onnx_batch_of_7", _onnx(batch=7), 2, r"has shape \[7, 5\], expected \[batch, 5\]"),
        Case("imitate-onnx_external_data", _onnx(external=True), 2, r"tensor 'W' lives in external data; refused"),
        Case("imitate-onnx_nan_action", _onnx(weight=float("nan")), 2, r"gave a non-finite action \[nan\] at observation"),
        Case("imitate-onnx_garbage", _garbage, 2, r"is not an ONNX model"),
        Case("imitate-teacher_missing", _missing, 2, r"teacher '.*nope\.zip': no such file"),
        Case("flag-imitate-subpolicies-0", _flag("--subpolicies", "0"), 2, r"--subpolicies is 0, expected an integer 1"),
        Case("flag-imitate-epochs-negative", _flag("--epochs", "-1"), 2, r"--epochs is -1, expected an integer 0"),
        Case("flag-imitate-unknown-env", _flag("--env", "cartpole_swingupp"), 2, r"unknown task 'cartpole_swingupp'"),
        Case("flag-imitate-gate-hidden-0", _flag("--gate-hidden", "0"), 2, r"--gate-hidden is \[0\]"),
        Case("flag-imitate-finetune-steps-negative", _flag("--finetune-steps", "-1"), 2,
             r"--finetune-steps is -1, expected an integer 0 \.\. 100000000"),
        Case("flag-imitate-finetune-steps-huge", _flag("--finetune-steps", "1000000000"), 2,
             r"--finetune-steps is 1000000000, expected an integer 0"),
        Case("flag-imitate-finetune-steps-text", _flag("--finetune-steps", "many"), 2, r"invalid int value"),
        Case("flag-imitate-finetune-seed-beyond-train", _flag("--finetune-steps", "5", "--seed", "4294967296"), 2,
             r"--seed is 4294967296, expected an integer 0 \.\. 4294967295"),
        Case("flag-imitate-finetune-output-is-a-side-file", _finetune_side, 2,
             r"ends in '\.train\.jsonl', the name of a file fine-tuning writes"),
    ]
