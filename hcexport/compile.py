"""`hcexport compile`: a checkpoint (or an artifact) in, a frozen artifact and its C out.

    source --load--> PiecewiseLinearPolicy --> DIR/gate.onnx, coefficients.npy, bias.npy
                                           --> DIR/NAME.h, hc_runtime.h        (--target c)
                                           --> DIR/NAME_selftest.h             (on-device test vectors)
                                           --> DIR/manifest.json               (last: hashes of all)

Everything is written into a staging folder beside DIR and renamed into place in one step, so
an error at any point leaves no DIR that looks complete.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hcexport import artifact, cgen, checkpoint, ondevice
from hcexport.errors import BadInput
from hcexport.fsutil import atomic_dir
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


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False) -> CompileResult:
    _check_options(target, name)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, force=force) as stage:
        artifact.write_arrays(policy, stage)
        c_info = None
        if target == "c":
            cgen.write_c(policy, stage, name)
            ondevice.write_selftest(policy, stage, name)
            c_info = {"name": name, "header": f"{name}.h", "selftest": f"{name}_selftest.h"}
        manifest = artifact.write_manifest(policy, stage, c=c_info)
        files = tuple(sorted(p.name for p in stage.iterdir()))
    return CompileResult(out_dir=out_dir, policy=policy, manifest=manifest, files=files)


def compile_file(source: str | Path, out_dir: str | Path, target: str = "c", name: str = DEFAULT_NAME,
                 force: bool = False) -> CompileResult:
    _check_options(target, name)
    return compile_policy(load_source(source), out_dir, target=target, name=name, force=force)
