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

from hcexport import trusted
from hcexport.formats import artifact, checkpoint
from hcexport.formats.fsutil import atomic_dir
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.targets.render import DEFAULT_NAME, TARGETS, check_options, render_files

__all__ = ["DEFAULT_NAME", "TARGETS", "CompileResult", "compile_file", "compile_policy", "load_source", "render_files"]



@dataclass(frozen=True)
class CompileResult:
    out_dir: Path
    policy: PiecewiseLinearPolicy
    manifest: dict
    files: tuple[str, ...]


def load_source(path: str | Path) -> PiecewiseLinearPolicy:
    """A checkpoint file or an artifact folder, read into the frozen policy description.

    An artifact written by this hcexport must regenerate byte for byte (hcexport.trusted), so a
    tampered one is refused as a source too; one written by another version is read from its
    hash-checked arrays, which is how an old artifact is upgraded.
    """
    path = Path(path)
    if path.is_dir():
        return trusted.open_artifact(path, other_versions=True).policy
    return checkpoint.to_policy(checkpoint.load(path))


def compile_policy(policy: PiecewiseLinearPolicy, out_dir: str | Path, target: str = "c",
                   name: str = DEFAULT_NAME, force: bool = False) -> CompileResult:
    check_options(target, name)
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
    check_options(target, name)
    return compile_policy(load_source(source), out_dir, target=target, name=name, force=force)
