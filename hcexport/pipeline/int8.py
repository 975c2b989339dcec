"""The int8 recipe: ``compile --precision int8`` calibrates the integer controller here, and
verify calibrates it again (``calibrate_policy``) and requires the same integers.

``calibrate_policy`` calibrates the integer controller (hcexport.quant.calibrate) on the training
ranges and the visited states of deterministic float episodes on task seeds 1000-1004
(CALIBRATION_SEEDS, which verify runs again); ``quant_report`` reports its agreement with the
float policy on held-out sets: the visited states of the float controller's episodes on task seeds
0-4, 4,000 uniform draws inside the training ranges (seed 1) and 1,000 points bisected onto
sub-policy boundaries between those draws, every flip against the quantisation bound; and
``return_record`` the closed-loop return it keeps: the float controller and numpy-int8 (which
NAME_act matches bit for bit) each drive deterministic episodes on task seeds 0-9 (RETURN_SEEDS,
issue 12's walker figure). That summary is written into NAME.h's comment and the manifest, with the
command that measured it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hcexport.backends import NumpyPolicy, QuantNumpyPolicy
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant import calibrate as qcal
from hcexport.quant.scheme import QuantizedPolicy

# dm_control and MuJoCo (hcexport.sim.envs, .rollout), the probes and the reachability analysis are
# imported where they run, not here: compiling a float32 checkpoint imports this module and needs
# none of them.

CALIBRATION_SEEDS = tuple(range(1000, 1005))
"""Task seeds of the deterministic float episodes whose visited states calibration uses."""
REPORT_SEEDS = tuple(range(5))
"""Task seeds of the held-out episodes compile's agreement report uses."""
REPORT_RANDOM, REPORT_BOUNDARY, REPORT_SEED = 4000, 1000, 1
RETURN_SEEDS = tuple(range(10))
"""Task seeds of the closed-loop episodes whose returns the header states (issue 12's figure)."""


def visited_states(policy: PiecewiseLinearPolicy, seeds: tuple[int, ...]) -> np.ndarray:
    """float32 [N, n]: the observations of the float controller's deterministic episodes."""
    from hcexport.sim.rollout import rollout, single

    act = single(NumpyPolicy(policy))
    return np.concatenate([rollout(policy.env, s, act, policy.observation_keys).obs for s in seeds])


def calibrate_policy(policy: PiecewiseLinearPolicy, seeds: tuple[int, ...] = CALIBRATION_SEEDS,
                     draw_seed: int = 0) -> QuantizedPolicy:
    """The integer controller of ``policy`` (hcexport.quant.calibrate.calibrate on the training ranges
    and the visited states of the episodes on task ``seeds``): deterministic, so verify runs it
    again and requires the same integers."""
    from hcexport.sim import envs

    policy.need_ranges("--precision int8 (calibration)")
    if policy.env not in envs.TASKS:
        raise BadInput(f"--precision int8 calibrates on episodes of the task, and {policy.env[:40]!r} is not a task "
                       "hcexport offers")
    qp = qcal.calibrate(policy, visited_states(policy, seeds), seed=draw_seed)
    return dataclasses.replace(qp, calibration={**qp.calibration, "episode_seeds": list(seeds)})


def return_record(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy,
                  seeds: tuple[int, ...] = RETURN_SEEDS) -> dict:
    """The closed-loop return the integer controller keeps: deterministic episodes on task
    ``seeds``, the float controller (numpy) and the integer one (numpy-int8, which NAME_act
    matches bit for bit, as verify checks) each driving its own."""
    from hcexport.sim.rollout import rollout, single

    f = [rollout(policy.env, s, single(NumpyPolicy(policy)), policy.observation_keys).ret for s in seeds]
    q = [rollout(policy.env, s, single(QuantNumpyPolicy(qp)), policy.observation_keys).ret for s in seeds]
    consecutive = seeds == tuple(range(seeds[0], seeds[-1] + 1))
    where = f"task seeds {seeds[0]}-{seeds[-1]}" if consecutive else f"task seeds {list(seeds)}"
    kept = sum(q) / sum(f) if sum(f) else float("nan")
    return {"return_kept": (f"{100 * kept:.2f}% of the float controller's closed-loop return (int8 {sum(q) / len(q):.1f} "
                            f"vs float {sum(f) / len(f):.1f} per episode, {where}; int8 as numpy-int8, bit-identical "
                            "to NAME_act)"),
            "return_per_seed": "int8/float " + " ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(q, f))}


def quant_report(policy: PiecewiseLinearPolicy, qp: QuantizedPolicy) -> qcal.QuantReport:
    """Agreement with the float policy on held-out visited, random-in-range and boundary sets."""
    from hcexport.analysis.probes import boundary_pairs

    r = policy.need_ranges("the int8 report")
    rng = np.random.default_rng(REPORT_SEED)
    lo, hi = r.min.astype(np.float64), r.max.astype(np.float64)
    random = (lo + rng.random((REPORT_RANDOM, policy.obs_dim)) * (hi - lo)).astype(np.float32)
    k_random = qcal.float_forward(policy, random)[1][-1].argmax(axis=1)
    boundary = boundary_pairs(policy, random.astype(np.float64), k_random, REPORT_BOUNDARY, rng)
    sets = {"visited": visited_states(policy, REPORT_SEEDS), "random": random, "boundary": boundary}
    witnesses = reachability_witnesses(policy)
    if len(witnesses):
        sets["witnesses"] = witnesses
    return qcal.report(policy, qp, sets)


WITNESS_TIME_LIMIT = 20.0
"""Seconds compile gives the reachability verdicts whose witnesses join the int8 report."""


def reachability_witnesses(policy: PiecewiseLinearPolicy) -> np.ndarray:
    """float32 [W, n]: one certified witness per sub-policy proven reachable over the training box
    (analysis.reach, as `hcexport prove` finds them), where the float gate must choose it."""
    from hcexport.analysis import reach
    from hcexport.pipeline.reachability import task_domain

    return reach.decide(policy, task_domain(policy), WITNESS_TIME_LIMIT).witnesses()


def report_record(rep: qcal.QuantReport, command: str) -> dict:
    """The report's summary as the manifest and NAME.h's comment keep it."""
    seeds = f"task seeds {REPORT_SEEDS[0]}-{REPORT_SEEDS[-1]}"
    what = {"visited": f"visited states of the float controller, {seeds}, held out",
            "random": f"uniform in the training ranges, seed {REPORT_SEED}", "boundary": "on sub-policy boundaries",
            "witnesses": "one witness per sub-policy proven reachable (hcexport prove)"}
    out: dict = {}
    for s in rep.sets:
        out[f"agreement_{s.name}"] = (f"{100 * s.agreement:.2f}% same k as float of {s.count} "
                                      f"({what.get(s.name, s.name)}); flips {s.flips}, explained by the bound "
                                      f"{s.flips - s.unexplained}; max action error {s.max_action_error:.3g}")
    out["measured_by"] = command
    return out
