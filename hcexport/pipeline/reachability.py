"""The one reachability recipe over a task's training domain: the training box with the task's
cos/sin pairs on the unit circle (``task_domain``; the pairs are the simulator's fact,
hcexport.sim.contract.circles), decided by hcexport.analysis.reach, or exactly by
hcexport.analysis.tree_reach for a tree gate (``decide``). compile's int8 report takes its
witnesses, verify requires every backend to choose each witness's sub-policy (``reachability``),
prove and explain report the verdicts. Each caller keeps its own time limit.
"""

from __future__ import annotations

import time

import numpy as np

from hcexport.analysis.domain import Domain, training_domain
from hcexport.analysis.probes import REACH_TIME_LIMIT, Witnesses
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy

# The simulator (hcexport.sim.contract, .envs) and the reachability search (analysis.reach,
# tree_reach) are imported where they run: compile imports this module without needing either.

def circles(policy: PiecewiseLinearPolicy) -> tuple[tuple[int, int], ...]:
    """The task's cos/sin feature pairs, or none for a task hcexport does not offer."""
    from hcexport.sim import contract, envs

    return contract.circles(policy.env) if policy.env in envs.TASKS else ()


def task_domain(policy: PiecewiseLinearPolicy) -> Domain:
    """The training box of ``policy``, each of its task's cos/sin pairs on the unit circle."""
    return training_domain(policy, circles(policy))


def decide(policy: PiecewiseLinearPolicy, domain: Domain, time_limit: float):
    """The reachability verdict of every sub-policy over ``domain``: reach.decide within
    ``time_limit`` seconds, or tree_reach's exact leaf boxes for a tree gate."""
    from hcexport.analysis import reach, tree_reach

    return reach.decide(policy, domain, time_limit=time_limit) if policy.tree is None else \
        tree_reach.decide(policy, domain)[0]


def reachability(policy: PiecewiseLinearPolicy, time_limit: float = REACH_TIME_LIMIT) -> Witnesses:
    """reach.decide over the policy's training domain; without ranges, or for a task hcexport
    does not offer (no cos/sin pairs to find), no verdicts and the reason."""
    from hcexport.analysis import reach
    from hcexport.sim import envs

    if policy.env not in envs.TASKS:
        return Witnesses(time_limit=time_limit, skipped=f"{policy.env!r} is not a task hcexport offers, so its "
                         "cos/sin pairs are unknown")
    try:
        policy.need_ranges("a reachability witness")
        envs.check_contract(policy.env, policy.obs_dim, policy.act_dim, policy.observation_keys)
    except BadInput as e:
        return Witnesses(time_limit=time_limit, skipped=str(e))
    t0 = time.perf_counter()
    domain = task_domain(policy)
    r = decide(policy, domain, time_limit)
    n = policy.obs_dim
    reachable = [v for v in r.verdicts if v.verdict == "reachable" and v.witness is not None]
    x = np.array([v.witness for v in reachable], np.float32).reshape(-1, n)
    k = np.array([v.k for v in reachable], np.int64)
    # the certificate again, here: a witness the rounding bound does not certify is not required
    ok = np.array([bool(reach.certified(policy, xi[None], int(ki))[0]) for xi, ki in zip(x, k)], bool)
    ties = np.array([v.witness for v in r.verdicts if v.verdict == "boundary-only" and v.witness is not None],
                    np.float32).reshape(-1, n)
    return Witnesses(r.verdicts, x[ok], k[ok], ties, time.perf_counter() - t0, time_limit, r.delta, domain.source,
                     domain.relaxation(), space=domain)
