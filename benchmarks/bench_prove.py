"""How long `hcexport prove`'s verdicts take, next to a MILP over the same domain.

    .venv/bin/python benchmarks/bench_prove.py [--repeats 3] [--milp-limit 120]

For each bundled controller: the reachability verdicts over its training box with its cos/sin
circles (analysis.reach.decide, the time per verdict and how it was decided), repeated. Then,
as the baseline the issue's study measured, every verdict the branch and bound had to prove is
posed to HiGHS as one big-M MILP over the whole domain (each circle bounded by its outer
16-gon), with a time limit: the ratio is how much faster input splitting decides it. Last, the
certified noise radii of visited states per second, with the attack and MILP radii of a few of
them (how tight the certified bound is).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
os.environ.setdefault("MUJOCO_GL", "disable")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--milp-limit", type=float, default=120.0)
    args = ap.parse_args()

    from hcexport.analysis import bounds, milp, radii, reach
    from hcexport.analysis import domain as dm
    from hcexport.backends import NumpyPolicy
    from hcexport.sim import contract
    from hcexport.sim.rollout import rollout, single
    from hcexport.trusted import open_source

    for name in ("cartpole_swingup_hc8", "walker_walk_hc8"):
        policy = open_source(REPO / "examples" / f"{name}.pt").policy
        domain = dm.training_domain(policy, contract.circles(policy.env))
        print(f"== {name}: {domain.n} features, {len(domain.circles)} cos/sin pairs, {domain.n_params} parameters")
        times = []
        result = None
        for _ in range(args.repeats):
            t = time.perf_counter()
            result = reach.decide(policy, domain, time_limit=600.0)
            times.append(time.perf_counter() - t)
        assert result is not None
        print(f"  all {len(result.verdicts)} verdicts: {' / '.join(f'{s:.2f}' for s in times)} s "
              f"(median {np.median(times):.2f} s); delta {result.delta:.4g}")
        for v in result.verdicts:
            print(f"  k={v.k}: {v.verdict:<13} {v.method:<16} {v.seconds:7.3f} s  regions {v.regions}")
        for v in result.verdicts:
            if v.method != "branch-and-bound":
                continue
            region, _ = dm.relax(domain, *domain.root())
            t = time.perf_counter()
            sol = milp.margin_at_least(milp.encode(bounds.Gate.of(policy), region), v.k, -result.delta, args.milp_limit)
            s = time.perf_counter() - t
            print(f"  baseline, k={v.k} as one MILP (HiGHS, limit {args.milp_limit:g} s): {sol.status} in {s:.1f} s; "
                  f"branch and bound {v.seconds:.3f} s, ratio {s / v.seconds:.0f}x"
                  + (" (at least: the MILP hit its limit)" if sol.status == "unknown" else ""))
        obs = rollout(policy.env, 0, single(NumpyPolicy(policy)), policy.observation_keys).obs
        widths = radii.training_widths(policy)
        t = time.perf_counter()
        r = radii.certified_radii(policy, obs, widths)
        s = time.perf_counter() - t
        print(f"  certified radii: {len(obs)} visited states in {s:.1f} s ({1e3 * s / len(obs):.2f} ms each); {r.summary()}")
        gate = bounds.Gate.of(policy)
        for i in np.random.default_rng(0).choice(len(obs), 3, replace=False):
            up = radii.attack_radius(gate, obs[i].astype(np.float64), int(r.k[i]), widths)
            t = time.perf_counter()
            status, exact = milp.exact_radius(gate, obs[i].astype(np.float64), int(r.k[i]), widths,
                                              radii.R_MAX if up is None else up, 60.0)
            print(f"    step {i}: certified {r.radius[i]:.4g}, MILP {status} {exact} ({time.perf_counter() - t:.1f} s), "
                  f"attack {up}")


if __name__ == "__main__":
    main()
