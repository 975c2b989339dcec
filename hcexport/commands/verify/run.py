"""`hcexport verify`: MuJoCo episodes in which every backend acts like the PyTorch policy.

Open loop: torch drives each episode; at every step every backend acts on the same float32
observation. A chosen-sub-policy disagreement is reported apart from action error, and is
explained only if both choices are admissible under the certified rounding bound of
hcexport.reference (computed from the checkpoint, the source of truth, never from the artifact).

Closed loop: each backend drives its own episode from the same task seed; we record its
returns and the first step at which its sub-policy sequence departs from torch's.

Before any episode, the artifact is checked as data (hcexport.trusted): every file must be
byte-identical to what this hcexport generates from its arrays, and every array must equal the
checkpoint's bit for bit (hcexport.formats.artifact.differences). Nothing of the artifact folder is
compiled or loaded: the C is built from the checked bytes in a private folder, ONNX is loaded
from memory, and the self-test header runs in a subprocess.

Beyond the episodes, every backend is compared on probe observations (hcexport.analysis.probes:
random, on sub-policy boundaries, found by search for sub-policies that none of those
chose, and the witnesses of hcexport.analysis.reach over the training domain), and every
sub-policy is forced through act_subpolicy, so a fault in a sub-policy that no episode visits
is still caught. At the witness of each sub-policy proven reachable, torch and every float32
backend must choose that sub-policy (the witness's margin exceeds the certified rounding bound).

Processor-in-the-loop ("pil:BOARD", hcexport.targets.firmware.pil): the controller runs on an
emulated board, one frame per step, open and closed loop alike. Beside the columns of every
backend, its report holds the emulated instructions per step (min / median / max over the
episodes' act calls), the tables CRC the firmware computed at start-up, its wall time, and its
bit-identity to the host C built from the same checked header: the same k, action bits (and in
open loop and on the probes, logit bits) on every episode step, probe and forced sub-policy. Of an
int8 artifact, the board runs the fixed-point header and the host C it must equal is c-int8; it is
judged against torch by the quantisation bounds, as c-int8 is, and the self-test verify runs is
the artifact's own (the int8 NAME_selftest.h: the integer bits).

Verdict: pass iff the artifact is what hcexport generates from the checkpoint's tensors, the
self-test passes, and on the episodes and the probes: no unexplained flip, |delta action| <=
action_tol plus the certified rounding of the sub-policy stage (hcexport.reference.action_bound,
which grows with |obs|) wherever k agrees, k the first maximum of the backend's own logits (the tie
rule), and no non-finite action; every float32 backend choosing each reachable sub-policy at its
witness; and every PIL backend bit-identical to the host C, with its tables CRC as generated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hcexport import trusted
from hcexport.analysis.probes import Probes, Witnesses, check_witnesses, probes
from hcexport.backends import NumpyPolicy, Policy, QuantNumpyPolicy, TorchPolicy
from hcexport.commands.verify.compare import BackendStats, BitIdentity, fold, fold_guarded
from hcexport.commands.verify.parallel import available_cores, forked, one_blas_thread
from hcexport.errors import BadInput, VerificationFailed
from hcexport.formats import artifact, checkpoint
from hcexport.pipeline.compile import in_memory_artifact
from hcexport.pipeline.int8 import CALIBRATION_SEEDS, calibrate_policy
from hcexport.pipeline.reachability import reachability
from hcexport.policy import ERR_OUT_OF_RANGE, PiecewiseLinearPolicy
from hcexport.quant import calibrate as qcal
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.reference import GateForward, action_bound, gate_forward
from hcexport.resources import examples_dir
from hcexport.sim import contract, envs
from hcexport.sim import ranges as measured_ranges
from hcexport.sim.envs import check_seeds
from hcexport.sim.rollout import Episode, rollout, rollouts, single
from hcexport.targets.c_fixed.build import QuantCPolicy
from hcexport.targets.firmware import boards, pil
from hcexport.targets.firmware import build as firmware_build
from hcexport.targets.firmware.pil import PilPolicy

BUNDLED = {"cartpole_swingup": "cartpole_swingup_hc8.pt", "walker_walk": "walker_walk_hc8.pt"}
BACKENDS = trusted.BACKENDS
INT8_BACKENDS = ("c-int8", "numpy-int8")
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
    workers: int | None = None
    """Processes that run the episodes (1: this one, in a loop); None: one per available core.
    The report is the same for any number."""


def default_model(env: str) -> Path:
    if env not in BUNDLED:
        raise BadInput(f"no bundled controller for {env!r}; bundled: {', '.join(sorted(BUNDLED))}; pass --model")
    return examples_dir() / BUNDLED[env]


def _check_model_matches(ckpt: checkpoint.Checkpoint, env: str) -> None:
    if ckpt.task.env != env:
        raise BadInput(f"checkpoint {ckpt.path.name} was trained on {ckpt.task.env!r}, not {env!r}")
    envs.check_contract(env, ckpt.arch.obs_dim, ckpt.arch.act_dim, ckpt.task.observation_keys,
                        what=f"checkpoint {ckpt.path.name}")


def open_artifact(path: Path | None, ckpt: checkpoint.Checkpoint, reference: PiecewiseLinearPolicy,
                  int8: bool = False) -> trusted.Trusted:
    """The artifact to check, trusted only after it regenerates byte for byte (hcexport.trusted),
    and its tensors equal the checkpoint's bit for bit (then ``check_contract``); without
    ``path``, the reference compiled in memory with the task's contract (``int8``: calibrated
    as compile --precision int8 does)."""
    if path is None:
        return in_memory_artifact(reference, int8)
    art = trusted.open_artifact(Path(path))
    if art.policy.env != reference.env:  # the cause, named before the tensors it makes differ
        raise BadInput(f"the artifact is for {art.policy.env}, not {reference.env}: {Path(path)} was compiled from a "
                       f"checkpoint of {art.policy.env} (verify --env {art.policy.env} --model <that checkpoint>)")
    diffs = artifact.differences(reference, art.policy)
    if diffs:
        more = f" ({len(diffs) - 1} more difference{'s' * (len(diffs) > 2)})" if len(diffs) > 1 else ""
        raise VerificationFailed(f"{Path(path)} is not the policy of {ckpt.path.name}: {diffs[0]}{more}")
    return art


def check_contract(path: Path, reference: PiecewiseLinearPolicy, deployed: PiecewiseLinearPolicy) -> str:
    """The artifact's sensor contract must be the one derived from the task now, and its ranges
    the checkpoint's, or (source "episodes:N") what measuring them again gives, bit for bit.
    Returns how the ranges were checked; raises VerificationFailed naming the first difference."""
    derived = contract.for_policy(reference)
    got = deployed.sensors
    if (got is None) != (derived is None):
        raise VerificationFailed(f"{path}: holds {'no' if got is None else 'a'} sensor contract; the task gives "
                                 f"{'none' if derived is None else 'one'}")
    if got is not None and derived is not None and got != derived:
        what = next((f"feature [{i}] ({f.source!r}, {f.unit!r}), expected ({d.source!r}, {d.unit!r})"
                     for i, (f, d) in enumerate(zip(got.features, derived.features)) if f != d),
                    next((f"action [{i}]" for i, (a, d) in enumerate(zip(got.actions, derived.actions)) if a != d),
                         "the control period or its derivation"))
        raise VerificationFailed(f"{path}: its sensor contract differs from the one derived from {reference.env}'s "
                                 f"MuJoCo model: {what}")
    r = deployed.ranges
    if r is None:
        return "none"
    if reference.ranges is not None and r.source == reference.ranges.source:
        if not r.identical(reference.ranges):
            raise VerificationFailed(f"{path}: its training ranges ({r.source}) differ from the checkpoint's")
        return f"equal to the checkpoint's ({r.source})"
    if not r.source.startswith("episodes:") or r.seed is None:
        raise VerificationFailed(f"{path}: its training ranges come from {r.source!r}, which the checkpoint does "
                                 "not hold and which cannot be measured again")
    again = measured_ranges.measure(reference, int(r.source.split(":")[1]), seed=r.seed)
    if not r.identical(again):
        raise VerificationFailed(f"{path}: its training ranges ({r.source}, seed {r.seed}) differ from what "
                                 "measuring them again gives")
    return f"measured again ({r.source}, seed {r.seed}): identical"


@dataclass(frozen=True)
class RefCheck:
    """What compare_act needs from torch's side of one observation set, computed once for every
    backend compared on it: the rows a range-guarded controller must refuse, and on the others
    the certified gate rounding bound and the sub-policy stage's action bound at torch's k."""

    refused: np.ndarray
    gf: GateForward
    bound: np.ndarray


def reference_check(deployed: PiecewiseLinearPolicy, reference: PiecewiseLinearPolicy, x: np.ndarray,
                    ref_k: np.ndarray) -> RefCheck:
    refused = deployed.out_of_range(x) if deployed.range_guard else np.zeros(len(x), bool)
    xk = x[~refused]
    return RefCheck(refused, gate_forward(reference, xk), action_bound(reference, xk, ref_k[~refused]))


def compare_act(stats: BackendStats, deployed: PiecewiseLinearPolicy, reference: PiecewiseLinearPolicy,
                x: np.ndarray, ref_k: np.ndarray, ref_actions: np.ndarray, backend: Policy, opts: VerifyOptions,
                where: dict[str, Any], quant: QuantCheck | None = None,
                ref: RefCheck | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compare ``backend.act`` with torch's on the observations ``x``. With the deployed
    controller's range guard on, the observations outside its ranges must be refused
    (fold_guarded) and the others agree with torch (fold). An int8 backend (``quant``) is
    judged by the quantisation bounds instead of float32's (QuantCheck). ``ref``: the
    reference_check of ``x``, when the caller shares it between backends. Returns the backend's
    (actions, k, logits)."""
    if ref is None:
        ref = reference_check(deployed, reference, x, ref_k)
    actions, k = backend.act(x)
    logits = backend.logits(x)
    refused = ref.refused
    if refused.any():
        fold_guarded(stats, refused, x, k, actions, deployed.safe_action, ERR_OUT_OF_RANGE, where)
    keep = ~refused
    xk = x[keep]
    gf = ref.gf if quant is None else quant.gate(reference, xk, ref.gf)
    bound = ref.bound
    if quant is not None:
        bound = bound + quant.action(reference, xk, ref_k[keep])
    fold(stats, gf, xk, ref_k[keep], ref_actions[keep], k[keep], actions[keep],
         opts.action_tol, where, own_logits=logits[keep], bound_scale=opts.bound_scale, action_bound=bound,
         policy=reference)
    return actions, k, logits


@dataclass
class QuantCheck:
    """How an int8 backend is judged against float torch (hcexport.quant.calibrate):

    * a flip is explained when torch's and the backend's choices are both admissible under the
      per-logit quantisation bound E_q of ``calibrate.error_bound`` (|z_q - z| <= E_q, exact
      integer arithmetic against the float64 logits z) plus the float32 rounding bound of
      torch's own logits (reference.gate_forward); every logit outside E_q is a bound
      violation, counted, and fails verify;
    * where k agrees, |delta action| <= --action-tol + reference.action_bound (torch's float32
      rounding) + ``calibrate.action_error_bound`` (the integer sub-policy stage: the exact
      pre-activation error, the exhaustively measured error of the tanh table, the float32
      edges), which is derived, not a tuned tolerance."""

    qp: QuantizedPolicy
    violations: int = 0
    steps: int = 0

    def gate(self, reference: PiecewiseLinearPolicy, x: np.ndarray, gf: GateForward | None = None) -> GateForward:
        """torch's float32 bound on ``x`` (``gf``: gate_forward(reference, x), if already computed)
        widened by the quantisation bound."""
        gf = gate_forward(reference, x) if gf is None else gf
        if not len(x):
            return gf
        c = qcal.error_bound(reference, self.qp, x)
        self.violations += c.violations
        self.steps += len(x)
        return GateForward(logits=gf.logits, error_bound=gf.error_bound + c.bound)

    def action(self, reference: PiecewiseLinearPolicy, x: np.ndarray, k: np.ndarray | int) -> np.ndarray:
        if not len(x):
            return np.zeros((0, reference.act_dim))
        kk = np.clip(np.broadcast_to(np.asarray(k, np.int64), (len(x),)), 0, reference.num_subpolicies - 1)
        return qcal.action_error_bound(reference, self.qp, x, kk)

    def to_json(self) -> dict[str, Any]:
        return {"bound_violations": self.violations, "steps_bounded": self.steps,
                "flip_rule": "admissible under calibrate.error_bound + the float32 rounding bound",
                "action_rule": "action_tol + reference.action_bound + calibrate.action_error_bound",
                "tanh_table_error": qcal.tanh_error()}


def quant_differences(a: QuantizedPolicy, b: QuantizedPolicy) -> list[str]:
    """Every tensor of ``b`` that is not ``a``'s, by name (empty if identical)."""
    out = []
    pairs: list[tuple[str, np.ndarray, np.ndarray]] = [
             ("obs_shift", a.obs_shift, b.obs_shift), ("coefficients", a.coefficients, b.coefficients),
             ("bias", a.bias, b.bias), ("pre_frac", np.asarray(a.pre_frac), np.asarray(b.pre_frac)),
             ("action_mid", a.action_mid, b.action_mid), ("action_scale", a.action_scale, b.action_scale),
             ("safe_action_q", a.safe_action_q, b.safe_action_q), ("tanh", a.tanh, b.tanh)]
    if len(a.layers) != len(b.layers):
        out.append(f"{len(b.layers)} gate layers, expected {len(a.layers)}")
    for i, (la, lb) in enumerate(zip(a.layers, b.layers)):
        for f in ("weight", "bias", "multiplier", "shift", "acc_scale", "out_scale"):
            pairs.append((f"gate layer {i} {f}", getattr(la, f), getattr(lb, f)))
    for name, x, y in pairs:
        if x.shape != y.shape or x.tobytes() != y.tobytes():
            where = ""
            if x.shape == y.shape and x.ndim and bool((x != y).any()):
                idx = tuple(int(v) for v in np.argwhere(x != y)[0])
                where = f" (first at {list(idx)}: {y[idx]!r}, calibration gives {x[idx]!r})"
            out.append(f"{name} differs{where}")
    return out


def check_calibration(path: Path, art: trusted.Trusted, model: Path) -> dict[str, Any]:
    """Calibrate again from the checkpoint's tensors (``art.policy``, already proven equal to them)
    with the seeds the artifact records; its integer tensors must be exactly what that gives."""
    assert art.quant is not None
    cal = art.quant.calibration
    seeds, draw = cal.get("episode_seeds"), cal.get("seed", 0)
    if not (isinstance(seeds, list) and 1 <= len(seeds) <= 20
            and all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in seeds)
            and isinstance(draw, int) and not isinstance(draw, bool) and 0 <= draw < 2**32):
        raise VerificationFailed(f"{path}: its calibration record names no valid task seeds "
                                 f"(expected up to 20 integers, as compile writes {list(CALIBRATION_SEEDS)})")
    t0 = time.perf_counter()
    again = calibrate_policy(art.policy, tuple(seeds), draw)
    diffs = quant_differences(again, art.quant)
    if diffs:
        raise VerificationFailed(f"{path}: its int8 tensors are not what calibrating {model.name} on task seeds "
                                 f"{seeds} gives: {diffs[0]}" + (f" ({len(diffs) - 1} more)" if len(diffs) > 1 else ""))
    return {"episode_seeds": seeds, "draw_seed": draw, "rounding": again.calibration["rounding"],
            "seconds": round(time.perf_counter() - t0, 3)}


def int8_identity(identity: BitIdentity, c: Policy, ref: QuantNumpyPolicy, phase: str, where: dict[str, Any],
                  x: np.ndarray, actions: np.ndarray | None = None, k: np.ndarray | None = None) -> None:
    """c-int8 against numpy-int8 on ``x``: the same k, action bits and integer logits (``actions``
    and ``k``: the C's own, from a closed loop; else NAME_act is called here)."""
    assert isinstance(c, QuantCPolicy)
    if actions is None or k is None:
        actions, k = c.act(x)
        lq: np.ndarray | None = c.logits_q(x)[0].view(np.float32)
        ref_lq: np.ndarray | None = ref.logits_q(x)[0].view(np.float32)
    else:
        lq = ref_lq = None
    ref_actions, ref_k = ref.act(x)
    identity.fold(phase, where, x, ref_k, ref_actions, k, np.asarray(actions, np.float32),
                  host_logits=ref_lq, logits=lq)


def _backends(names: tuple[str, ...], art: trusted.Trusted, workdir: Path,
              stack: contextlib.ExitStack) -> dict[str, Policy]:
    """Every backend but torch; each PIL board is closed by ``stack`` (no qemu outlives the run)."""
    made: dict[str, Policy] = {}
    for name in names:
        if name != "torch" and name not in made:
            made[name] = backend = trusted.make_backend(name, art, workdir)
            if isinstance(backend, PilPolicy):
                stack.callback(backend.close)
    return made


def verify_selftest(art: trusted.Trusted, others: dict[str, Policy], workdir: Path) -> dict | None:
    """The self-test verify runs on the host: a float artifact's NAME_selftest.h when "c" is
    checked; an int8 artifact's own NAME_selftest.h (the integer bits) when any C of it is
    (c, c-int8 or a board). trusted.run_selftest builds the checked bytes as they are when told
    the artifact is not quantised (else it builds the float C of its arrays)."""
    if art.quant is None:
        return trusted.run_selftest(art, workdir) if "c" in others else None
    if not any(n in ("c", "c-int8") or n.startswith(pil.PREFIX) for n in others):
        return None
    return {**trusted.run_selftest(dataclasses.replace(art, quant=None), workdir), "precision": "int8"}


def check_identical(identity: BitIdentity, backend: PilPolicy, phase: str, where: dict[str, Any], x: np.ndarray,
                    actions: np.ndarray, k: np.ndarray, logits: np.ndarray | None = None) -> None:
    """Fold a PIL backend's answers on ``x`` against the host C built from the same header."""
    host_actions, host_k = backend.host.act(x)
    identity.fold(phase, where, x, host_k, host_actions, k, actions,
                  host_logits=backend.host.logits(x) if logits is not None else None, logits=logits)


def c_tanh(art: trusted.Trusted) -> str:
    """The artifact's tanh ("builtin": hc_tanhf, the same bits everywhere; "libm": the C library's)."""
    c = json.loads(art.files[artifact.MANIFEST]).get("c") if artifact.MANIFEST in art.files else None
    return str(c.get("tanh", "builtin")) if isinstance(c, dict) else "builtin"


def pil_report(backend: PilPolicy, identity: BitIdentity, instructions: list[int], tanh: str) -> dict[str, Any]:
    """The PIL figures of one backend: board, tables CRC, instructions per step, bit-identity (required
    with the built-in tanh; with --tanh libm newlib's tanhf may differ from the host's by an ulp),
    wall time."""
    h = backend.hello
    ins = np.asarray(instructions, np.int64)
    wall = backend.timing.to_json()
    return {
        "board": backend.board.name, "core": backend.board.core, "transport": pil.TRANSPORT,
        "protocol": pil.PROTOCOL, "opt": pil.OPT,
        "host": "c-int8" if isinstance(backend.host, QuantCPolicy) else "c",
        "tables_crc32": {"computed": f"{h.tables_crc32:#010x}", "expected": f"{h.tables_crc32_expected:#010x}",
                         "ok": backend.tables_crc_ok},
        "instructions_per_step": {
            "what": f"emulated instructions of one hc_policy_act (QEMU -icount shift=0, counted by "
                    f"{backend.board.pil_timer_name}), "
                    "over the episodes' open- and closed-loop steps",
            "steps": int(len(ins)), "min": int(ins.min()) if len(ins) else None,
            "median": float(np.median(ins)) if len(ins) else None, "max": int(ins.max()) if len(ins) else None,
            "resolution": round(h.instructions_per_tick, 3)},
        "bit_identity": {"passed": identity.passed or tanh != "builtin", "required": tanh == "builtin",
                         "tanh": tanh, **identity.to_json()},
        "wall": wall,
    }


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


def check_options(opts: VerifyOptions) -> None:
    check_seeds(opts.seed, opts.episodes)
    unknown = [b for b in opts.backends if b not in BACKENDS and not b.startswith(pil.PREFIX)]
    if unknown:
        raise BadInput(f"unknown backend {unknown[0]!r}; expected some of {', '.join(BACKENDS)}, "
                       f"{pil.PREFIX}BOARD")
    for b in opts.backends:
        if b.startswith(pil.PREFIX):
            try:
                boards.board(pil.pil_board(b))
            except BadInput as e:
                raise BadInput(f"backend {b!r}: {e}") from None
            firmware_build.tool("arm-none-eabi-gcc")
            firmware_build.tool("qemu-system-arm")
    if not [b for b in opts.backends if b != "torch"]:
        raise BadInput("nothing to compare: torch is the reference; give at least one of numpy, onnx, c in --backends")
    if not 0 <= opts.action_tol < np.inf or not 0 <= opts.bound_scale < np.inf:
        raise BadInput("--action-tol and --bound-scale must be finite and >= 0")
    if opts.workers is not None and (isinstance(opts.workers, bool) or not isinstance(opts.workers, int)
                                     or opts.workers < 1):
        raise BadInput(f"workers is {opts.workers!r}, expected an integer >= 1")
    if opts.max_steps is not None and (isinstance(opts.max_steps, bool) or not isinstance(opts.max_steps, int)
                                       or opts.max_steps < 1):
        raise BadInput(f"--max-steps is {opts.max_steps!r}, expected an integer >= 1")


def _probe(stats: dict[str, BackendStats], forced: dict[str, BackendStats], pr: Probes,
           deployed: PiecewiseLinearPolicy, reference: PiecewiseLinearPolicy, torch_policy: Policy,
           backends: dict[str, Policy], opts: VerifyOptions, identity: dict[str, BitIdentity],
           quant: dict[str, QuantCheck]) -> list[int]:
    """Compare every backend with torch on every probe set, then with each sub-policy forced (and
    a PIL backend with the host C, into ``identity``). Torch's side of each set (its actions, the
    bound) is computed once and shared; each backend's stats fold the sets in the same order.
    Returns the sub-policies exercised: those that torch and every backend ran, forced, on at
    least one observation (act_subpolicy's code is the sub-policy on every row it ran)."""
    for set_name, x in pr.sets.items():
        if not len(x):
            continue
        ref_actions, ref_k = torch_policy.act(x)
        ref = reference_check(deployed, reference, x, ref_k)
        where: dict[str, Any] = {"probe_set": set_name}
        for name, backend in backends.items():
            actions, k, logits = compare_act(stats[name], deployed, reference, x, ref_k, ref_actions, backend, opts,
                                             where, quant.get(name), ref)
            if name in identity and isinstance(backend, PilPolicy):
                check_identical(identity[name], backend, "probes", where, x, actions, k, logits)
    x = pr.forced
    gf = gate_forward(reference, x)
    exercised = []
    for j in range(reference.num_subpolicies):
        ref_actions, ref_k = torch_policy.act_subpolicy(j, x)
        ref_bound = action_bound(reference, x, ref_k)
        ran = bool(np.any(np.asarray(ref_k) == j))
        for name, backend in backends.items():
            actions, k = backend.act_subpolicy(j, x)
            ran = ran and bool(np.any(np.asarray(k) == j))
            q = quant.get(name)
            bound = ref_bound if q is None else ref_bound + q.action(reference, x, j)
            fold(forced[name], gf, x, ref_k, ref_actions, k, actions, opts.action_tol, {"forced_subpolicy": j},
                 action_bound=bound)
            if name in identity and isinstance(backend, PilPolicy):
                host_actions, host_k = backend.host.act_subpolicy(j, x)
                identity[name].fold("forced", {"forced_subpolicy": j}, x, host_k, host_actions, k, actions)
        if ran:
            exercised.append(j)
    return exercised


@dataclass(frozen=True)
class SeedEpisodes:
    """The episodes of one task seed that need no process of their own: torch's open-loop episode
    and the closed-loop episode of every backend in ``backends`` (a PIL board talks to one qemu,
    so its episodes stay in the process that started it). They are stepped in one loaded
    environment (sim.rollout.rollouts: each the episode a fresh one gives)."""

    env: str
    keys: tuple[str, ...]
    max_steps: int | None
    torch_policy: Policy
    backends: dict[str, Policy]

    def __call__(self, seed: int) -> tuple[Episode, dict[str, Episode]]:
        acts = [single(self.torch_policy), *(single(b) for b in self.backends.values())]
        ref, *own = rollouts(self.env, seed, acts, self.keys, self.max_steps)
        return ref, dict(zip(self.backends, own))


def workers(opts: VerifyOptions) -> int:
    """How many processes run the episodes: ``opts.workers``, else one per core this process may use."""
    return opts.workers if opts.workers is not None else available_cores()


@dataclass
class VerifyResult:
    report: dict[str, Any]
    """The JSON report; ``passed`` is the verdict."""
    episodes: dict[str, list[Episode]]
    """Every episode, by backend ("torch": the open-loop reference; the others: their own closed loop)."""

    @property
    def passed(self) -> bool:
        """The verdict (``report["passed"]``)."""
        return bool(self.report["passed"])

    def summary(self) -> str:
        """What failed, in one line (``failure_summary``); "" when it passed."""
        return "" if self.passed else failure_summary(self.report)


def run(opts: VerifyOptions, progress: Callable[[int, int], None] | None = None) -> VerifyResult:
    """Run the checks and the episodes (numpy's BLAS on one thread meanwhile: parallel.one_blas_thread)."""
    check_options(opts)
    with one_blas_thread():
        return _run(opts, progress)


def _run(opts: VerifyOptions, progress: Callable[[int, int], None] | None) -> VerifyResult:
    envs.resolve(opts.env)
    model = Path(opts.model) if opts.model else default_model(opts.env)
    ckpt = checkpoint.load(model)
    _check_model_matches(ckpt, opts.env)
    reference = checkpoint.to_policy(ckpt)
    # A tree-gated checkpoint's torch actor is the neural policy it was distilled from; its
    # reference is the numpy tree (float32 comparisons: every backend must agree exactly).
    torch_policy: Policy = TorchPolicy(ckpt) if reference.tree is None else NumpyPolicy(reference)
    keys = ckpt.task.observation_keys
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 3)
        clock = now

    with tempfile.TemporaryDirectory(prefix="hcexport-verify-") as tmp, contextlib.ExitStack() as boards_open:
        wants_int8 = any(b in INT8_BACKENDS for b in opts.backends)
        art = (open_artifact(opts.artifact, ckpt, reference, int8=True) if wants_int8
               else open_artifact(opts.artifact, ckpt, reference))
        ranges_check = check_contract(opts.artifact or Path("the compiled policy"), reference, art.policy)
        lap("artifact_check")
        recalibration = None
        if art.quant is not None and opts.artifact is not None:
            recalibration = check_calibration(Path(opts.artifact), art, model)
            lap("recalibration")
        others = _backends(tuple(opts.backends), art, Path(tmp), boards_open)
        pils = {name: b for name, b in others.items() if isinstance(b, PilPolicy)}
        identity = {name: BitIdentity() for name in pils}
        quant = {name: QuantCheck(art.quant) for name in others
                 if (name in INT8_BACKENDS or name in pils) and art.quant is not None}
        c_int8 = others.get("c-int8")
        q_ref = QuantNumpyPolicy(art.quant) if c_int8 is not None and art.quant is not None else None
        q_identity = BitIdentity()
        lap("build")
        pooled = {name: b for name, b in others.items() if not isinstance(b, PilPolicy)}
        job = SeedEpisodes(opts.env, keys, opts.max_steps, torch_policy, pooled)
        seeds = [opts.seed + e for e in range(opts.episodes)]
        with forked(job, seeds, workers(opts), lambda s: f"the episodes of task seed {s}") as pending:
            # with workers, the episodes run while the self-test and the reachability verdicts are computed here
            selftest = verify_selftest(art, others, Path(tmp))
            lap("selftest")
            witnesses = reachability(reference)
            lap("reachability")
            stats = {name: BackendStats() for name in others}
            ref_returns: list[float] = []
            episodes: dict[str, list[Episode]] = {"torch": []}
            for e, (ref, closed) in enumerate(pending):
                seed = opts.seed + e
                ref_returns.append(ref.ret)
                episodes["torch"].append(ref)
                shared = reference_check(art.policy, reference, ref.obs, ref.k)
                for name, backend in others.items():  # one batched call per episode
                    actions, k, logits = compare_act(stats[name], art.policy, reference, ref.obs, ref.k, ref.actions,
                                                     backend, opts, {"episode": e}, quant.get(name), shared)
                    own = closed[name] if name in closed else rollout(opts.env, seed, single(backend), keys,
                                                                      opts.max_steps)
                    if backend is c_int8 and q_ref is not None:
                        int8_identity(q_identity, backend, q_ref, "open_loop", {"episode": e}, ref.obs)
                        int8_identity(q_identity, backend, q_ref, "closed_loop", {"episode": e}, own.obs,
                                      own.actions, own.k)
                    if isinstance(backend, PilPolicy):
                        check_identical(identity[name], backend, "open_loop", {"episode": e}, ref.obs, actions, k,
                                        logits)
                        check_identical(identity[name], backend, "closed_loop", {"episode": e}, own.obs,
                                        own.actions.astype(np.float32), own.k)
                    episodes.setdefault(name, []).append(own)
                    stats[name].returns.append(own.ret)
                    stats[name].nonfinite_actions += int((~np.isfinite(own.actions).all(axis=1)).sum())
                    stats[name].first_divergence.append(first_divergence(ref, own, reference))
                if progress:
                    progress(e + 1, opts.episodes)
        lap("episodes")
        instructions = {name: list(b.step_instructions) for name, b in pils.items()}
        visited_obs = np.concatenate([ep.obs for ep in episodes["torch"]])
        pr = probes(reference, visited_obs, seed=opts.seed, witnesses=witnesses)
        probe_stats = {name: BackendStats() for name in others}
        forced_stats = {name: BackendStats() for name in others}
        exercised = _probe(probe_stats, forced_stats, pr, art.policy, reference, torch_policy, others, opts, identity,
                           quant)
        if c_int8 is not None and q_ref is not None:
            for set_name, x in pr.sets.items():
                if len(x):
                    int8_identity(q_identity, c_int8, q_ref, "probes", {"probe_set": set_name}, x)
            for j in range(reference.num_subpolicies):
                a, kk = c_int8.act_subpolicy(j, pr.forced)
                ra, rk = q_ref.act_subpolicy(j, pr.forced)
                q_identity.fold("forced", {"forced_subpolicy": j}, pr.forced, rk, ra, kk, a)
        at_witness = _at_witnesses(witnesses, torch_policy, others)
        lap("probes")
        pil_reports = {name: pil_report(b, identity[name], instructions[name], c_tanh(art)) for name, b in pils.items()}
    visited = sorted({int(k) for ep in episodes["torch"] for k in ep.k})
    chosen = sorted(set(visited).union(*pr.chosen.values()))
    backends = {}
    for name, s in stats.items():
        ok = s.passed(opts.action_tol) and probe_stats[name].passed(opts.action_tol) \
            and forced_stats[name].passed(opts.action_tol)
        backends[name] = {"passed": ok, **s.to_json(), "probe": probe_stats[name].to_json(open_loop_only=True),
                          "forced": forced_stats[name].to_json(open_loop_only=True)}
        if name in pil_reports:
            p = pil_reports[name]
            backends[name]["pil"] = p
            backends[name]["passed"] = ok and p["bit_identity"]["passed"] and p["tables_crc32"]["ok"]
        if name in quant:
            backends[name]["quant"] = quant[name].to_json()
            backends[name]["passed"] = backends[name]["passed"] and quant[name].violations == 0
        if name == "c-int8" and q_ref is not None:
            backends[name]["bit_identity"] = {"reference": "numpy-int8", "passed": q_identity.passed,
                                              **q_identity.to_json()}
            backends[name]["passed"] = backends[name]["passed"] and q_identity.passed
        if not _witnesses_ok(at_witness[name]):
            backends[name]["passed"] = False
    selftest_ok = selftest is None or selftest["failed"] == 0
    report = {
        "passed": all(b["passed"] for b in backends.values()) and selftest_ok and _witnesses_ok(at_witness["torch"]),
        "env": opts.env,
        "model": str(model),
        "model_sha256": ckpt.sha256,
        "artifact": str(opts.artifact) if opts.artifact else None,
        "artifact_check": {
            "files": sorted(art.files),
            "compiled_in_memory": opts.artifact is None,
            "sensor_contract": ("none (not a task hcexport derives one for)" if art.policy.sensors is None
                                else f"derived from {art.policy.sensors.derived_from}: identical"),
            "training_ranges": ranges_check,
            "range_guard": "safe" if art.policy.range_guard else "off",
            "precision": art.quant.precision if art.quant is not None else "float32",
            "recalibration": recalibration,
        },
        "selftest": selftest,
        "episodes": opts.episodes,
        "num_subpolicies": reference.num_subpolicies,
        "action_names": list(reference.action_names),
        "seeds": list(range(opts.seed, opts.seed + opts.episodes)),
        "steps": int(sum(len(ep.k) for ep in episodes["torch"])),
        "action_tol": opts.action_tol,
        "bound_scale": opts.bound_scale,
        "reference_returns": ref_returns,
        "subpolicies_visited": visited,
        "coverage": {
            "num_subpolicies": reference.num_subpolicies,
            "visited_in_episodes": visited,
            "chosen_on_probes": sorted(set().union(*pr.chosen.values())),
            "chosen_on_physical_probes": (None if pr.chosen_in_domain is None
                                          else sorted(set().union(*pr.chosen_in_domain.values()))),
            "chosen": chosen,
            "forced": exercised,
            "exercised": len(exercised),
            "probes": pr.to_json(),
        },
        "backends": backends,
        "reference_backend": "torch" if reference.tree is None else "numpy",
        "reachability": {**witnesses.to_json(), "backends": at_witness},
        "seconds": seconds,
    }
    if reference.tree is not None:
        from hcexport.analysis.fidelity import fidelity_record

        report["gate"] = "tree"
        report["fidelity"] = fidelity_record(reference, visited_obs)
    return VerifyResult(report, episodes)


def _at_witnesses(w: Witnesses, torch_policy: Policy, others: dict[str, Policy]) -> dict[str, dict[str, Any]]:
    """Every backend's choice at each reachable sub-policy's witness. Required of torch and every
    float32 backend (the witness is certified against float32 rounding in any order: choosing
    otherwise is a fault, whatever --bound-scale says); counted, not required, for int8 ones."""
    out = {}
    for name, backend in {"torch": torch_policy, **others}.items():
        k = backend.act(w.x)[1] if len(w.k) else np.zeros(0, np.int64)
        int8 = name in INT8_BACKENDS or (isinstance(backend, PilPolicy) and isinstance(backend.host, QuantCPolicy))
        out[name] = {"required": not int8, **check_witnesses(w, k)}
    return out


def _witnesses_ok(at: dict[str, Any]) -> bool:
    return not at["required"] or at["chosen"] == at["witnesses"]


def _where(f: dict[str, Any]) -> str:
    if "episode" in f:
        return f"episode {f['episode']} step {f['step']}"
    if "probe_set" in f:
        return f"{f['probe_set']} probe observation {f['step']}"
    return f"sub-policy {f['forced_subpolicy']} forced (act_subpolicy), observation {f['step']}"


def failure_summary(report: dict[str, Any]) -> str:
    """One line naming the first failing backend, episode, step and values."""
    st = report.get("selftest")
    if st and st["failed"]:
        return (f"{st['header']} failed {st['failed']} of {st['vectors']} vectors (first: vector "
                f"{st['first_failure']})")
    ref = report.get("reference_backend", "torch")
    for name, at in report.get("reachability", {}).get("backends", {}).items():
        if not _witnesses_ok(at):
            m = at["first_miss"]
            return (f"{name} chose sub-policy {m['backend_subpolicy']} at the witness of sub-policy {m['subpolicy']} "
                    f"({at['witnesses'] - at['chosen']} of {at['witnesses']} witnesses missed), where every float32 "
                    f"backend must choose {m['subpolicy']} (hcexport.analysis.reach: its margin exceeds the certified "
                    "rounding bound); observation "
                    f"{np.array2string(np.array(m['observation']), precision=9, max_line_width=10**6)}")
    for name, b in report["backends"].items():
        if "pil" in b and not b["pil"]["bit_identity"]["passed"]:
            return pil_summary(name, b["pil"])
        if "bit_identity" in b and not b["bit_identity"]["passed"]:
            bi = b["bit_identity"]
            d = bi["first_difference"]
            return (f"{name} is not bit-identical to numpy-int8 on {bi['steps'] - bi['identical']} of {bi['steps']} "
                    f"calls; first at {d['phase']} {_where(d)}: "
                    f"sub-policy numpy-int8 {d['host_c_subpolicy']} vs {name} {d['backend_subpolicy']}, "
                    f"action[{d['action_index']}] numpy-int8 {d['host_c_bits']} vs {name} {d['backend_bits']}")
        if "quant" in b and b["quant"]["bound_violations"]:
            return (f"{name}: {b['quant']['bound_violations']} integer logits lie outside the quantisation bound "
                    "(calibrate.error_bound)")
        if "pil" in b and not b["pil"]["tables_crc32"]["ok"]:
            c = b["pil"]["tables_crc32"]
            return (f"{name}: the firmware's tables CRC-32 is {c['computed']}, the header's "
                    f"{c['expected']}: its tables are not the ones generated")
        f = b["first_failure"] or b["probe"]["first_failure"] or b["forced"]["first_failure"]
        if f:
            d = f["first_differing_action"]
            return (f"{name} failed at {_where(f)}: {f['reason']}; sub-policy "
                    f"{ref} {f['reference_subpolicy']} vs {name} {f['backend_subpolicy']} (margin {f['margin']:.3g}, "
                    f"bound {f['bound']:.3g}); action[{d['index']}] {ref} {d['reference']:.9g} vs {name} {d['backend']:.9g};"
                    f" observation {np.array2string(np.array(f['observation']), precision=6, max_line_width=10**6)}")
        if b["nonfinite_actions"]:
            return f"{name} produced {b['nonfinite_actions']} non-finite action(s) in closed loop"
    return "passed"


def pil_summary(name: str, p: dict[str, Any]) -> str:
    """One line naming the first step where a PIL backend differs from the host C."""
    bi = p["bit_identity"]
    d = bi["first_difference"]
    where = ({"open_loop": "open loop", "closed_loop": "closed loop"}.get(d["phase"], d["phase"]) + " " +
             _where(d)) if "episode" in d else _where(d)
    crc = p["tables_crc32"]
    bad = bi["steps"] - bi["identical"]
    host, the_host = ("c-int8", "c-int8 (the host's int8 C)") if p.get("host") == "c-int8" else ("host C", "the host C")
    return (f"{name} is not bit-identical to {the_host} built from the same header on {bad} of {bi['steps']} calls "
            f"(episode steps, probes, forced sub-policies); first at {where}: sub-policy {host} "
            f"{d['host_c_subpolicy']} vs {name} {d['backend_subpolicy']}, action[{d['action_index']}] {host} "
            f"{d['host_c_action']:.9g} ({d['host_c_bits']}) vs {name} {d['backend_action']:.9g} ({d['backend_bits']})"
            + ("" if crc["ok"] else f"; its tables CRC-32 is {crc['computed']}, the header's {crc['expected']}"))
