"""``hcexport tasks``: every task hcexport trains, verifies and explains, with its sizes.

    rows()  -> [{"name", "suite", "obs_dim", "act_dim", "control_period_s", "feature_names",
                 "observation_keys"}]
    lines(rows) -> the table, one line per task

``feature_names`` says how the names were made: "hand-written" (hcexport.sim.envs writes them for
cartpole's swing-up and balance tasks, walker and cheetah) or "derived" (from the observation keys,
``position[0]``; for a Gymnasium task from the MuJoCo joint each element reads).
"""

from __future__ import annotations

from typing import Any

from hcexport.sim import envs, gymtasks


def rows() -> list[dict[str, Any]]:
    """One row per task: dm_control's, then Gymnasium's where gymnasium is installed. (MuJoCo 4's
    warnings about the tasks' own model files, a deprecated compiler attribute, are kept off stderr.)"""
    from absl import logging as absl_logging

    verbosity = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        specs = envs.catalog()
    finally:
        absl_logging.set_verbosity(verbosity)
    return [{"name": s.env, "suite": s.suite, "obs_dim": s.obs_dim, "act_dim": s.act_dim,
             "control_period_s": s.control_period_s, "feature_names": s.names_from,
             "observation_keys": list(s.observation_keys)} for s in specs]


def lines(table: list[dict[str, Any]]) -> list[str]:
    width = max(len(r["name"]) for r in table)
    out = [f"{'task':<{width}}  {'suite':<10} {'obs':>4} {'act':>4} {'period_s':>9}  feature names"]
    for r in table:
        out.append(f"{r['name']:<{width}}  {r['suite']:<10} {r['obs_dim']:>4} {r['act_dim']:>4} "
                   f"{r['control_period_s']:>9.4g}  {r['feature_names']}")
    if not gymtasks.available():
        out.append(f"(the Gymnasium tasks {', '.join(gymtasks.TASKS)} need gymnasium: pip install 'hcexport[gym]')")
    return out
