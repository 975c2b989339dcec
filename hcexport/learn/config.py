"""The training configuration: one dataclass whose fields and docstrings are also the flags of
``hcexport train`` (hcexport.cli builds them from here). No torch here, so ``hcexport --help``
stays light.
"""

from __future__ import annotations

import ast
import inspect
from dataclasses import dataclass, field, fields


@dataclass
class TrainConfig:
    env: str = "cartpole_swingup"
    """The task: dm_control's domain_task, or gym:ID for a Gymnasium MuJoCo task (hcexport tasks lists them)."""
    subpolicies: int = 8
    """d_G, the number of linear sub-policies."""
    steps: int = 100_000
    """Environment steps (one gradient update per step after the seed steps)."""
    seed: int = 0
    """Seeds torch, numpy and the training task."""
    gate_hidden: list[int] = field(default_factory=lambda: [64, 64])
    """Gumbel MLP widths. [64, 64] is ~20 KiB of float32: it fits a microcontroller."""
    logstd_hidden: list[int] = field(default_factory=lambda: [256, 256])
    """Widths of the log-sigma MLP (training only; never exported)."""
    critic_hidden: list[int] = field(default_factory=lambda: [256, 256])
    """Widths of each of the two Q networks."""
    batch_size: int = 256
    """Transitions per gradient update."""
    lr: float = 3e-4
    """Adam learning rate of actor and critics."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the entropy temperature alpha."""
    init_alpha: float = 0.1
    """Initial entropy temperature alpha."""
    discount: float = 0.99
    """Discount factor gamma."""
    critic_tau: float = 0.005
    """Exponential moving average ratio of the target critics."""
    target_update_every: int = 2
    """Update the target critics every this many gradient steps."""
    seed_steps: int = 5000
    """Uniform random actions before learning starts."""
    temperature: float = 1.0
    """Gumbel-softmax temperature (guard 1)."""
    lambda_assig: float = 0.001
    """Bonus on the entropy of the batch-averaged assignment (guard 2)."""
    gate_weight_decay: float = 1e-3
    """L2 weight decay on the gate's last layer (guard 3)."""
    eval_every: int = 10_000
    """Environment steps between evaluations (each writes a checkpoint and a log line)."""
    eval_episodes: int = 5
    """Deterministic episodes per evaluation (task seeds 0..N-1)."""
    final_eval_episodes: int = 10
    """Deterministic episodes of the final evaluation, on task seeds 0..N-1."""
    threads: int = 1
    """torch intra-op threads."""
    snapshot_every: int = 10_000
    """Environment steps between snapshots (model.snapshot.pt beside the checkpoint: the whole
    training state, rewritten atomically), which --resume continues from."""
    kernels: str = "c"
    """The update's work between its matmuls: c, fused C kernels built on first use (a C compiler,
    as compile's C target needs); torch, torch's own kernels (no compiler; the trainer before the
    C kernels, bit for bit)."""


def field_docs() -> dict[str, str]:
    """{field name: the docstring written under it} of TrainConfig, read from this file's source."""
    tree = ast.parse(inspect.getsource(TrainConfig))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr) \
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    missing = [f.name for f in fields(TrainConfig) if f.name not in docs]
    assert not missing, f"TrainConfig fields without a docstring: {missing}"
    return docs
