"""`hcexport compile`: a checkpoint (or an artifact) in, a frozen artifact and its C out.

    source --load--> PiecewiseLinearPolicy --> DIR/gate.onnx, coefficients.npy, bias.npy
                                           --> DIR/NAME.h, hc_runtime.h        (--target c)
                                           --> DIR/NAME_selftest.h             (on-device test vectors)
                                           --> DIR/manifest.json               (last: hashes of all)

The recipe is hcexport.pipeline.compile (``compile_file``: written atomically, the contract and
ranges, ``--precision int8`` through hcexport.pipeline.int8); this module is what the command
prints about it (``contract_lines``), and offers the recipe's names where the command's users
(tests, benchmarks, the CLI) have always found them.
"""

from __future__ import annotations

from hcexport.pipeline.compile import PRECISIONS, CompileResult, check_precision, compile_file, compile_policy
from hcexport.pipeline.int8 import CALIBRATION_SEEDS, RETURN_SEEDS, calibrate_policy
from hcexport.policy import PiecewiseLinearPolicy

__all__ = ["CALIBRATION_SEEDS", "PRECISIONS", "RETURN_SEEDS", "CompileResult", "calibrate_policy", "check_precision",
           "compile_file", "compile_policy", "contract_lines"]


def contract_lines(policy: PiecewiseLinearPolicy) -> list[str]:
    """The sensor contract and training ranges as `hcexport compile` prints them."""
    s, r = policy.sensors, policy.ranges
    lines = []
    if s is not None:
        lines.append(f"control period {s.control_period_s:g} s ({s.physics_steps_per_control} physics step(s) of "
                     f"{s.physics_timestep_s:g} s); {s.derived_from}")
    if r is not None:
        lines.append(f"training ranges: {r.count} observations, source {r.source}"
                     + ("" if policy.range_guard is False else "; range guard on (safe action outside them)"))
    width = max(len(n) for n in policy.feature_names) if policy.feature_names else 0
    width = min(width, 32)
    for i, name in enumerate(policy.feature_names):
        unit = s.features[i].unit if s is not None else "unknown"
        source = s.features[i].source if s is not None else "unknown"
        span = f"[{float(r.min[i]):.4g}, {float(r.max[i]):.4g}]" if r is not None else "range not recorded"
        lines.append(f"  obs[{i}] {_shown(name):<{width}}  {unit:<6} {span:<22} {source}")
    for i, name in enumerate(policy.action_names):
        drives = s.actions[i].drives if s is not None else "unknown"
        lines.append(f"  action[{i}] {_shown(name)}: [{float(policy.action_low[i]):g}, "
                     f"{float(policy.action_high[i]):g}]; {drives}")
    return lines


def _shown(name: str) -> str:
    """A name as a terminal line may show it: printable, at most 32 characters."""
    return (name if name.isprintable() else ascii(name)[1:-1])[:32]
