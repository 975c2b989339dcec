"""`hcexport compile`: a checkpoint (or an artifact) in, a frozen artifact and its C out.

    source --load--> PiecewiseLinearPolicy --> DIR/gate.onnx, coefficients.npy, bias.npy
                                           --> DIR/NAME.h, hc_runtime.h        (--target c)
                                           --> DIR/NAME_selftest.h             (on-device test vectors)
                                           --> DIR/manifest.json               (last: hashes of all)

Everything is written into a staging folder beside DIR and renamed into place in one step, so
an error at any point leaves no DIR that looks complete.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from hcexport import artifact, cgen, checkpoint, ondevice
from hcexport.errors import BadInput
from hcexport.fsutil import atomic_dir
from hcexport.onnx_export import ONNX_OPSET
from hcexport.policy import PiecewiseLinearPolicy, from_checkpoint

TARGETS = ("onnx", "c")
DEFAULT_NAME = "hc_policy"


@dataclass(frozen=True)
class CompileResult:
    out_dir: Path
    policy: PiecewiseLinearPolicy
    manifest: dict
    files: tuple[str, ...]


def _check_options(target: str, name: str) -> None:
    if target not in TARGETS:
        raise BadInput(f"unknown target {target!r}; expected one of {', '.join(TARGETS)}")
    if target == "c":
        cgen.check_name(name)


def load_source(path: str | Path) -> PiecewiseLinearPolicy:
    """A checkpoint file or an artifact folder, read into the frozen policy description."""
    path = Path(path)
    if path.is_dir():
        return artifact.load(path).policy
    return from_checkpoint(checkpoint.load(path))


def render_files(policy: PiecewiseLinearPolicy, target: str = "c", name: str = DEFAULT_NAME,
                 opset: int = ONNX_OPSET) -> dict[str, bytes]:
    """Every file of the artifact, {file name: bytes}, manifest.json included.

    This one function defines what an artifact holds: compile writes its result, and
    hcexport.trusted regenerates it to check an artifact byte for byte.
    """
    _check_options(target, name)
    files = artifact.array_files(policy, opset)
    c_info = None
    if target == "c":
        for file_name, text in cgen.render(policy, name).items():
            files[file_name] = text.encode("ascii")
        files[f"{name}_selftest.h"] = ondevice.render(policy, name).encode("ascii")
        c_info = {"name": name, "header": f"{name}.h", "selftest": f"{name}_selftest.h"}
    files[artifact.MANIFEST] = artifact.manifest_bytes(policy, files, opset, c_info)
    return files


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False) -> CompileResult:
    _check_options(target, name)
    out_dir = Path(out_dir)
    files = render_files(policy, target, name)  # before the staging folder: an error leaves nothing
    with atomic_dir(out_dir, force=force) as stage:
        for file_name in sorted(files, key=lambda f: f == artifact.MANIFEST):  # manifest last
            with open(stage / file_name, "xb") as f:
                f.write(files[file_name])
                f.flush()
                os.fsync(f.fileno())
    manifest = json.loads(files[artifact.MANIFEST])
    return CompileResult(out_dir=out_dir, policy=policy, manifest=manifest, files=tuple(sorted(files)))


def compile_file(source: str | Path, out_dir: str | Path, target: str = "c", name: str = DEFAULT_NAME,
                 force: bool = False) -> CompileResult:
    _check_options(target, name)
    return compile_policy(load_source(source), out_dir, target=target, name=name, force=force)
