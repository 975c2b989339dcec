"""What an artifact holds, generated in memory from the frozen policy description.

    PiecewiseLinearPolicy --render_files--> {gate.onnx, coefficients.npy, bias.npy,
                                             NAME.h, hc_runtime.h, NAME_selftest.h   (--target c)
                                             manifest.json}                          (last: hashes of all)
    + QuantizedPolicy (--precision int8)  --> {gate.onnx, coefficients.npy, bias.npy, quant.json,
                                             NAME.h (the fixed-point header), hc_runtime_q.h,
                                             NAME_selftest.h (its integer bits),
                                             manifest.json}

With --precision int8, NAME.h IS the integer controller (templates/policy_q.h.j2 beside
c_runtime/hc_runtime_q.h), and NAME_selftest.h its self-test (targets/c_fixed/selftest.py): one
header, the one that ships, with the float header's API. The float header is left out, so an
int8 artifact cannot be mistaken for, or built as, the float one. gate.onnx, coefficients.npy
and bias.npy stay: they are the float policy the integers were calibrated from, which verify
compares with the checkpoint bit for bit and calibrates again.

This one function defines the artifact: ``hcexport compile`` writes its result, and
hcexport.trusted regenerates it to check an artifact byte for byte.
"""

from __future__ import annotations

from hcexport.errors import BadInput
from hcexport.formats import artifact
from hcexport.formats.onnx_gate import ONNX_OPSET
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.targets.c import generate as cgen
from hcexport.targets.c import selftest_header as ondevice
from hcexport.targets.c.names import CNames
from hcexport.targets.c_fixed import generate as qgen
from hcexport.targets.c_fixed import selftest as qselftest

TARGETS = ("onnx", "c")
DEFAULT_NAME = "hc_policy"


def check_options(target: str, name: str, tanh: str = "builtin") -> None:
    if target not in TARGETS:
        raise BadInput(f"unknown target {target!r}; expected one of {', '.join(TARGETS)}")
    if target == "c":
        CNames(name)
        cgen.check_tanh(tanh)


def render_files(policy: PiecewiseLinearPolicy, target: str = "c", name: str = DEFAULT_NAME,
                 opset: int = ONNX_OPSET, tanh: str = "builtin",
                 quant: QuantizedPolicy | None = None) -> dict[str, bytes]:
    """Every file of the artifact, {file name: bytes}, manifest.json included. ``tanh``: the C's
    tanh (targets.c.generate.TANH), recorded in the manifest's "c" object. ``quant``: the integer
    controller calibrated from ``policy`` (--precision int8; target c only)."""
    check_options(target, name, tanh)
    files = artifact.array_files(policy, opset)
    c_info: dict[str, object] | None = None
    if quant is not None and policy.tree is not None:
        raise BadInput("--precision int8 quantises the neural gate's arithmetic; a tree gate only compares float32 "
                       "values and has none to quantise: compile it as float32")
    if quant is not None:
        if target != "c":
            raise BadInput("--precision int8 is a C target: use --target c")
        names = CNames(name)
        files[artifact.QUANT] = artifact.quant_bytes(quant)
        for file_name, text in qgen.render(quant, name, policy).items():
            files[file_name] = text.encode("ascii")
        files[names.selftest_header] = qselftest.render(quant, policy, name).encode("ascii")
        c_info = {**names.manifest_entry(), "runtime": qgen.RUNTIME_HEADER}
    elif target == "c":
        names = CNames(name)
        for file_name, text in cgen.render(policy, name, tanh).items():
            files[file_name] = text.encode("ascii")
        files[names.selftest_header] = ondevice.render(policy, name).encode("ascii")
        c_info = {**names.manifest_entry(), "tanh": tanh}
    files[artifact.MANIFEST] = artifact.manifest_bytes(policy, files, opset, c_info, quant)
    return files
