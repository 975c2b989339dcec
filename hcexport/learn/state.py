"""The trainer's whole state as a snapshot payload (hcexport.formats.snapshot), and back.

Resuming from a snapshot must give the bytes an uninterrupted run gives, so everything that a
later step reads is here: the networks, targets and optimisers (their step counts and
moments), log-alpha, the replay buffer, both random generators, and the task: MuJoCo's full
integration state (mjSTATE_INTEGRATION includes the solver's warm start, which the next step
starts from), the task's RandomState (the next episode's initial state), and the episode's
step count (when the time limit ends it).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from hcexport import __version__
from hcexport.formats import snapshot

PHYSICS_STATE = int(mujoco.mjtState.mjSTATE_INTEGRATION)


def env_state(env: Any) -> dict[str, Any]:
    kind, key, pos, has_gauss, cached = env.task.random.get_state()
    return {"physics": torch.from_numpy(env.physics.get_state(PHYSICS_STATE).copy()),
            "task_random": {"kind": str(kind), "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "step_count": int(env._step_count), "reset_next_step": bool(env._reset_next_step)}


def restore_env(env: Any, state: dict[str, Any]) -> None:
    physics = env.physics
    flat = state["physics"].numpy()
    if flat.shape != (mujoco.mj_stateSize(physics.model.ptr, PHYSICS_STATE),):
        raise ValueError(f"physics state has {flat.size} values; this task's has "
                         f"{mujoco.mj_stateSize(physics.model.ptr, PHYSICS_STATE)}")
    physics.set_state(flat, PHYSICS_STATE)
    # dm_control's step ends with mj_step1 (positions and velocities up to date), and the next
    # step begins with mj_step2: put the restored data where an uninterrupted step leaves it.
    mujoco.mj_step1(physics.model.ptr, physics.data.ptr)
    r = state["task_random"]
    env.task.random.set_state((r["kind"], r["key"].numpy().astype(np.uint32), r["pos"], r["has_gauss"],
                               r["cached_gaussian"]))
    env._step_count = int(state["step_count"])
    env._reset_next_step = bool(state["reset_next_step"])


def payload(*, config: dict[str, Any], command: str, step: int, agent: Any, replay: Any, rng: np.random.Generator,
            env: Any, obs: np.ndarray, updates: int, info: dict[str, float], history: list[dict[str, Any]]) -> bytes:
    """The snapshot's bytes (a torch.save of tensors and plain data only)."""
    data = {
        "format": snapshot.FORMAT,
        "hcexport_version": __version__,
        "config": config,
        "command": command,
        "step": step,
        "trainer": {
            "actor": agent.actor.state_dict(), "critic": agent.critic.state_dict(),
            "critic_target": agent.critic_target.state_dict(), "log_alpha": agent.log_alpha.detach().clone(),
            "actor_opt": agent.actor_opt.state_dict(), "critic_opt": agent.critic_opt.state_dict(),
            "alpha_opt": agent.alpha_opt.state_dict(), "updates": updates, "info": dict(info),
        },
        "replay": {"transitions": torch.from_numpy(replay.data[:replay.size].copy()),
                   "replay_transitions": replay.size},
        "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()},
        "env": {**env_state(env), "obs": torch.from_numpy(obs.copy())},
        "history": history,
    }
    buf = io.BytesIO()
    torch.save(data, buf)
    return buf.getvalue()


def restore(path: Path, data: dict[str, Any], *, agent: Any, replay: Any, rng: np.random.Generator,
            env: Any) -> np.ndarray:
    """Load a snapshot read by formats.snapshot.read into the freshly built trainer; returns the
    current observation. Whatever does not fit (a shape, a key, a state) is one BadSnapshot line."""
    try:
        tr = data["trainer"]
        agent.actor.load_state_dict(tr["actor"], strict=True)
        agent.critic.load_state_dict(tr["critic"], strict=True)
        agent.critic_target.load_state_dict(tr["critic_target"], strict=True)
        log_alpha = tr["log_alpha"]
        if not isinstance(log_alpha, torch.Tensor) or log_alpha.shape != () or not torch.isfinite(log_alpha):
            raise ValueError("trainer.log_alpha is not one finite number")
        with torch.no_grad():
            agent.log_alpha.copy_(log_alpha)
        agent.actor_opt.load_state_dict(tr["actor_opt"])
        agent.critic_opt.load_state_dict(tr["critic_opt"])
        agent.alpha_opt.load_state_dict(tr["alpha_opt"])
        agent.restored()  # the moments loaded back into the trainer's flat buffers
        rows = data["replay"]["transitions"]
        size = data["replay"]["replay_transitions"]
        if not isinstance(rows, torch.Tensor) or rows.dtype != torch.float32 or rows.ndim != 2 \
                or rows.shape[1] != replay.data.shape[1] or rows.shape[0] != size or size > len(replay.data) \
                or size != data["step"]:
            raise ValueError(f"replay holds {getattr(rows, 'shape', None)}, expected {data['step']} transitions "
                             f"of {replay.data.shape[1]} values")
        replay.data[:size] = rows.numpy()
        replay.size = size
        rng.bit_generator.state = data["rng"]["numpy"]
        restore_env(env, data["env"])
        obs = data["env"]["obs"]
        if not isinstance(obs, torch.Tensor) or obs.shape != (replay.obs_dim,):
            raise ValueError("env.obs does not match the task's observation")
        torch.set_rng_state(data["rng"]["torch"])  # last: nothing above may draw from it
    except snapshot.BadSnapshot:
        raise
    except Exception as e:  # KeyError, shape mismatches (RuntimeError), bad states (ValueError, TypeError)
        text = " ".join(str(e).split())[:200]
        raise snapshot.fail(path, f"does not fit this run ({type(e).__name__}: {text})") from None
    return obs.numpy().copy()
