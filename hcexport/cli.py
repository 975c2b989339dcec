"""Command line: parse arguments, call the library, map errors to exit codes. Nothing else.

Exit codes: 0 ok, 1 failure (a failed export or verification), 2 usage error or bad input.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

from hcexport import __version__
from hcexport.errors import HcexportError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _ints(text: str) -> list[int]:
    try:
        return [int(w) for w in text.split(",") if w.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _cmd_train(args: argparse.Namespace) -> int:
    from hcexport.train import TrainConfig, train

    cfg = TrainConfig(env=args.env, subpolicies=args.subpolicies, steps=args.steps, seed=args.seed)
    for name in ("gate_hidden", "critic_hidden", "logstd_hidden"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    for name in ("batch_size", "lr", "eval_every", "eval_episodes", "seed_steps", "lambda_assig",
                 "temperature", "gate_weight_decay", "threads"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    command = "hcexport " + shlex.join(args.argv)
    row = train(cfg, Path(args.output), command=command, show_progress=not args.quiet)
    print(f"wrote {args.output}: final mean return {row['mean_return']:.1f} over {len(row['returns'])} episodes "
          f"(task seeds {row['seeds'][0]}-{row['seeds'][-1]}), usage {row['subpolicy_usage']}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import numpy as np

    from hcexport import checkpoint
    from hcexport.train import evaluate

    ckpt = checkpoint.load(args.model)
    actor = checkpoint.build_actor(ckpt)
    env = args.env or ckpt.task.env
    returns, counts = evaluate(actor, env, list(range(args.seed, args.seed + args.episodes)), ckpt.task.observation_keys)
    print(f"{env}: mean return {np.mean(returns):.1f} ± {np.std(returns):.1f} over {len(returns)} episodes "
          f"(task seeds {args.seed}-{args.seed + args.episodes - 1}); sub-policy usage {counts.tolist()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hcexport", description="Train, compile, verify and explain HyperCombinator controllers.")
    p.add_argument("--version", action="version", version=f"hcexport {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    t = sub.add_parser("train", help="train an HC actor with SAC on a dm_control task")
    t.add_argument("--env", default="cartpole_swingup", help="dm_control task, domain_task")
    t.add_argument("--subpolicies", type=int, default=8, help="d_G, the number of linear sub-policies")
    t.add_argument("--steps", type=int, default=100_000, help="environment steps")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("-o", "--output", required=True, help="checkpoint to write (logs go beside it)")
    t.add_argument("--gate-hidden", type=_ints, help="Gumbel MLP widths, e.g. 64,64")
    t.add_argument("--critic-hidden", type=_ints)
    t.add_argument("--logstd-hidden", type=_ints)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--eval-every", type=int)
    t.add_argument("--eval-episodes", type=int)
    t.add_argument("--seed-steps", type=int)
    t.add_argument("--lambda-assig", type=float)
    t.add_argument("--temperature", type=float)
    t.add_argument("--gate-weight-decay", type=float)
    t.add_argument("--threads", type=int)
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("evaluate", help="deterministic returns of a checkpoint in its task")
    e.add_argument("model")
    e.add_argument("--env", help="task (default: the checkpoint's)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seed", type=int, default=0, help="first task seed")
    e.set_defaults(func=_cmd_evaluate)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    args.argv = argv
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except HcexportError as e:
        print(f"hcexport {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"hcexport {args.command}: interrupted", file=sys.stderr)
        return 1
