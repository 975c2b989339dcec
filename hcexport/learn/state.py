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
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from hcexport import __version__
from hcexport.formats import snapshot

PHYSICS_STATE = int(mujoco.mjtState.mjSTATE_INTEGRATION)
ADAM_REACH = 8.0
"""How far one Adam step can move a parameter, in learning rates: |m_hat| / sqrt(v_hat) is at
most (1 - b1) / sqrt(1 - b2) * sqrt(sum_k (b1^2 / b2)^k) * sqrt(1 - b2^t) / (1 - b1^t) by
Cauchy-Schwarz, 7.27 at its largest over t for torch's default betas (0.9, 0.999), which the
optimisers' param_groups are checked to hold. So after n updates log-alpha lies within
8 * alpha_lr * n of log(init_alpha): a bound no written snapshot can break and a crafted one
(1e30, where alpha overflows and the losses become NaN) cannot meet."""
FLOAT32_STEPS = 2 ** 24
"""torch keeps Adam's step count as a float32, which counts exactly up to 2^24 and then stops."""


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


def _tensor(path: Path, t: Any, where: str, dtype: torch.dtype, shape: tuple[int, ...]) -> torch.Tensor:
    """``t`` is a dense CPU tensor of ``dtype`` and ``shape``, every value finite if it is a float."""
    if not isinstance(t, torch.Tensor):
        raise snapshot.fail(path, f"{where} is {snapshot.show(t)}, expected a tensor")
    if t.layout != torch.strided or t.device.type != "cpu":
        raise snapshot.fail(path, f"{where} is a {t.layout} tensor on {t.device.type}, expected a dense cpu tensor")
    if t.dtype != dtype:
        raise snapshot.fail(path, f"{where} has dtype {str(t.dtype).removeprefix('torch.')}, expected "
                                  f"{str(dtype).removeprefix('torch.')}")
    if tuple(t.shape) != tuple(shape):
        raise snapshot.fail(path, f"{where} has shape {list(t.shape)[:8]}, expected {list(shape)}")
    if t.is_floating_point():
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            raise snapshot.fail(path, f"{where} holds {bad} non-finite value(s) (NaN or Inf)")
    return t


def _state_dict(path: Path, saved: Any, built: dict[str, torch.Tensor], where: str) -> None:
    snapshot.require_keys(path, saved, tuple(built), where)
    for key, t in built.items():
        _tensor(path, saved[key], f"{where}.{key}", t.dtype, tuple(t.shape))


def _optimiser(path: Path, saved: Any, opt: torch.optim.Optimizer, where: str, updates: int) -> None:
    """The optimiser this run builds, in structure and hyperparameters, with ``updates`` steps
    taken and finite moments (the second ones >= 0)."""
    built = opt.state_dict()
    snapshot.require_keys(path, saved, ("state", "param_groups"), where)
    snapshot.check_plain(path, saved["param_groups"], f"{where}.param_groups")
    if saved["param_groups"] != built["param_groups"]:
        raise snapshot.fail(path, f"{where}.param_groups differ from those of the optimiser this run builds "
                                  f"(its hyperparameters or its parameters)")
    snapshot.require_keys(path, saved["state"], tuple(built["state"]), f"{where}.state")
    steps = float(min(updates, FLOAT32_STEPS))
    for i, entry in built["state"].items():
        at = f"{where}.state.{i}"
        snapshot.require_keys(path, saved["state"][i], tuple(entry), at)
        for key, t in entry.items():
            got = _tensor(path, saved["state"][i][key], f"{at}.{key}", t.dtype, tuple(t.shape))
            if key == "step" and float(got) != steps:
                raise snapshot.fail(path, f"{at}.step is {float(got)!r}; after {updates} updates it is {steps!r}")
            if key == "exp_avg_sq" and bool((got < 0).any()):
                raise snapshot.fail(path, f"{at}.exp_avg_sq holds negative values; Adam's second moments are >= 0")


def check(path: Path, data: dict[str, Any], *, agent: Any, replay: Any, rng: np.random.Generator,
          env: Any) -> None:
    """Every tensor and generator state of a snapshot (read by formats.snapshot.read and
    checked by its check_run) against the trainer built for the run, before anything is
    loaded: the state dicts' keys, dtypes and shapes, every float finite, log-alpha within
    ADAM_REACH of its start, the optimisers' hyperparameters, step counts and moments, the
    replay's rows, both generators' states, the physics state and the observation."""
    tr, step, updates = data["trainer"], data["step"], data["trainer"]["updates"]
    for name in ("actor", "critic", "critic_target"):
        _state_dict(path, tr[name], getattr(agent, name).state_dict(), f"trainer.{name}")
    log_alpha = _tensor(path, tr["log_alpha"], "trainer.log_alpha", torch.float32, ())
    start, reach = math.log(agent.cfg.init_alpha), ADAM_REACH * agent.cfg.alpha_lr * updates
    if not abs(float(log_alpha) - start) <= reach + 1e-6:
        raise snapshot.fail(path, f"trainer.log_alpha is {float(log_alpha):.6g}; {updates} Adam steps at "
                                  f"--alpha-lr {agent.cfg.alpha_lr:g} reach at most {reach:.3g} from "
                                  f"log(--init-alpha) = {start:.6g}")
    for name in ("actor_opt", "critic_opt", "alpha_opt"):
        _optimiser(path, tr[name], getattr(agent, name), f"trainer.{name}", updates)
    _tensor(path, data["replay"]["transitions"], "replay.transitions", torch.float32,
            (step, replay.data.shape[1]))
    if step > len(replay.data):
        raise snapshot.fail(path, f"step {step} is beyond the replay buffer's {len(replay.data)} rows")
    _tensor(path, data["rng"]["torch"], "rng.torch", torch.uint8, tuple(torch.get_rng_state().shape))
    _numpy_state(path, data["rng"]["numpy"], rng.bit_generator.state)
    e = data["env"]
    _tensor(path, e["physics"], "env.physics", torch.float64,
            (mujoco.mj_stateSize(env.physics.model.ptr, PHYSICS_STATE),))
    key = _tensor(path, e["task_random"]["key"], "env.task_random.key", torch.int64, (624,))
    if bool(((key < 0) | (key >= 2 ** 32)).any()):
        raise snapshot.fail(path, "env.task_random.key holds values outside 0 .. 2^32 - 1 (MT19937's words)")
    _tensor(path, e["obs"], "env.obs", torch.float32, (replay.obs_dim,))
    limit = getattr(env, "_step_limit", math.inf)
    if e["step_count"] > limit:
        raise snapshot.fail(path, f"env.step_count is {e['step_count']}, beyond the task's {limit:g} steps an episode")


def _numpy_state(path: Path, saved: Any, built: Mapping[str, Any]) -> None:
    """The numpy Generator's bit_generator state: the structure this run's has, integers in range."""
    snapshot.require_keys(path, saved, tuple(built), "rng.numpy")
    if saved["bit_generator"] != built["bit_generator"]:
        raise snapshot.fail(path, f"rng.numpy.bit_generator is {snapshot.show(saved['bit_generator'])}, expected "
                                  f"{built['bit_generator']!r}")
    snapshot.require_keys(path, saved["state"], tuple(built["state"]), "rng.numpy.state")
    words = [(f"state.{k}", saved["state"][k], 128) for k in built["state"]]
    words += [(k, saved[k], 1 if k == "has_uint32" else 32) for k in built if k not in ("bit_generator", "state")]
    for where, v, bits in words:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2 ** bits:
            raise snapshot.fail(path, f"rng.numpy.{where} is {snapshot.show(v)}, expected an integer 0 .. 2^{bits} - 1")


def restore(path: Path, data: dict[str, Any], *, agent: Any, replay: Any, rng: np.random.Generator,
            env: Any) -> np.ndarray:
    """Load a snapshot read by formats.snapshot.read (and checked by its check_run) into the
    freshly built trainer; returns the current observation. Every field is checked first
    (``check``); whatever still does not fit is one BadSnapshot line."""
    check(path, data, agent=agent, replay=replay, rng=rng, env=env)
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
