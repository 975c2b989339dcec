"""`hcexport distill`: the neural gate of an HC policy distilled into a decision tree (DAgger).

    MODEL.pt --to_policy--> neural policy (gate MLP, coefficients, bias)
      iteration 0:  roll out the NEURAL policy on fresh data seeds; label every visited state
                    with the neural gate's choice k*; fit a DecisionTreeClassifier(max_depth D)
      iteration i:  roll out the policy gated by tree i-1 on fresh data seeds; label its visited
                    states with k*; add them to the data set (aggregate); refit
      every tree:   roll out the tree-gated policy on the selection seeds; keep the tree with the
                    best closed-loop return there (ties: the earlier, smaller data set)
      the kept one: its return on the evaluation seeds (used for nothing else) and its fidelity
                    (share of visited states where it picks k*), then TREE.pt

Only the gate changes: the tree-gated policy applies the checkpoint's own coefficients and bias,
bit for bit (checkpoint.save_tree copies the actor's tensors unchanged). Labels are the float64
reference gate's first argmax (hcexport.reference), the rounding-free choice of every backend.
Rollouts are the project's one rollout (hcexport.sim.rollout) with the numpy reference backend,
which for a tree gate compares float32 values exactly as the C and ONNX do.

Three seed sets, disjoint by construction: the data seeds (DATA_SEED + i * E + e), the
selection seeds (the held-out ones the iterate is chosen on) and the evaluation seeds (0-9 by
default, the figure the bundled controllers are quoted with). Returns jump between DAgger
iterations (one wrong leaf can drop the pole), which is why the iterate is chosen in closed loop,
and why the figure reported is on seeds that chose nothing.

``weighting="margin"`` weights each sample by the neural gate's top-2 logit margin (VIPER weights
by the Q-gap; with no critic kept the margin is the gate's own measure of how much the choice
matters there), floored at MARGIN_FLOOR so every state counts a little.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcexport import __version__
from hcexport.analysis.fidelity import fidelity_record as fidelity_record  # its home; distill reports it
from hcexport.analysis.fidelity import labels
from hcexport.backends import NumpyPolicy
from hcexport.errors import BadInput
from hcexport.formats import checkpoint
from hcexport.formats.fsutil import check_json_path
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.sim import envs
from hcexport.sim.rollout import Episode, rollout, single
from hcexport.tree import MAX_DEPTH, TreeGate, from_sklearn_arrays

WEIGHTINGS = ("none", "margin")
DATA_SEED = 10_000
"""First task seed of the DAgger rollouts whose states are labelled."""
MARGIN_FLOOR = 1e-3
"""Smallest sample weight with --weighting margin (relative to the mean margin)."""


@dataclass(frozen=True)
class DistillOptions:
    model: Path
    output: Path
    max_depth: int
    """Deepest tree (comparisons on the longest path), 1 .. MAX_DEPTH."""
    env: str | None = None
    """Task to roll out in (default: the policy's)."""
    iterations: int = 10
    """DAgger iterations: trees fitted (the first on the neural policy's own states)."""
    episodes: int = 5
    """Data episodes per iteration, on fresh task seeds from DATA_SEED."""
    select_seed: int = 100
    select_episodes: int = 30
    """The held-out seeds the iterate is chosen on: select_seed .. + select_episodes - 1 (on the
    bundled cartpole, 10 chose an iterate that returned 841.1 on seeds 0-9 but 343.6 on one of 50
    more; 30 chose one that kept at least 831.6 on each of them)."""
    eval_seed: int = 0
    eval_episodes: int = 10
    """The seeds the kept tree's figure is reported on (they choose nothing)."""
    weighting: str = "none"
    max_steps: int | None = None
    """Truncate every episode (quick checks and tests)."""
    seed: int = 0
    """random_state of the tree learner."""
    force: bool = False
    command: str = ""


@dataclass
class Iterate:
    iteration: int
    tree: TreeGate
    samples: int
    selection_returns: list[float]
    selection_fidelity: float
    """Share of the states visited on the selection seeds where the tree picks k*."""

    @property
    def selection_return(self) -> float:
        return float(np.mean(self.selection_returns))

    def row(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "samples": self.samples, "depth": self.tree.depth,
                "leaves": self.tree.leaves, "selection_return": self.selection_return,
                "selection_fidelity": self.selection_fidelity}


@dataclass
class DistillResult:
    options: DistillOptions
    policy: PiecewiseLinearPolicy
    """The tree-gated policy that was written."""
    history: list[Iterate]
    chosen: Iterate
    eval_returns: list[float]
    neural_eval_returns: list[float]
    eval_fidelity: float
    """On the tree's own visited states, evaluation seeds."""
    neural_fidelity: float
    """On the neural policy's visited states, evaluation seeds."""
    leaf_usage: dict[int, int] = field(default_factory=dict)
    """{leaf node: steps reaching it} on the evaluation seeds."""
    leaf_fidelity: dict[int, float] = field(default_factory=dict)
    seconds: float = 0.0
    record: dict[str, Any] = field(default_factory=dict)


def check_options(o: DistillOptions) -> None:
    def positive(value: object, flag: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise BadInput(f"{flag} is {value!r}, expected an integer >= 1")

    if isinstance(o.max_depth, bool) or not isinstance(o.max_depth, int) or not 1 <= o.max_depth <= MAX_DEPTH:
        raise BadInput(f"--max-depth is {o.max_depth!r}, expected an integer in 1 .. {MAX_DEPTH}")
    positive(o.iterations, "--iterations")
    positive(o.episodes, "--episodes")
    positive(o.select_episodes, "--select-episodes")
    positive(o.eval_episodes, "--eval-episodes")
    if o.max_steps is not None:
        if isinstance(o.max_steps, bool) or not isinstance(o.max_steps, int) or o.max_steps < 2:
            raise BadInput(f"--max-steps is {o.max_steps!r}, expected an integer >= 2")
    if o.weighting not in WEIGHTINGS:
        raise BadInput(f"--weighting is {str(o.weighting)[:20]!r}; expected one of {', '.join(WEIGHTINGS)}")
    envs.check_seeds(o.select_seed, o.select_episodes, "--select-seed")
    envs.check_seeds(o.eval_seed, o.eval_episodes, "--eval-seed")
    if isinstance(o.seed, bool) or not isinstance(o.seed, int) or not 0 <= o.seed < 2**32:
        raise BadInput(f"--seed is {o.seed!r}, expected an integer in 0 .. {2**32 - 1}")
    data = set(range(DATA_SEED, DATA_SEED + o.iterations * o.episodes))
    select = set(range(o.select_seed, o.select_seed + o.select_episodes))
    evaluation = set(range(o.eval_seed, o.eval_seed + o.eval_episodes))
    for a, b, what in ((select, evaluation, "the selection and evaluation seeds"), (data, select, "the data and selection seeds"),
                       (data, evaluation, "the data and evaluation seeds")):
        if a & b:
            raise BadInput(f"{what} overlap (task seed {min(a & b)}); they must be disjoint, or the figure is not "
                           "held out")


def check_output(output: Path, model: Path, force: bool) -> None:
    """-o must be a new file (or, with --force, a file) in a folder that exists, not the model."""
    output = Path(output)
    check_json_path(output, "-o")
    if output.is_symlink():
        raise BadInput(f"-o {str(output)!r} is a symlink; expected a plain file name")
    if output.exists():
        if Path(model).exists() and output.resolve() == Path(model).resolve():
            raise BadInput(f"-o {str(output)!r} is MODEL itself; write the tree beside it")
        if not force:
            raise BadInput(f"-o {str(output)!r} already exists; pass --force to replace it")


def fit(obs: np.ndarray, k: np.ndarray, weights: np.ndarray | None, max_depth: int, seed: int) -> TreeGate:
    """A DecisionTreeClassifier(max_depth) fitted to (obs, k), as a TreeGate whose float32
    thresholds decide every float32 observation as sklearn does (tree.float32_threshold)."""
    try:
        from sklearn.tree import DecisionTreeClassifier
    except ImportError:  # pragma: no cover - the distill extra is missing
        raise BadInput("hcexport distill needs scikit-learn: pip install 'hcexport[distill]'") from None
    clf = DecisionTreeClassifier(max_depth=max_depth, random_state=seed)
    clf.fit(np.asarray(obs, np.float32), np.asarray(k, np.int64), sample_weight=weights)
    t = clf.tree_
    leaf_class = clf.classes_[np.argmax(t.value[:, 0, :], axis=1)]  # what clf.predict returns at each leaf
    return from_sklearn_arrays(t.feature, t.threshold, t.children_left, t.children_right, leaf_class)


def gated(policy: PiecewiseLinearPolicy, tree: TreeGate | None) -> PiecewiseLinearPolicy:
    """``policy`` with its gate replaced by ``tree`` (None: the neural gate); coefficients, bias and
    everything else are the same objects."""
    return dataclasses.replace(policy, tree=tree)


def episodes(policy: PiecewiseLinearPolicy, env: str, seeds: range | list[int], max_steps: int | None) -> list[Episode]:
    act = single(NumpyPolicy(policy))
    return [rollout(env, s, act, policy.observation_keys, max_steps=max_steps) for s in seeds]


def fidelity(neural: PiecewiseLinearPolicy, tree: TreeGate, obs: np.ndarray) -> float:
    """Share of ``obs`` where the tree picks the neural gate's k*."""
    if len(obs) == 0:
        return float("nan")
    return float(np.mean(tree.choose(obs) == labels(neural, obs)[0]))


def distill(o: DistillOptions, progress=None) -> DistillResult:
    """Run DAgger (module docstring) and write o.output; returns what it measured."""
    check_options(o)
    start = time.monotonic()
    check_output(o.output, o.model, o.force)
    ckpt = checkpoint.load(o.model)
    if ckpt.tree is not None:
        source = (ckpt.tree_info or {}).get("distilled_from", "?")
        raise BadInput(f"{o.model} is already tree-gated (distilled from {source[:16]}...); "
                       "distil the neural checkpoint")
    neural = checkpoint.to_policy(ckpt)
    env = o.env or neural.env
    envs.check_contract(env, neural.obs_dim, neural.act_dim, neural.observation_keys, what=f"checkpoint {o.model}")

    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    data_x: list[np.ndarray] = []
    data_k: list[np.ndarray] = []
    data_m: list[np.ndarray] = []
    history: list[Iterate] = []
    tree: TreeGate | None = None
    select_seeds = range(o.select_seed, o.select_seed + o.select_episodes)
    for i in range(o.iterations):
        seeds = range(DATA_SEED + i * o.episodes, DATA_SEED + (i + 1) * o.episodes)
        # iteration 0 rolls out the neural policy, the later ones the previous tree's
        for ep in episodes(gated(neural, tree), env, seeds, o.max_steps):
            k, m = labels(neural, ep.obs)
            data_x.append(ep.obs)
            data_k.append(k)
            data_m.append(m)
        x, k = np.concatenate(data_x), np.concatenate(data_k)
        weights = None
        if o.weighting == "margin":
            m = np.concatenate(data_m)
            m = np.where(np.isfinite(m), m, np.nanmax(np.where(np.isfinite(m), m, 0.0)))
            weights = np.maximum(m, MARGIN_FLOOR * max(float(m.mean()), 1e-12))
        tree = fit(x, k, weights, o.max_depth, o.seed)
        sel = episodes(gated(neural, tree), env, select_seeds, o.max_steps)
        it = Iterate(i, tree, len(x), [e.ret for e in sel],
                     fidelity(neural, tree, np.concatenate([e.obs for e in sel])))
        history.append(it)
        say(f"iteration {i}: {len(x)} samples, depth {tree.depth}, {tree.leaves} leaves, selection return "
            f"{it.selection_return:.1f}, fidelity {100 * it.selection_fidelity:.1f} %")
    chosen = max(history, key=lambda it: (it.selection_return, -it.iteration))
    policy = gated(neural, chosen.tree)
    eval_seeds = range(o.eval_seed, o.eval_seed + o.eval_episodes)
    ev = episodes(policy, env, eval_seeds, o.max_steps)
    nev = episodes(neural, env, eval_seeds, o.max_steps)
    own = np.concatenate([e.obs for e in ev])
    k_star = labels(neural, own)[0]
    leaf = chosen.tree.leaf_of(own)
    agree = chosen.tree.leaf[leaf] == k_star
    usage = {int(j): int((leaf == j).sum()) for j in np.nonzero(chosen.tree.is_leaf)[0]}
    leaf_fid = {j: float(agree[leaf == j].mean()) if n else float("nan") for j, n in usage.items()}
    result = DistillResult(
        options=o, policy=policy, history=history, chosen=chosen, eval_returns=[e.ret for e in ev],
        neural_eval_returns=[e.ret for e in nev], eval_fidelity=float(agree.mean()),
        neural_fidelity=fidelity(neural, chosen.tree, np.concatenate([e.obs for e in nev])),
        leaf_usage=usage, leaf_fidelity=leaf_fid)
    result.record = record(result, env)
    result.seconds = time.monotonic() - start
    checkpoint.save_tree(o.model, chosen.tree, result.record, o.output)
    return result


def _seeds(first: int, count: int) -> list[int]:
    return [first, first + count - 1]


def record(r: DistillResult, env: str) -> dict[str, Any]:
    """The checkpoint's tree.distillation: how the tree was fitted and what it measured (plain data)."""
    import sklearn

    o = r.options
    return {
        "method": "DAgger: neural-gate labels on the visited states of the tree-gated policy, aggregated; "
                  "sklearn DecisionTreeClassifier; iterate chosen by closed-loop return on the selection seeds",
        "env": env, "max_depth": o.max_depth, "iterations": o.iterations, "episodes_per_iteration": o.episodes,
        "data_seeds": _seeds(DATA_SEED, o.iterations * o.episodes),
        "selection_seeds": _seeds(o.select_seed, o.select_episodes),
        "eval_seeds": _seeds(o.eval_seed, o.eval_episodes), "max_steps": o.max_steps, "weighting": o.weighting,
        "learner_seed": o.seed, "sklearn_version": sklearn.__version__, "hcexport_version": __version__,
        "chosen_iteration": r.chosen.iteration, "history": [it.row() for it in r.history],
        "selection_return": r.chosen.selection_return, "eval_returns": r.eval_returns,
        "eval_return": float(np.mean(r.eval_returns)), "neural_eval_returns": r.neural_eval_returns,
        "neural_eval_return": float(np.mean(r.neural_eval_returns)),
        "fidelity_own_states": r.eval_fidelity, "fidelity_neural_states": r.neural_fidelity,
        "leaf_steps": {str(j): n for j, n in r.leaf_usage.items()},
        "leaf_fidelity": {str(j): (None if np.isnan(f) else f) for j, f in r.leaf_fidelity.items()},
        "command": o.command,
    }
