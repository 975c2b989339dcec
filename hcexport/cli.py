"""Command line: parse arguments, call the library, map errors to exit codes. Nothing else.

Exit codes: 0 ok, 1 failure (a failed export or verification), 2 usage error or bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from hcexport import __version__
from hcexport.errors import HcexportError
from hcexport.learn.config import TrainConfig, field_docs
from hcexport.provenance import shareable_command
from hcexport.targets.firmware.boards import BOARDS


class _HELP(argparse.ArgumentDefaultsHelpFormatter):
    """Every command's --help shows each flag's default, once: a help text that states its own
    default ("default: the controller bundled for ENV") gets no "(default: None)" after it;
    neither does a required option, nor one whose default is None (it says nothing)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.required or action.default is None or (action.help and "default:" in action.help):
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _recorded(args: argparse.Namespace) -> str:
    """The command as the files it writes record it (checkpoints, cards, firmware projects, which
    people share): every absolute path made relative to the working folder, or its file name."""
    return shareable_command("hcexport " + shlex.join(args.argv))

def _numbers(kind: type, what: str) -> Callable[[str], list]:
    """An argparse type: comma-separated ``kind`` values ("64,64" -> [64, 64])."""
    def parse(text: str) -> list:
        try:
            return [kind(w) for w in text.split(",") if w.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
    return parse


_ints = _numbers(int, "integers")
_floats = _numbers(float, "numbers")


def _cmd_train(args: argparse.Namespace) -> int:
    from hcexport.commands import train

    cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    row = train.run(cfg, Path(args.output), command=_recorded(args), quiet=args.quiet,
                    resume=args.resume, tensorboard=args.tensorboard)
    if not args.quiet:
        print(f"wrote {args.output}: final mean return {row['mean_return']:.1f} over {len(row['returns'])} episodes "
              f"(task seeds {row['seeds'][0]}-{row['seeds'][-1]}), usage {row['subpolicy_usage']}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from hcexport.commands import evaluate

    r = evaluate.run(args.model, env=args.env, episodes=args.episodes, seed=args.seed)
    print(f"{r['env']}: mean return {r['mean']:.1f} ± {r['std']:.1f} over {len(r['returns'])} episodes "
          f"(task seeds {r['seeds'][0]}-{r['seeds'][-1]}); sub-policy usage {r['usage']}")
    return 0


def _cmd_compile(args: argparse.Namespace) -> int:
    from hcexport.commands.compile import compile_file, contract_lines

    result = compile_file(args.model, args.output, target=args.target, name=args.name, force=args.force,
                          safe_action=args.safe_action, ranges_from_episodes=args.ranges_from_episodes,
                          range_guard=args.range_guard, tanh=args.tanh, precision=args.precision,
                          packages=not args.no_packages, fma=args.fma)
    stats = result.manifest["stats"]
    p = result.policy
    print(f"compiled {args.model} -> {result.out_dir}/ ({', '.join(result.files)})")
    print(f"  {p.env}: obs_dim {p.obs_dim}, act_dim {p.act_dim}, {p.num_subpolicies} sub-policies, "
          f"gate {list(p.gate_hidden)}")
    print(f"  MACs per step {stats['macs_per_step']}, weight bytes {stats['weight_bytes']}, "
          f"scratch bytes {stats['scratch_bytes']}")
    for line in contract_lines(p):
        print("  " + line)
    if result.quant is not None:
        cal = result.quant.calibration
        print(f"  precision {result.quant.precision}: calibrated on the visited states of task seeds "
              f"{cal['episode_seeds'][0]}-{cal['episode_seeds'][-1]} and the training ranges (rounding "
              f"{cal['rounding']!r}); gate {sum(result.quant.gate_bytes().values())} bytes")
        print("  agreement with the float policy (held out), every flip against the quantisation bound:")
        for line in result.quant_lines:
            if not line.startswith(" "):  # the per-set summaries; each flip is in calibrate.report
                print("    " + line)
    for notice in result.notices:
        print(f"note: {notice}")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from hcexport.commands.verify.report import run_verify
    from hcexport.commands.verify.run import VerifyOptions

    opts = VerifyOptions(env=args.env, model=args.model, artifact=args.artifact, episodes=args.episodes,
                         seed=args.seed, backends=tuple(b.strip() for b in args.backends.split(",") if b.strip()),
                         action_tol=args.action_tol, bound_scale=args.bound_scale, max_steps=args.max_steps)
    return run_verify(opts, json_path=args.json, plots_dir=args.plots, show_progress=not args.quiet)


def _cmd_explain(args: argparse.Namespace) -> int:
    from hcexport.commands.explain import run as explain

    summary = explain.run(args.source, args.output, env=args.env, episodes=args.episodes, seed=args.seed,
                          force=args.force, backend=args.backend, max_steps=args.max_steps)
    print(f"wrote {args.output}/: {', '.join(summary['files'])}")
    return 0


def _cmd_prove(args: argparse.Namespace) -> int:
    from hcexport.commands.prove.report import run_prove
    from hcexport.commands.prove.run import ProveOptions

    opts = ProveOptions(source=args.source, box=args.box, time_limit=args.time_limit, samples=args.samples,
                        seed=args.seed, episodes=args.episodes, exact_sample=args.exact_sample,
                        max_steps=args.max_steps,
                        backends=tuple(b.strip() for b in (args.backends or "").split(",") if b.strip()))
    return run_prove(opts, json_path=args.json, quiet=args.quiet)


def _cmd_distill(args: argparse.Namespace) -> int:
    from hcexport.commands.distill.report import run_distill
    from hcexport.commands.distill.run import DistillOptions

    opts = DistillOptions(model=Path(args.model), output=Path(args.output), max_depth=args.max_depth, env=args.env,
                          iterations=args.iterations, episodes=args.episodes, select_seed=args.select_seed,
                          select_episodes=args.select_episodes, eval_seed=args.eval_seed,
                          eval_episodes=args.eval_episodes, weighting=args.weighting, max_steps=args.max_steps,
                          seed=args.seed, force=args.force, command=_recorded(args))
    return run_distill(opts, json_path=args.json, quiet=args.quiet)


def _cmd_imitate(args: argparse.Namespace) -> int:
    from hcexport.commands.imitate import run_cli
    from hcexport.learn.imitate import ImitateConfig

    cfg = ImitateConfig(env=args.env, subpolicies=args.subpolicies, iterations=args.iterations, episodes=args.episodes,
                        epochs=args.epochs, seed=args.seed, gate_hidden=tuple(args.gate_hidden),
                        eval_episodes=args.eval_episodes, max_steps=args.max_steps,
                        finetune_steps=args.finetune_steps)
    return run_cli(args.teacher, cfg, Path(args.output), command=_recorded(args), force=args.force,
                   json_path=args.json, quiet=args.quiet)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    from hcexport.commands.sweep import run as sweep

    opts = sweep.SweepOptions(
        envs=sweep.parse_envs(args.envs), seeds=sweep.parse_seeds(args.seeds),
        subpolicies=sweep.parse_subpolicies(args.subpolicies), steps=args.steps, output=Path(args.output),
        address=args.address, cpus_per_trial=args.cpus_per_trial, verify_episodes=args.verify_episodes,
        train={f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name not in sweep.SWEPT})

    def table(status: dict[str, str]) -> Table:
        t = Table(title=f"hcexport sweep -> {args.output}")
        t.add_column("cell")
        t.add_column("status")
        for cell, text in status.items():
            t.add_row(cell, text)
        return t

    live: list[Live] = []  # started at the first update, once Ray is up: a failed start prints one line only

    def update(status: dict[str, str]) -> None:
        if args.quiet:
            return
        if not live:
            live.append(Live(table(status), console=Console(), refresh_per_second=2))
            live[0].start()
        live[0].update(table(status))

    def note(line: str) -> None:  # a finished cell run again, and why: stdout, above the live table
        if live:
            live[0].console.print(line, markup=False, highlight=False, soft_wrap=True)
        else:
            print(line, flush=True)

    try:
        results = sweep.run(opts, on_update=update, on_note=note)
    finally:
        if live:
            live[0].stop()
    print(f"wrote {args.output}/: results.jsonl ({len(results)} cells), summary.md, return_vs_subpolicies.png, "
          "return_vs_distinct.png")
    return 0


def _cmd_firmware(args: argparse.Namespace) -> int:
    from hcexport.commands import firmware

    return firmware.run(firmware.FirmwareOptions(
        artifact=args.artifact, board=args.board, output=args.output, opt=args.opt, run=args.run, json=args.json,
        force=args.force, timeout_s=args.timeout, command=_recorded(args)))


def _cmd_import(args: argparse.Namespace) -> int:
    from hcexport.commands import import_

    if args.source == "torch":
        r = import_.run_torch(args.file, args.architecture, args.env, args.output, mapping=args.map, force=args.force)
    else:
        r = import_.run_arrays(args.file, args.env, args.output, force=args.force)
    print(f"wrote {r['output']}: {r['env']}, {r['obs_dim']} features, {r['act_dim']} actions, {r['num_subpolicies']} "
          f"sub-policies, gate {r['gate_hidden']}; log-sigma network {r['imported']['logstd_net'].split(':')[0]} "
          f"(source sha256 {r['imported']['source_sha256'][:12]}...)")
    return 0


def _cmd_tasks(args: argparse.Namespace) -> int:
    import json

    from hcexport.commands import tasks

    table = tasks.rows()
    print(json.dumps(table, indent=1) if args.json else "\n".join(tasks.lines(table)))
    return 0


def _opt_values_attached(argv: list[str]) -> list[str]:
    """``firmware --opt -O2`` as ``--opt=-O2``: argparse would read -O2 as an unknown flag."""
    out: list[str] = []
    for a in argv:
        if out and out[-1] == "--opt" and a.startswith("-O") and "firmware" in argv:
            out[-1] = f"--opt={a}"
        else:
            out.append(a)
    return out


def _train_flags(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """One flag per TrainConfig field (but ``skip``), its docstring as the help."""
    docs = field_docs()
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc,operator]
        kind = _ints if isinstance(default, list) else type(default)
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=default, help=docs[f.name],
                            metavar="W,W,..." if kind is _ints else f.name.upper())


def build_parser() -> argparse.ArgumentParser:

    p = _Parser(prog="hcexport", description="Train, compile, verify and explain HyperCombinator controllers.")
    p.add_argument("--version", action="version", version=f"hcexport {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    t = sub.add_parser("train", formatter_class=_HELP,
                       help="train an HC actor with SAC on a task (dm_control's, or Gymnasium's gym:ID)")
    _train_flags(t)
    t.add_argument("-o", "--output", required=True, help="checkpoint to write (logs go beside it)")
    t.add_argument("--quiet", action="store_true",
                   help="print nothing on success: no progress bar, evaluation or snapshot lines, no summary")
    t.add_argument("--resume", action="store_true",
                   help="continue the run from its last snapshot (beside -o), with the flags it began with; exit 2 "
                        "when there is none or it is corrupt")
    t.add_argument("--tensorboard", type=Path, metavar="DIR",
                   help="also write TensorBoard event files here: per evaluation the returns, losses, alpha, "
                        "assignment entropy and the sub-policy usage histogram (pip install 'hcexport[tensorboard]')")
    t.set_defaults(func=_cmd_train)

    c = sub.add_parser("compile", formatter_class=_HELP,
                       help="freeze a checkpoint into an artifact (ONNX gate, coefficients) and C")
    c.add_argument("model", help="checkpoint .pt, or an artifact folder")
    c.add_argument("--target", choices=["onnx", "c"], default="c", help="onnx: the artifact only; c: also NAME.h")
    c.add_argument("-o", "--output", required=True, help="output folder (written atomically)")
    c.add_argument("--name", default="hc_policy", help="C prefix and header name, ^[a-z_][a-z0-9_]{0,30}$")
    c.add_argument("--force", action="store_true", help="replace an existing output folder")
    c.add_argument("--safe-action", type=_floats, metavar="V,V,...",
                   help="the action written on every error, one value per action inside its range "
                        "(default: the middle of the range)")
    c.add_argument("--ranges-from-episodes", type=int, metavar="N",
                   help="measure the training ranges from N episodes of the controller in its task (half of them "
                        "with action noise), replacing any the checkpoint recorded")
    c.add_argument("--range-guard", choices=["off", "safe"],
                   help="safe: NAME_act answers an observation outside the training ranges with the safe action "
                        "and NAME_ERR_OUT_OF_RANGE (needs ranges; default: off, or kept from an artifact)")
    c.add_argument("--tanh", choices=["builtin", "libm"], default="builtin",
                   help="builtin: hc_runtime.h's float32 tanh (no libm, no errno, the same bits on every core); "
                        "libm: the C library's tanhf")
    c.add_argument("--precision", default="float32",  # checked by the library: one line, exit 2
                   help="float32, or int8: the fixed-point C (int8 gate, int16 activations, no float in "
                        "NAME_act_q), calibrated on the training ranges and episodes on task seeds 1000-1004")
    c.add_argument("--fma", action="store_true",
                   help="every multiply-add one explicit fused multiply-add (fmaf): bits defined as fused, the same "
                        "on every core with a hardware FMA (x86-64 FMA3, AArch64, Cortex-M4F/M7, RISC-V F)")
    c.add_argument("--no-packages", action="store_true",
                   help="leave out the build-system files (CMakeLists.txt, module.yml, library.json, library.properties)")
    c.set_defaults(func=_cmd_compile)

    v = sub.add_parser("verify", formatter_class=_HELP,
                       help="run MuJoCo episodes: torch vs onnxruntime vs compiled C, open and closed loop")
    v.add_argument("--env", required=True, help="the task: dm_control's domain_task, or gym:ID (hcexport tasks)")
    v.add_argument("--model", type=Path, help="checkpoint (default: the controller bundled for ENV)")
    v.add_argument("--artifact", type=Path, help="compiled artifact folder to check (default: compile MODEL)")
    v.add_argument("--episodes", type=int, default=10, help="episodes, on task seeds SEED, SEED + 1, ...")
    v.add_argument("--seed", type=int, default=0, help="first task seed")
    v.add_argument("--backends", default="torch,onnx,c",
                   help="comma-separated: torch,numpy,onnx,c, and pil:BOARD (the C on an emulated board, "
                        f"processor-in-the-loop: {', '.join(BOARDS)}); for an int8 artifact torch,c-int8,numpy-int8 "
                        "(the fixed-point C and its numpy reference, required bit-identical)")
    v.add_argument("--action-tol", type=float, default=1e-5, help="max |delta action| where k agrees")
    v.add_argument("--bound-scale", type=float, default=1.0,
                   help="multiply the certified rounding bound that explains a sub-policy flip (1: as certified)")
    v.add_argument("--max-steps", type=int, help="truncate episodes (for quick checks)")
    v.add_argument("--json", type=Path, help="write the machine-readable report here")
    v.add_argument("--plots", type=Path, help="write sub-policy sequence and action plots here")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_verify)

    x = sub.add_parser("explain", formatter_class=_HELP,
                       help="tables, pictures and a controller card of the sub-policies and their use")
    x.add_argument("source", type=Path, help="checkpoint .pt, or an artifact folder (explains what is deployed)")
    x.add_argument("--env", help="task to run the episodes in (default: the policy's)")
    x.add_argument("--episodes", type=int, default=5, help="deterministic episodes for the usage figures")
    x.add_argument("--seed", type=int, default=0, help="first task seed")
    x.add_argument("--backend",  # checked by the library against hcexport.trusted.BACKENDS
                   help="torch, numpy, onnx, c, or for an int8 artifact c-int8 or numpy-int8 (default: torch for a "
                        "checkpoint, what an artifact deploys: its C, fixed-point C or ONNX)")
    x.add_argument("--max-steps", type=int, help="truncate episodes (for quick looks)")
    x.add_argument("-o", "--output", type=Path, required=True, help="output folder (written atomically)")
    x.add_argument("--force", action="store_true", help="replace an existing output folder")
    x.set_defaults(func=_cmd_explain)


    sw = sub.add_parser("sweep", formatter_class=_HELP,
                        help="a grid of training runs (tasks x seeds x d_G) on Ray: each cell trains with snapshots, "
                             "compiles, verifies and evaluates; rerun to resume")
    sw.add_argument("--envs", required=True, help="comma-separated tasks")
    sw.add_argument("--seeds", required=True, help="a range A-B (inclusive) or comma-separated seeds")
    sw.add_argument("--subpolicies", required=True, help="comma-separated d_G values")
    sw.add_argument("--steps", type=int, required=True, help="environment steps per cell")
    sw.add_argument("-o", "--output", required=True, help="sweep folder (cells/, results.jsonl, summary.md, plots)")
    sw.add_argument("--address", help="join the Ray cluster at this address (default: start a local one)")
    sw.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs Ray reserves per cell (torch threads)")
    sw.add_argument("--verify-episodes", type=int, default=2, help="verify episodes per cell")
    sw.add_argument("--quiet", action="store_true", help="no live table")
    _train_flags(sw, skip=("env", "seed", "subpolicies", "steps", "threads"))  # the rest, shared by the cells
    sw.set_defaults(func=_cmd_sweep)

    pr = sub.add_parser("prove", formatter_class=_HELP,
                        help="which sub-policies can ever be chosen over the training box, and how much sensor noise "
                             "changes the choice")
    pr.add_argument("source", type=Path, help="checkpoint .pt, or an artifact folder")
    pr.add_argument("--box", default="training",
                    help="'training' (the training ranges); 'episodes:N[:SEED]' (the range of N episodes from task "
                         "seed SEED, default 0, as compile --ranges-from-episodes measures it); 'union:BOX,...' (the "
                         "smallest box holding each BOX, any form but a union); or a JSON file: a list of [lo, hi] "
                         "per feature, or an object of feature name: [lo, hi]")
    pr.add_argument("--time-limit", type=float, default=300.0,
                    help="seconds for all the reachability verdicts and their widening margins together")
    pr.add_argument("--samples", type=int, default=100_000, help="random physical observations tried as witnesses")
    pr.add_argument("--seed", type=int, default=0, help="seed of the samples, and first task seed of the episodes")
    pr.add_argument("--episodes", type=int, default=5, help="deterministic episodes whose states get noise radii (0: none)")
    pr.add_argument("--exact-sample", type=int, default=3, help="visited states whose radius the MILP computes exactly")
    pr.add_argument("--max-steps", type=int, help="truncate the episodes (for quick looks)")
    pr.add_argument("--backends",  # checked by the library against hcexport.trusted.BACKENDS
                    help="backends that must choose k at each witness (default: torch for a checkpoint, onnx, c)")
    pr.add_argument("--json", type=Path, help="write the machine-readable report here")
    pr.add_argument("--quiet", action="store_true", help="no line per verdict as it is decided")
    pr.set_defaults(func=_cmd_prove)

    ds = sub.add_parser("distill", formatter_class=_HELP,
                        help="distil the neural gate into a decision tree over the named features (DAgger); the "
                             "coefficients and bias stay bit for bit")
    ds.add_argument("model", help="neural checkpoint .pt")
    ds.add_argument("--max-depth", type=int, required=True, help="deepest tree (comparisons per step), 1 .. 32")
    ds.add_argument("--env", help="task to roll out in (default: the checkpoint's)")
    ds.add_argument("--iterations", type=int, default=10,
                    help="DAgger iterations (trees fitted; the first on the neural policy's own states)")
    ds.add_argument("--episodes", type=int, default=5, help="data episodes per iteration, on fresh task seeds from 10000")
    ds.add_argument("--select-seed", type=int, default=100,
                    help="first held-out task seed the iterate is chosen on (closed-loop return)")
    ds.add_argument("--select-episodes", type=int, default=30, help="episodes the iterate is chosen on")
    ds.add_argument("--eval-seed", type=int, default=0, help="first task seed of the reported figure (chooses nothing)")
    ds.add_argument("--eval-episodes", type=int, default=10, help="episodes of the reported figure")
    ds.add_argument("--weighting", default="none",  # checked by the library: one line, exit 2
                    help="none, or margin: weight each state by the neural gate's top-2 logit margin")
    ds.add_argument("--seed", type=int, default=0, help="random_state of the tree learner")
    ds.add_argument("--max-steps", type=int, help="truncate every episode (for quick checks)")
    ds.add_argument("-o", "--output", required=True, help="tree checkpoint to write (TREE.pt)")
    ds.add_argument("--force", action="store_true", help="replace an existing output file")
    ds.add_argument("--json", type=Path, help="write the machine-readable report here")
    ds.add_argument("--quiet", action="store_true", help="no line per iteration as it runs")
    ds.set_defaults(func=_cmd_distill)

    ig = sub.add_parser("imitate", formatter_class=_HELP,
                        help="an HC controller that acts like a trained policy (DAgger): an SB3 SAC/TD3/PPO zip, an ONNX "
                             "actor or an hcexport checkpoint (docs/imitation.md)")
    ig.add_argument("teacher", help="SB3 zip (model.save), ONNX file (observation -> action) or hcexport checkpoint")
    ig.add_argument("--env", required=True, help="the task both act in (hcexport tasks lists them)")
    ig.add_argument("--subpolicies", type=int, required=True, help="d_G: the student's linear sub-policies")
    ig.add_argument("--iterations", type=int, default=6, help="DAgger iterations (the first on the teacher's states)")
    ig.add_argument("--episodes", type=int, default=2, help="episodes per iteration, on fresh task seeds from 10000")
    ig.add_argument("--epochs", type=int, default=100, help="passes over the aggregated states after each iteration")
    ig.add_argument("--seed", type=int, default=0, help="torch's seed: initial weights, Gumbel draws, minibatch order")
    ig.add_argument("--gate-hidden", type=_ints, default=[64, 64], help="the gate MLP's hidden widths")
    ig.add_argument("--eval-episodes", type=int, default=10, help="held-out episodes (task seeds 0 ..) of the report")
    ig.add_argument("--max-steps", type=int, help="truncate every episode (for quick checks)")
    ig.add_argument("--finetune-steps", type=int, default=0,
                    help="then this many steps of SAC (hcexport train's) from the imitated actor; 0: none")
    ig.add_argument("-o", "--output", required=True, help="checkpoint to write (MODEL.pt)")
    ig.add_argument("--force", action="store_true", help="replace an existing output file")
    ig.add_argument("--json", type=Path, help="write the machine-readable report here")
    ig.add_argument("--quiet", action="store_true", help="no line per iteration as it runs")
    ig.set_defaults(func=_cmd_imitate)

    fw = sub.add_parser("firmware", formatter_class=_HELP,
                        help="a make project running the controller on an emulated board (Cortex-M, RISC-V, AArch64); "
                             "--run measures it")
    fw.add_argument("artifact", type=Path, help="compiled artifact folder (hcexport compile MODEL --target c -o DIR)")
    fw.add_argument("--board", required=True,  # checked by the library, which lists the boards
                    help=f"emulated board: {', '.join(f'{n} ({b.core})' for n, b in BOARDS.items())}")
    fw.add_argument("-o", "--output", type=Path, required=True, help="project folder to write (atomically)")
    fw.add_argument("--opt", default="-Os", help="the compiler's optimisation: -O0, -O1, -O2, -O3, -Os, -Oz, -Og")
    fw.add_argument("--run", action="store_true",
                    help="build with make, run under the board's qemu -icount shift=0 and print the figures")
    fw.add_argument("--json", type=Path, help="with --run: write the figures here")
    fw.add_argument("--timeout", type=float, default=120.0, help="with --run: seconds the board may run")
    fw.add_argument("--force", action="store_true", help="replace an existing output folder")
    fw.set_defaults(func=_cmd_firmware)

    im = sub.add_parser("import", formatter_class=_HELP,
                        help="a checkpoint from a policy trained elsewhere: a PyTorch HC actor's state dict, or arrays "
                             "(docs/checkpoint-schema.md)")
    im_sub = im.add_subparsers(dest="source", metavar="SOURCE", parser_class=_Parser, required=True,
                              help="torch (a state dict) or arrays (an .npz)")
    it = im_sub.add_parser("torch", formatter_class=_HELP,
                           help="torch.save(module.state_dict()) of an HC actor: gate.{2i}.*, coef_map.*, bias "
                                "[, logstd_net.{2i}.*]")
    it.add_argument("file", help="the state dict (.pt), read by hcexport's safe reader")
    it.add_argument("--architecture", required=True,
                    help="JSON: num_subpolicies, gate_hidden [, logstd_hidden, log_std_min, log_std_max, temperature, "
                         "obs_dim, act_dim]")
    it.add_argument("--map", help="NEW=OLD,... (hcexport's name = the state dict's), or a JSON file of them")
    ia = im_sub.add_parser("arrays", formatter_class=_HELP,
                           help=".npz of gate.{2i}.weight, gate.{2i}.bias, coefficients [d_G, |A|, n], bias, action_low, "
                                "action_high, feature_names [, action_names]")
    ia.add_argument("file", help="the .npz (np.savez), read with allow_pickle=False")
    for q in (it, ia):
        q.add_argument("--env", required=True, help="the task it acts in (hcexport tasks lists them)")
        q.add_argument("-o", "--output", required=True, help="checkpoint to write")
        q.add_argument("--force", action="store_true", help="replace an existing output file")
        q.set_defaults(func=_cmd_import)

    tk = sub.add_parser("tasks", formatter_class=_HELP,
                        help="list every task (dm_control's domain_task, Gymnasium's gym:ID) with its observation and "
                             "action sizes, control period and how its feature names were made")
    tk.add_argument("--json", action="store_true", help="print the list as JSON")
    tk.set_defaults(func=_cmd_tasks)

    e = sub.add_parser("evaluate", formatter_class=_HELP,
                       help="deterministic returns of a checkpoint in its task")
    e.add_argument("model", help="checkpoint .pt")
    e.add_argument("--env", help="task (default: the checkpoint's)")
    e.add_argument("--episodes", type=int, default=10, help="deterministic episodes")
    e.add_argument("--seed", type=int, default=0, help="first task seed")
    e.set_defaults(func=_cmd_evaluate)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = _opt_values_attached(list(sys.argv[1:] if argv is None else argv))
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
    except OSError as e:  # disk full, permissions: one line, nothing half-written (writes are atomic)
        print(f"hcexport {args.command}: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hcexport {args.command}: interrupted", file=sys.stderr)
        return 1
