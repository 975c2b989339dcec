"""`hcexport verify`: MuJoCo episodes in which every backend acts like the PyTorch policy.

Open loop: torch drives each episode; at every step every backend acts on the same float32
observation. A chosen-sub-policy disagreement is reported apart from action error, and is
explained only if both choices are admissible under the certified rounding bound of
hcexport.bounds (computed from the checkpoint, the source of truth, never from the artifact).

Closed loop: each backend drives its own episode from the same task seed; we record its
returns and the first step at which its sub-policy sequence departs from torch's.

Verdict: pass iff no unexplained flip, max |delta action| <= action_tol wherever k agrees,
and no backend produced a non-finite action.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hcexport import artifact, checkpoint, envs
from hcexport.backends import CBackend, NumpyPolicy, OnnxPolicy, Policy, TorchPolicy
from hcexport.bounds import gate_forward
from hcexport.compare import BackendStats, fold
from hcexport.compile import compile_policy
from hcexport.errors import BadInput, VerificationFailed
from hcexport.policy import PiecewiseLinearPolicy, from_checkpoint
from hcexport.resources import examples_dir

BUNDLED = {"cartpole_swingup": "cartpole_swingup_hc8.pt", "walker_walk": "walker_walk_hc8.pt"}
BACKENDS = ("torch", "numpy", "onnx", "c")


@dataclass
class VerifyOptions:
    env: str
    model: Path | None = None
    artifact: Path | None = None
    episodes: int = 10
    seed: int = 0
    backends: tuple[str, ...] = ("torch", "onnx", "c")
    action_tol: float = 1e-5
    """Max |delta action| allowed wherever a backend picks torch's sub-policy."""
    bound_scale: float = 1.0
    """Multiplies the certified rounding bound that explains a sub-policy flip (1: as certified)."""
    max_steps: int | None = None
    """Truncate episodes (tests); None runs the task's full episodes."""


@dataclass
class Episode:
    obs: np.ndarray
    k: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())


def default_model(env: str) -> Path:
    if env not in BUNDLED:
        raise BadInput(f"no bundled controller for {env!r}; bundled: {', '.join(sorted(BUNDLED))}; pass --model")
    return examples_dir() / BUNDLED[env]


def _check_model_matches(ckpt: checkpoint.Checkpoint, env: str) -> None:
    spec = envs.spec(env)
    if ckpt.task.env != env:
        raise BadInput(f"checkpoint {ckpt.path.name} was trained on {ckpt.task.env!r}, not {env!r}")
    if (ckpt.arch.obs_dim, ckpt.arch.act_dim) != (spec.obs_dim, spec.act_dim):
        raise BadInput(f"checkpoint {ckpt.path.name} has obs_dim {ckpt.arch.obs_dim}, act_dim {ckpt.arch.act_dim};"
                       f" {env} has {spec.obs_dim} and {spec.act_dim}")
    if ckpt.task.observation_keys != spec.observation_keys:
        raise BadInput(f"checkpoint observation keys {list(ckpt.task.observation_keys)} differ from {env}'s"
                       f" {list(spec.observation_keys)}")


def _open_artifact(opts: VerifyOptions, ckpt: checkpoint.Checkpoint, reference: PiecewiseLinearPolicy,
                   workdir: Path) -> artifact.Artifact:
    if opts.artifact is None:
        out = workdir / "artifact"
        compile_policy(reference, out, target="c")
        return artifact.load(out)
    art = artifact.load(Path(opts.artifact))
    if art.manifest.get("source_sha256") != ckpt.sha256:
        raise VerificationFailed(
            f"{Path(opts.artifact) / 'manifest.json'}: source_sha256 {str(art.manifest.get('source_sha256'))[:12]}..."
            f" does not match model {ckpt.path.name} ({ckpt.sha256[:12]}...)")
    return art


def _backends(names: tuple[str, ...], art: artifact.Artifact, workdir: Path) -> dict[str, Policy]:
    out: dict[str, Policy] = {}
    for name in names:
        if name == "torch":
            continue
        if name == "numpy":
            out[name] = NumpyPolicy(art.policy)
        elif name == "onnx":
            out[name] = OnnxPolicy(art.path / "gate.onnx", art.policy)
        elif name == "c":
            c = art.manifest.get("c")
            if not c:
                raise BadInput(f"artifact {art.path} has no C target; compile it with --target c")
            out[name] = CBackend(art.path, c["name"], art.policy, workdir / "cbuild")
        else:
            raise BadInput(f"unknown backend {name!r}; expected some of {', '.join(BACKENDS)}")
    return out


def rollout(env_name: str, seed: int, act: Callable[[np.ndarray], tuple[np.ndarray, int]],
            keys: tuple[str, ...], max_steps: int | None = None) -> Episode:
    """One episode driven by ``act`` (one float32 observation in, action and k out)."""
    env = envs.load(env_name, seed=seed)
    ts = env.reset()
    obs: list[np.ndarray] = []
    ks: list[int] = []
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    while not ts.last() and (max_steps is None or len(obs) < max_steps):
        x = envs.flatten(ts.observation, keys).astype(np.float32)
        a, k = act(x)
        obs.append(x)
        ks.append(k)
        actions.append(a)
        a64 = np.asarray(a, np.float64)
        ts = env.step(np.where(np.isfinite(a64), a64, 0.0))
        rewards.append(float(ts.reward or 0.0))
    return Episode(np.array(obs, np.float32), np.array(ks, np.int64), np.array(actions, np.float64),
                   np.array(rewards))


def _single(policy: Policy) -> Callable[[np.ndarray], tuple[np.ndarray, int]]:
    def act(x: np.ndarray) -> tuple[np.ndarray, int]:
        a, k = policy.act(x[None])
        return a[0], int(k[0])
    return act


def first_divergence(ref: Episode, other: Episode, reference: PiecewiseLinearPolicy) -> dict[str, Any] | None:
    n = min(len(ref.k), len(other.k))
    diverged = np.nonzero(ref.k[:n] != other.k[:n])[0]
    if len(diverged) == 0:
        return None
    t = int(diverged[0])
    gf = gate_forward(reference, other.obs[t])
    # How far the two trajectories had drifted apart by then: float32-level action differences
    # grow through the dynamics (contacts make walker chaotic), so a flip far outside the bound
    # in closed loop is a flip on a different state, not a different policy.
    drift = np.abs(other.obs[:n].astype(np.float64) - ref.obs[:n]).max(axis=1)
    apart = np.nonzero(drift > 1e-6)[0]
    return {"step": t, "torch_subpolicy": int(ref.k[t]), "backend_subpolicy": int(other.k[t]),
            "margin": float(gf.margin()[0]), "bound": float(gf.flip_bound()[0]),
            "observation_drift": float(drift[t]),
            "first_step_observations_differ_by_1e-6": int(apart[0]) if len(apart) else None}


def run(opts: VerifyOptions, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the episodes and return the JSON report (``passed`` is the verdict)."""
    if opts.episodes < 1:
        raise BadInput(f"--episodes is {opts.episodes}, expected >= 1")
    unknown = [b for b in opts.backends if b not in BACKENDS]
    if unknown:
        raise BadInput(f"unknown backend {unknown[0]!r}; expected some of {', '.join(BACKENDS)}")
    if not [b for b in opts.backends if b != "torch"]:
        raise BadInput("nothing to compare: torch is the reference; give at least one of numpy, onnx, c in --backends")
    if not opts.action_tol >= 0 or not opts.bound_scale >= 0:
        raise BadInput("--action-tol and --bound-scale must be >= 0")
    envs.resolve(opts.env)
    model = Path(opts.model) if opts.model else default_model(opts.env)
    ckpt = checkpoint.load(model)
    _check_model_matches(ckpt, opts.env)
    reference = from_checkpoint(ckpt)
    torch_policy = TorchPolicy(ckpt)
    keys = ckpt.task.observation_keys
    with tempfile.TemporaryDirectory(prefix="hcexport-verify-") as tmp:
        art = _open_artifact(opts, ckpt, reference, Path(tmp))
        others = _backends(tuple(opts.backends), art, Path(tmp))
        stats = {name: BackendStats() for name in others}
        ref_returns: list[float] = []
        episodes: dict[str, list[Episode]] = {"torch": []}
        for e in range(opts.episodes):
            seed = opts.seed + e
            ref = rollout(opts.env, seed, _single(torch_policy), keys, opts.max_steps)
            ref_returns.append(ref.ret)
            episodes["torch"].append(ref)
            gf = gate_forward(reference, ref.obs)
            for name, backend in others.items():
                actions, k = backend.act(ref.obs)  # one batched call per episode
                fold(stats[name], gf, ref.obs, ref.k, ref.actions, k, actions, opts.action_tol, {"episode": e},
                     own_logits=backend.logits(ref.obs), bound_scale=opts.bound_scale)
                own = rollout(opts.env, seed, _single(backend), keys, opts.max_steps)
                episodes.setdefault(name, []).append(own)
                stats[name].returns.append(own.ret)
                stats[name].nonfinite_actions += int((~np.isfinite(own.actions).all(axis=1)).sum())
                stats[name].first_divergence.append(first_divergence(ref, own, reference))
            if progress:
                progress(e + 1, opts.episodes)
    passed = all(s.passed(opts.action_tol) for s in stats.values())
    report = {
        "passed": passed,
        "env": opts.env,
        "model": str(model),
        "model_sha256": ckpt.sha256,
        "artifact": str(opts.artifact) if opts.artifact else None,
        "episodes": opts.episodes,
        "num_subpolicies": reference.num_subpolicies,
        "seeds": list(range(opts.seed, opts.seed + opts.episodes)),
        "steps": int(sum(len(ep.k) for ep in episodes["torch"])),
        "action_tol": opts.action_tol,
        "bound_scale": opts.bound_scale,
        "reference_returns": ref_returns,
        "subpolicies_visited": sorted({int(k) for ep in episodes["torch"] for k in ep.k}),
        "backends": {name: {"passed": s.passed(opts.action_tol), **s.to_json()} for name, s in stats.items()},
    }
    report["_episodes"] = episodes  # for plots; removed before JSON
    return report


def failure_summary(report: dict[str, Any]) -> str:
    """One line naming the first failing backend, episode, step and values."""
    for name, b in report["backends"].items():
        f = b["first_failure"]
        if f:
            d = f["first_differing_action"]
            return (f"{name} failed at episode {f['episode']} step {f['step']}: {f['reason']}; sub-policy "
                    f"torch {f['reference_subpolicy']} vs {name} {f['backend_subpolicy']} (margin {f['margin']:.3g}, "
                    f"bound {f['bound']:.3g}); action[{d['index']}] torch {d['reference']:.9g} vs {name} {d['backend']:.9g};"
                    f" observation {np.array2string(np.array(f['observation']), precision=6, max_line_width=10**6)}")
        if b["nonfinite_actions"]:
            return f"{name} produced {b['nonfinite_actions']} non-finite action(s) in closed loop"
    return "passed"
