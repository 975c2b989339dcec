"""The sensor contracts of the bundled controllers' tasks, recorded, so that compile needs no
simulator.

hcexport.sim.contract derives a task's contract by loading its MuJoCo model through dm_control
and experimenting on it, and importing dm_control takes longer than the rest of compile.
hcexport/sim/recorded_table.py holds what that derivation gave for the tasks of the bundled
controllers (scripts/record_contracts.py writes it), with the dm_control and MuJoCo versions it
was derived with. ``for_policy`` answers from it when those are the installed versions (read with
the names of their dist-info folders, which imports neither) and the task is one it holds; otherwise it derives
the contract (sim.contract.for_policy). tests/test_recorded_contracts.py derives every recorded
contract again and requires it equal; verify always derives the contract again and fails an
artifact whose contract differs, so a table gone stale can cost a slower compile, never a wrong
artifact that passes.
"""

from __future__ import annotations

import os
import re
import sys
from typing import Any

from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sensors import SensorContract
from hcexport.sim.recorded_table import TABLE as _TABLE

TABLE: dict[str, Any] = _TABLE


def installed(package: str) -> str | None:
    """The installed version of ``package``: from the name of its NAME-VERSION.dist-info folder
    in the first folder of sys.path that has one (what importlib.metadata finds there, without
    importing it and the email package it needs: a tenth of compile's start-up), else from
    importlib.metadata; None when it is not installed."""
    pattern = re.compile(rf"{re.escape(package)}-([^-]+)\.dist-info", re.IGNORECASE)
    for folder in sys.path:
        try:
            names = os.listdir(folder or ".")
        except OSError:
            continue
        for name in names:
            found = pattern.fullmatch(name)
            if found:
                return found.group(1)
    import importlib.metadata

    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def applies() -> bool:
    """Whether the table was derived with the installed dm_control and MuJoCo."""
    return installed("dm_control") == TABLE["dm_control"] and installed("mujoco") == TABLE["mujoco"]


def for_policy(policy: PiecewiseLinearPolicy) -> SensorContract | None:
    """What sim.contract.for_policy(policy) gives: the contract of the policy's task, or None
    when its observations are not the task's; from the table where it applies."""
    entry = TABLE["tasks"].get(policy.env)
    if entry is None or not applies():
        from hcexport.sim import contract

        return contract.for_policy(policy)
    if ((policy.obs_dim, policy.act_dim) != (entry["obs_dim"], entry["act_dim"])
            or list(policy.observation_keys) != entry["observation_keys"]):
        return None  # as envs.check_contract refuses it in contract.for_policy
    return SensorContract.read(entry["contract"], f"the recorded contract of {policy.env}", policy.obs_dim,
                               policy.act_dim)
