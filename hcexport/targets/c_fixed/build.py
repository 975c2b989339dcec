"""Build the fixed-point NAME.h into a shared library and call it in batches through ctypes:
the ``c-int8`` backend.

    DIR/NAME.h + hc_runtime_q.h + templates/batch_shim_q.c.j2 --cc -O2 -shared--> libNAME-q-<hash>.so

Built with targets.c.build's flags (``-std=c99 -O2 -fPIC -shared -ffp-contract=off``) and never
with -ffast-math: the integer step has no float to reorder, but a shared object linked with
crtfastmath would switch denormals off for the whole Python process. Builds with -ffast-math
belong in separate executables. The library's name carries a hash of its sources, compiler and
flags, so a changed header is a new path for dlopen.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from hcexport.errors import BadInput
from hcexport.policy import as_batch
from hcexport.targets.c import build as c_build
from hcexport.targets.c.build import F32, I32
from hcexport.targets.c.generate import render_template
from hcexport.targets.c.names import CNames
from hcexport.targets.c_fixed.generate import RUNTIME_HEADER

SHIM_TEMPLATE = "batch_shim_q.c.j2"


def build_shared_library(c_dir: Path, name: str, build_dir: Path, compiler: str | None = None) -> Path:
    """The c-int8 library: the fixed-point NAME.h with templates/batch_shim_q.c.j2, built by the
    float target's builder (no -ffast-math: a library loaded into Python must not change its
    floating-point mode)."""
    names = CNames(name)
    header = Path(c_dir) / names.header
    if not header.is_file() or not (Path(c_dir) / RUNTIME_HEADER).is_file():
        raise BadInput(f"no fixed-point header {header} beside {RUNTIME_HEADER}; compile with --precision int8")
    shim = render_template(SHIM_TEMPLATE, name=names.prefix, NAME=names.macro)
    return c_build.build_shared_library(c_dir, name, build_dir, compiler=compiler, shim=shim,
                                        runtime_headers=(RUNTIME_HEADER,))


class QuantCPolicy:
    """The fixed-point C, batched. ``act`` is NAME_act; ``logits_q`` NAME_logits_q (int32) and
    ``logits`` those times the one logit scale; ``act_subpolicy`` NAME_act_subpolicy_q with the
    edges (k codes as NAME.h: -1 non-finite input, -4 bad sub-policy, with the safe action)."""

    name = "c-int8"

    def __init__(self, so_path: Path, c_name: str, obs_dim: int, act_dim: int, num_subpolicies: int,
                 logit_scale: float) -> None:
        self.so_path, self.c_name, self.logit_scale = Path(so_path), c_name, float(logit_scale)
        self.obs_dim, self.act_dim, self.num_subpolicies = int(obs_dim), int(act_dim), int(num_subpolicies)
        n = ctypes.c_long
        self._lib = c_build.load_library(self.so_path, (self.obs_dim, self.act_dim, self.num_subpolicies), {
            "hcx_act_batch": [F32, n, F32, I32], "hcx_logits_q_batch": [F32, n, I32, I32],
            "hcx_act_subpolicy_batch": [I32, F32, n, F32, I32]})

    @classmethod
    def build(cls, c_dir: Path, name: str, obs_dim: int, act_dim: int, num_subpolicies: int, logit_scale: float,
              build_dir: Path, compiler: str | None = None) -> QuantCPolicy:
        so = build_shared_library(c_dir, name, build_dir, compiler=compiler)
        return cls(so, name, obs_dim, act_dim, num_subpolicies, logit_scale)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.obs_dim)
        actions = np.empty((len(x), self.act_dim), np.float32)
        ks = np.empty(len(x), np.int32)
        self._lib.hcx_act_batch(x, len(x), actions, ks)
        return actions, ks.astype(np.int64)

    def logits_q(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.obs_dim)
        logits = np.empty((len(x), self.num_subpolicies), np.int32)
        ks = np.empty(len(x), np.int32)
        self._lib.hcx_logits_q_batch(x, len(x), logits, ks)
        return logits, ks.astype(np.int64)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return self.logits_q(obs)[0].astype(np.float64) * self.logit_scale

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return c_build.act_subpolicy_batch(self._lib, k, as_batch(obs, self.obs_dim), self.act_dim,
                                           self.num_subpolicies)
