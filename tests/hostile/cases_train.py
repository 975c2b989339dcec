"""`train`'s outputs and `train --resume`'s snapshots (issue 24, N6, N9, N11, N12).

Each snapshot case edits one field of a real snapshot (a tiny run, made once per process and
cached) and resumes it: before, a shared-list DAG in the history hung the resume in json.dumps
(N6); a text or missing update count, a list for the losses, a tensor or a bare number in the
history, a row without its return gave tracebacks, some only after the whole resumed run, in
the curve (N11); NaN weights, NaN replay rows and a log-alpha of 1e30 were resumed and ended
in a PhysicsError traceback (N12). Now every field is checked before any step runs, in one
line naming the snapshot and the field, and the log planted beside it is left as it was.
The output cases (N9) refuse a symbolic link at -o and at the lock, and names that collide
with a side file. The runs that exit 0 (links planted as side files, a second run, a snapshot
of the last step) are tests/hostile/test_train_outputs.py.
"""

from __future__ import annotations

import functools
import io
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cases import ENV, Case, Env

STEPS = 40
SNAPSHOT_STEP = 20
"""The cached snapshot: step 20 of a 40-step run, 10 seed steps (so 10 updates), evaluated every
10 steps: history rows at 10 (before any update: no losses) and 20 (with them)."""


def flags(steps: int = STEPS, snapshot_every: int = SNAPSHOT_STEP) -> list[str]:
    """The cached snapshot's run (tiny networks, torch's kernels: no compiler)."""
    return ["--env", ENV, "--subpolicies", "2", "--steps", str(steps), "--seed", "0", "--seed-steps", "10",
            "--eval-every", "10", "--eval-episodes", "1", "--final-eval-episodes", "1", "--batch-size", "4",
            "--gate-hidden", "4", "--critic-hidden", "4", "--logstd-hidden", "4", "--snapshot-every",
            str(snapshot_every), "--kernels", "torch", "--quiet"]


class _Stop(Exception):
    pass


@functools.cache
def snapshot_bytes() -> bytes:
    """A real snapshot of step 20 (the run is stopped right after writing it)."""
    from hcexport.learn import train as train_module
    from hcexport.learn.config import TrainConfig

    cfg = TrainConfig(env=ENV, subpolicies=2, steps=STEPS, seed=0, seed_steps=10, eval_every=10, eval_episodes=1,
                      final_eval_episodes=1, batch_size=4, gate_hidden=[4], critic_hidden=[4], logstd_hidden=[4],
                      snapshot_every=SNAPSHOT_STEP, kernels="torch")

    def stop(step: int, row: object) -> None:
        if step == SNAPSHOT_STEP:
            raise _Stop

    folder = Path(tempfile.mkdtemp(prefix="hcexport-cases-train-"))
    try:
        try:
            train_module.train(cfg, folder / "m.pt", command="hcexport train " + " ".join(flags()), progress=stop)
        except _Stop:
            pass
        return (folder / "m.snapshot.pt").read_bytes()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def edited(change: Callable[[dict[str, Any]], None]) -> bytes:
    """The cached snapshot with ``change`` applied to its payload."""
    import torch

    data = torch.load(io.BytesIO(snapshot_bytes()), weights_only=True)
    change(data)
    buf = io.BytesIO()
    torch.save(data, buf)
    return buf.getvalue()


LOG = '{"planted": "a log the refused resume must leave as it was"}\n'


def resume(change: Callable[[dict[str, Any]], None]) -> Callable[[Env], list[str]]:
    """train --resume of the cached snapshot edited by ``change``, beside a planted log."""
    def build(e: Env) -> list[str]:
        (e.tmp / "t.snapshot.pt").write_bytes(edited(change))
        (e.tmp / "t.train.jsonl").write_text(LOG)
        return ["train", *flags(), "-o", str(e.tmp / "t.pt"), "--resume"]
    return build


def setter(*where: Any, value: Any = None, delete: bool = False) -> Callable[[dict[str, Any]], None]:
    """A change that sets (or deletes) data[where[0]][where[1]]...; ``value`` may be a function of the old one."""
    def change(data: dict[str, Any]) -> None:
        d = data
        for k in where[:-1]:
            d = d[k]
        if delete:
            del d[where[-1]]
        else:
            d[where[-1]] = value(d[where[-1]]) if callable(value) else value
    return change


def _poke(t: Any, value: float) -> Any:
    """A copy of tensor ``t`` whose first element is ``value``."""
    t = t.clone()
    t.reshape(-1)[0] = value
    return t


def poke(value: float) -> Callable[[Any], Any]:
    return lambda t: _poke(t, value)


def dag(levels: int) -> list:
    """[L, L] where L = [L', L'] ...: 2^levels leaves, levels + 1 distinct lists (torch.save memoises them)."""
    node: list = [0.0]
    for _ in range(levels):
        node = [node, node]
    return node


def cyclic() -> list:
    loop: list = []
    loop.append(loop)
    return loop


def _output_cases() -> list[Case]:
    def symlinked_output(e: Env) -> list[str]:
        (e.tmp / "victim.pt").write_text("not yours")
        os.symlink(e.tmp / "victim.pt", e.tmp / "t.pt")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def symlinked_lock(e: Env) -> list[str]:
        (e.tmp / "victim.txt").write_text("not yours")
        os.symlink(e.tmp / "victim.txt", e.tmp / "t.lock")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def hardlinked_lock(e: Env) -> list[str]:
        (e.tmp / "victim.txt").write_text("not yours")
        os.link(e.tmp / "victim.txt", e.tmp / "t.lock")
        return ["train", *flags(), "-o", str(e.tmp / "t.pt")]

    def named(name: str) -> Callable[[Env], list[str]]:
        return lambda e: ["train", *flags(), "-o", str(e.tmp / name)]

    def folder(e: Env) -> list[str]:
        (e.tmp / "d.pt").mkdir()
        return ["train", *flags(), "-o", str(e.tmp / "d.pt")]

    return [
        Case("train-output-symlink", symlinked_output, 2, r"output '[^']*t\.pt' is a symbolic link; train writes",
             keeps=("victim.pt",)),
        Case("train-lock-symlink", symlinked_lock, 2, r"lock file '[^']*t\.lock' is a symbolic link",
             keeps=("victim.txt",)),
        Case("train-lock-hardlink", hardlinked_lock, 2, r"lock file '[^']*t\.lock' is linked 2 times",
             keeps=("victim.txt",)),
        Case("train-output-folder", folder, 2, r"output '[^']*d\.pt' is a folder"),
        *[Case(f"train-output-named-{suffix.strip('.').replace('.', '-')}", named("t" + suffix), 2,
               rf"ends in '{suffix.replace('.', r'[.]')}', the name of a file train writes beside a checkpoint")
          for suffix in (".snapshot.pt", ".train.jsonl", ".curve.png", ".lock")],
    ]


def cases() -> list[Case]:
    import torch

    nan, inf = math.nan, math.inf
    snap = r"snapshot '[^']*t\.snapshot\.pt': "
    # formats/snapshot's walk, or the checkpoint reader's own bound on expanded size where it has one
    expands = r"(holds|its object expands to) more than [\d,]+ values"

    def history_row(i: int, key: str, value: Any) -> Callable[[dict[str, Any]], None]:
        return setter("history", i, key, value=value)

    rows: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
        # N6: shared containers and cycles, refused before anything walks them
        ("history-shared-dag-44", setter("history", value=dag(44)), "(history )?" + expands),
        ("history-row-shared-dag-44", history_row(1, "returns", dag(44)), "(history )?" + expands),
        ("config-shared-dag-44", setter("config", "gate_hidden", value=dag(44)), "(config )?" + expands),
        ("history-cyclic", setter("history", value=cyclic()),
         r"(history holds itself \(a cyclic structure\)|its object holds a value that contains itself)"),
        ("info-tuple-key", setter("trainer", "info", value={(1, 2): 1.0}), r"trainer has a dict key \(1, 2\)"),
        # N11: every field that restore and train read
        ("trainer-updates-text", setter("trainer", "updates", value="abc"),
         r"trainer\.updates is 'abc', expected a non-negative integer"),
        ("trainer-updates-missing", setter("trainer", "updates", delete=True), r"missing key trainer\.updates$"),
        ("trainer-updates-negative", setter("trainer", "updates", value=-1), r"trainer\.updates is -1"),
        ("trainer-updates-wrong", setter("trainer", "updates", value=7),
         r"trainer\.updates is 7; a run at step 20 with --seed-steps 10 has made 10$"),
        ("trainer-updates-float", setter("trainer", "updates", value=10.0), r"trainer\.updates is 10\.0, expected"),
        ("trainer-info-list", setter("trainer", "info", value=[1.0]), r"trainer\.info is a list, expected a dict"),
        ("trainer-info-nan", setter("trainer", "info", "alpha", value=nan),
         r"trainer\.info\['alpha'\] is nan, expected a finite number"),
        ("trainer-info-tensor", setter("trainer", "info", "alpha", value=torch.tensor(0.1)),
         r"trainer\.info\['alpha'\] is a tensor of shape \[\], expected a finite number"),
        ("trainer-info-missing-loss", setter("trainer", "info", "alpha", delete=True),
         r"trainer\.info holds \['actor_loss', 'assignment_entropy', 'critic_loss'\], expected"),
        ("trainer-extra-key", setter("trainer", "extra", value=1), r"unexpected key 'extra' in trainer$"),
        ("history-one-number", setter("history", value=[1]),
         r"history holds 1 rows; a run at step 20 evaluated every 10 steps has 2$"),
        ("history-a-number-row", setter("history", 0, value=1), r"history\[0\] is 1, expected a dict$"),
        ("history-tuple", setter("history", value=lambda h: tuple(h)), r"history is a tuple, expected a list"),
        ("history-row-tensor", history_row(1, "returns", torch.tensor([1.0])),
         r"history\[1\]\.returns is a tensor; expected plain data there"),
        ("history-row-tensor-deep", history_row(1, "returns", [[torch.tensor([1.0])]]),
         r"history\[1\]\.returns\[0\]\[0\] is a tensor"),
        ("history-row-no-mean-return", setter("history", 0, "mean_return", delete=True),
         r"missing key history\[0\]\.mean_return$"),
        ("history-row-no-losses", setter("history", 1, "critic_loss", delete=True),
         r"missing key history\[1\]\.critic_loss$"),
        ("history-row-losses-before-updates", history_row(0, "critic_loss", 1.0),
         r"unexpected key 'critic_loss' in history\[0\]$"),
        ("history-row-mean-return-nan", history_row(0, "mean_return", nan), r"history\[0\]\.mean_return is nan"),
        ("history-row-std-return-inf", history_row(1, "std_return", inf), r"history\[1\]\.std_return is inf"),
        ("history-row-mean-return-1e300", history_row(0, "mean_return", 1e300),
         r"history\[0\]\.mean_return is 1e\+300, expected a finite number of magnitude at most 1e\+12"),
        ("history-row-mean-return-text", history_row(0, "mean_return", "46"), r"history\[0\]\.mean_return is '46'"),
        ("history-row-returns-short", history_row(0, "returns", []), r"history\[0\]\.returns is \[\], expected a list "
                                                                     r"of 1 finite returns"),
        ("history-row-step-wrong", history_row(1, "step", 15), r"history\[1\]\.step is 15, expected 20$"),
        ("history-row-step-bool", history_row(0, "step", True), r"history\[0\]\.step is True, expected 10$"),
        ("history-row-seeds-wrong", history_row(0, "seeds", [7]), r"history\[0\]\.seeds is \[7\], expected the task"),
        ("history-row-usage-short", history_row(0, "subpolicy_usage", [1000]),
         r"history\[0\]\.subpolicy_usage is \[1000\], expected 2 counts"),
        ("history-row-usage-zero", history_row(0, "subpolicy_usage", [0, 0]),
         r"history\[0\]\.subpolicy_usage is \[0, 0\], expected 2 counts of evaluation steps, not all 0$"),
        ("history-row-usage-negative", history_row(0, "subpolicy_usage", [-1, 1001]),
         r"history\[0\]\.subpolicy_usage is \[-1, 1001\]"),
        ("history-row-distinct-wrong", history_row(0, "distinct_subpolicies", 5),
         r"history\[0\]\.distinct_subpolicies is 5, expected 2"),
        ("history-row-rate-text", history_row(1, "updates_per_s", "fast"), r"history\[1\]\.updates_per_s is 'fast'"),
        ("history-row-elapsed-negative", history_row(1, "elapsed_s", -1.0), r"history\[1\]\.elapsed_s is -1\.0"),
        ("history-row-loss-nan", history_row(1, "alpha", nan), r"history\[1\]\.alpha is nan, expected a finite"),
        ("command-a-number", setter("command", value=5), r"command is 5, expected a string$"),
        ("command-lone-surrogate", setter("command", value="hcexport \ud800"), r"command holds a lone surrogate"),
        ("command-200k", setter("command", value="x" * 200_000), r"command has 200,000 characters, over the limit"),
        ("config-tensor", setter("config", "subpolicies", value=torch.tensor(2)),
         r"config\.subpolicies is a tensor; expected plain data there"),
        ("step-beyond-steps", setter("step", value=50), r"step is 50, beyond the run's --steps 40$"),
        ("step-float", setter("step", value=20.0), r"step is 20\.0, expected a positive integer"),
        ("replay-count-text", setter("replay", "replay_transitions", value="20"),
         r"replay\.replay_transitions is '20', expected an integer"),
        ("replay-count-wrong", setter("replay", "replay_transitions", value=19),
         r"replay\.replay_transitions is 19, expected 20"),
        ("rng-numpy-inc-negative", setter("rng", "numpy", "state", "inc", value=-1),
         r"rng\.numpy\.state\.inc is -1, expected an integer 0 \.\. 2\^128 - 1"),
        ("rng-numpy-huge-int", setter("rng", "numpy", "uinteger", value=2 ** 200),
         r"rng\.numpy\.uinteger is an integer of 201 bits, expected an integer 0 \.\. 2\^32 - 1$"),
        ("rng-numpy-other-generator", setter("rng", "numpy", "bit_generator", value="MT19937"),
         r"rng\.numpy\.bit_generator is 'MT19937', expected 'PCG64'"),
        ("rng-torch-float", setter("rng", "torch", value=lambda t: t.float()),
         r"rng\.torch has dtype float32, expected uint8"),
        ("rng-torch-short", setter("rng", "torch", value=lambda t: t[:100]),
         r"rng\.torch has shape \[100\], expected \[5056\]"),
        ("env-step-count-text", setter("env", "step_count", value="20"), r"env\.step_count is '20'"),
        ("env-step-count-beyond-episode", setter("env", "step_count", value=5000),
         r"env\.step_count is 5000, beyond the task's 1000"),
        ("env-random-pos", setter("env", "task_random", "pos", value=625), r"env\.task_random\.pos is 625"),
        ("env-random-key-range", setter("env", "task_random", "key", value=lambda t: _poke(t, 2.0 ** 40)),
         r"env\.task_random\.key holds values outside"),
        ("env-random-kind", setter("env", "task_random", "kind", value="PCG64"), r"env\.task_random\.kind is 'PCG64'"),
        ("env-reset-next-text", setter("env", "reset_next_step", value="no"), r"env\.reset_next_step is 'no'"),
        # N12: every tensor finite, log-alpha where Adam can have taken it
        ("actor-nan", setter("trainer", "actor", "gate.0.weight", value=poke(nan)),
         r"trainer\.actor\.gate\.0\.weight holds 1 non-finite value\(s\) \(NaN or Inf\)$"),
        ("actor-coef-inf", setter("trainer", "actor", "coef_map.bias", value=poke(inf)),
         r"trainer\.actor\.coef_map\.bias holds 1 non-finite"),
        ("actor-float64", setter("trainer", "actor", "gate.0.bias", value=lambda t: t.double()),
         r"trainer\.actor\.gate\.0\.bias has dtype float64, expected float32"),
        ("actor-missing-key", setter("trainer", "actor", "gate.0.bias", delete=True),
         r"missing key trainer\.actor\.gate\.0\.bias$"),
        ("critic-nan", setter("trainer", "critic", "weight.0", value=poke(nan)), r"trainer\.critic\.weight\.0 holds 1"),
        ("critic-target-inf", setter("trainer", "critic_target", "bias.1", value=poke(-inf)),
         r"trainer\.critic_target\.bias\.1 holds 1"),
        ("critic-wrong-shape", setter("trainer", "critic", "weight.0", value=lambda t: t[:1]),
         r"trainer\.critic\.weight\.0 has shape \[1, 6, 4\], expected \[2, 6, 4\]"),
        ("replay-nan", setter("replay", "transitions", value=poke(nan)), r"replay\.transitions holds 1 non-finite"),
        ("replay-wrong-width", setter("replay", "transitions", value=lambda t: t[:, :5]),
         r"replay\.transitions has shape \[20, 5\], expected \[20, 13\]"),
        ("log-alpha-1e30", setter("trainer", "log_alpha", value=torch.tensor(1e30)),
         r"trainer\.log_alpha is 1e\+30; 10 Adam steps at --alpha-lr 0\.0001 reach at most 0\.008 from "
         r"log\(--init-alpha\) = -2\.30259$"),
        ("log-alpha-nan", setter("trainer", "log_alpha", value=torch.tensor(nan)), r"trainer\.log_alpha holds 1"),
        ("log-alpha-vector", setter("trainer", "log_alpha", value=torch.zeros(2)),
         r"trainer\.log_alpha has shape \[2\], expected \[\]"),
        ("actor-opt-moment-nan", setter("trainer", "actor_opt", "state", 1, "exp_avg", value=poke(nan)),
         r"trainer\.actor_opt\.state\.1\.exp_avg holds 1 non-finite"),
        ("critic-opt-second-moment-negative", setter("trainer", "critic_opt", "state", 0, "exp_avg_sq",
                                                     value=poke(-1.0)),
         r"trainer\.critic_opt\.state\.0\.exp_avg_sq holds negative values"),
        ("alpha-opt-step-wrong", setter("trainer", "alpha_opt", "state", 0, "step", value=torch.tensor(3.0)),
         r"trainer\.alpha_opt\.state\.0\.step is 3\.0; after 10 updates it is 10\.0$"),
        ("actor-opt-lr-changed", setter("trainer", "actor_opt", "param_groups", 0, "lr", value=1.0),
         r"trainer\.actor_opt\.param_groups differ from those of the optimiser this run builds"),
        ("actor-opt-param-groups-tensor", setter("trainer", "actor_opt", "param_groups", 0, "lr",
                                                 value=torch.tensor([3e-4, 3e-4])),
         r"trainer\.actor_opt\.param_groups\[0\]\.lr is a tensor"),
        ("critic-opt-missing-state", setter("trainer", "critic_opt", "state", 3, delete=True),
         r"missing key trainer\.critic_opt\.state\.3$"),
        ("physics-nan", setter("env", "physics", value=poke(nan)), r"env\.physics holds 1 non-finite"),
        ("physics-short", setter("env", "physics", value=lambda t: t[:3]), r"env\.physics has shape \[3\], expected"),
        ("obs-inf", setter("env", "obs", value=poke(inf)), r"env\.obs holds 1 non-finite"),
    ]
    resumed = [Case(f"train-resume-{name}", resume(change), 2, snap + says, keeps=("t.snapshot.pt", "t.train.jsonl"))
               for name, change, says in rows]
    return [*resumed, *_output_cases()]
