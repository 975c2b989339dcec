"""Inputs whose real cause must be named first (issue 32): an artifact of another task given to
verify says which task it is for, with exit 2 (bad input), before any tensor difference."""

from __future__ import annotations

from cases import ENV, Case, Env, verify_argv

from hcexport.commands.compile import compile_file

from factories import random_checkpoint


def _other_task_artifact(target: str):
    def build(e: Env) -> list[str]:
        ckpt = random_checkpoint(e.tmp / "pendulum.pt", obs_dim=3, act_dim=1, num_subpolicies=2, gate_hidden=(4,),
                                 env="pendulum_swingup", seed=3)
        compile_file(ckpt, e.tmp / "pendulum_art", target=target)
        return verify_argv(e, e.ckpt(), e.tmp / "pendulum_art")
    return build


def cases() -> list[Case]:
    says = rf"^hcexport verify: error: the artifact is for pendulum_swingup, not {ENV}: "
    return [Case(f"op-verify-artifact-of-another-task-{t}", _other_task_artifact(t), 2, says) for t in ("onnx", "c")]
