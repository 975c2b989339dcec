"""Record training ranges, measured from episodes, into a checkpoint that has none.

    .venv/bin/python scripts/record_ranges.py examples/cartpole_swingup_hc8.pt --episodes 20

The two bundled checkpoints were trained before the trainer recorded the ranges of its replay
buffer, and their buffers are gone. This runs the controller in its task (hcexport.sim.ranges:
the first half of the episodes deterministic, the others with action noise), and writes the
ranges into the checkpoint as training.observation_ranges with source "episodes:N"; nothing
else in the checkpoint changes. hcexport verify can measure them again and compare.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hcexport.formats import checkpoint
from hcexport.sim import ranges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="first task seed (and the action noise's seed)")
    ap.add_argument("-o", "--output", type=Path, help="where to write it (default: in place)")
    args = ap.parse_args()
    policy = checkpoint.to_policy(checkpoint.load(args.checkpoint))
    measured = ranges.measure(policy, args.episodes, seed=args.seed)
    checkpoint.with_ranges(args.checkpoint, measured, args.output or args.checkpoint)
    print(f"{args.output or args.checkpoint}: ranges of {measured.count} observations ({measured.source}, "
          f"seed {measured.seed}) recorded")
    for i, name in enumerate(policy.feature_names):
        print(f"  [{i}] {name}: [{float(measured.min[i]):.6g}, {float(measured.max[i]):.6g}], 0.1%..99.9% "
              f"[{float(measured.p0_1[i]):.6g}, {float(measured.p99_9[i]):.6g}]")


if __name__ == "__main__":
    main()
