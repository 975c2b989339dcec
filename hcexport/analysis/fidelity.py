"""A tree gate against the neural gate it was distilled from: the neural gate's labels (``labels``:
its float64 reference's first argmax and top-2 margin) and the tree's fidelity to them on visited
states (``fidelity_record``), which distill fits to, and verify and explain report for a tree."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcexport.policy import PiecewiseLinearPolicy
from hcexport.reference import gate_forward


def labels(neural: PiecewiseLinearPolicy, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k* [N]: the neural gate's choice, the float64 reference's first argmax; top-2 logit margin [N])."""
    gf = gate_forward(neural, obs)
    return gf.reference_k, gf.margin()


def fidelity_record(policy: PiecewiseLinearPolicy, obs: np.ndarray) -> dict[str, Any]:
    """How often a tree-gated ``policy`` picks the neural gate's k* (the float64 reference of the
    gate it was distilled from, kept in the checkpoint and the artifact) on float32 ``obs``, overall
    and per leaf: {"states", "fidelity", "leaves": [{"leaf", "k", "steps", "share", "fidelity"}]}."""
    tree = policy.tree
    assert tree is not None
    x = np.asarray(obs, np.float32).reshape(-1, policy.obs_dim)
    finite = np.isfinite(x).all(axis=1)
    x = x[finite]
    leaf = tree.leaf_of(x)
    agree = tree.leaf[leaf] == labels(policy.neural(), x)[0] if len(x) else np.zeros(0, bool)
    rows = []
    for j in np.nonzero(tree.is_leaf)[0]:
        here = leaf == j
        n = int(here.sum())
        rows.append({"leaf": int(j), "k": int(tree.leaf[j]), "steps": n, "share": n / len(x) if len(x) else 0.0,
                     "fidelity": float(agree[here].mean()) if n else None})
    return {"states": int(len(x)), "fidelity": float(agree.mean()) if len(x) else None, "leaves": rows,
            "neural_gate": "the gate MLP the tree was distilled from (its float64 reference, first argmax)"}
