"""`hcexport compile`: a checkpoint (or an artifact) in, a frozen artifact and its C out.

    source --load--> PiecewiseLinearPolicy --> DIR/gate.onnx, coefficients.npy, bias.npy
                                           --> DIR/NAME.h, hc_runtime.h        (--target c)
                                           --> DIR/NAME_selftest.h             (on-device test vectors)
                                           --> DIR/manifest.json               (last: hashes of all)

Everything is written into a staging folder beside DIR and renamed into place in one step, so
an error at any point leaves no DIR that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcexport import trusted
from hcexport.errors import BadInput
from hcexport.formats import artifact
from hcexport.formats.fsutil import atomic_dir
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.targets.render import DEFAULT_NAME, check_options, render_files


@dataclass(frozen=True)
class CompileResult:
    out_dir: Path
    policy: PiecewiseLinearPolicy
    manifest: dict
    files: tuple[str, ...]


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
                 force: bool = False, safe_action: list[float] | None = None) -> CompileResult:
    """``safe_action``: the action written on every error, one value per action inside its
    range (default: kept from an artifact source, else the middle of the range)."""
    check_options(target, name)
    if safe_action is not None and not isinstance(safe_action, (list, tuple)):
        raise BadInput(f"safe action {safe_action!r} is not a list of numbers")
    # A tampered artifact is refused as a source too; one of another hcexport version is read from
    # its hash-checked arrays, which is how an old artifact is upgraded.
    policy = trusted.open_source(source, other_versions=True).policy
    if safe_action is not None:
        policy = dataclasses.replace(policy, chosen_safe_action=np.asarray(safe_action, np.float64))
    return compile_policy(policy, out_dir, target=target, name=name, force=force)
