"""The trainer's snapshots: everything a killed run needs to continue exactly where it was.

Format ``hcexport-snapshot/1``, beside the checkpoint (model.pt -> model.snapshot.pt): a
torch.save (zip) file of one dict of tensors and plain data, no code, like a checkpoint
(hcexport.formats.checkpoint), and read by the same safe reader (zip checks, a static scan of
the pickle against the same allow-list, torch.load with weights_only=True). It is not a
deployable file: the checkpoint stays actor-only and is what every other command reads.

    format            "hcexport-snapshot/1"
    hcexport_version
    config            TrainConfig as a dict; resume refuses a command whose flags differ
    command           the command that started the run (the checkpoints keep recording it)
    step              environment steps done
    trainer           actor, critic, critic_target (state dicts), log_alpha, the three
                      optimisers' state dicts, updates, the last update's losses
    replay            transitions [size, 2 obs + act + 2] float32 (obs, act, reward, next obs,
                      not-done), and replay_transitions, its row count
    rng               numpy: the Generator's bit_generator state; torch: torch.get_rng_state()
    env               the task's physics (mj_getState, mjSTATE_INTEGRATION: time, qpos, qvel,
                      act, warm start, controls, applied forces, ...), its RandomState, the
                      episode's step count, and the current observation
    history           the evaluation log rows so far (the .train.jsonl lines)

Every field is checked before anything is resumed, and every refusal is one line naming the
snapshot's path and the field (BadSnapshot, exit 2). This module checks what needs no torch:
the container, the format string, the keys of every dict, that the whole object is a tree of
dicts, lists, tuples, scalars and tensors whose size, counted as if every shared part were
copied (what json.dumps, == and deepcopy pay), stays under MAX_NODES, and the plain-data
fields (``read``); then, once the caller has matched the config against its flags, the fields
that follow from the config (``check_run``: the step, the update count, the losses, every
history row). learn.state checks the tensors against the trainer built for the run (dtypes,
shapes, finite values, the optimisers' structure, the generators' states).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hcexport.errors import BadCheckpoint, BadInput, short_repr
from hcexport.formats import checkpoint
from hcexport.formats.fsutil import atomic_write_bytes
from hcexport.policy import text_problem

FORMAT = "hcexport-snapshot/1"
FORMAT_PREFIX = "hcexport-snapshot/"
MAX_FILE_BYTES = 8 * 1024 ** 3
"""8 GiB: a 1M-transition replay buffer of a 67-feature, 21-action task (humanoid) is 0.6 GiB."""
TOP_KEYS = ("format", "hcexport_version", "config", "command", "step", "trainer", "replay", "rng", "env",
            "history")
KEYS = {
    "trainer": ("actor", "critic", "critic_target", "log_alpha", "actor_opt", "critic_opt", "alpha_opt", "updates",
                "info"),
    "replay": ("transitions", "replay_transitions"),
    "rng": ("numpy", "torch"),
    "env": ("physics", "task_random", "step_count", "reset_next_step", "obs"),
    "env.task_random": ("kind", "key", "pos", "has_gauss", "cached_gaussian"),
}
"""The keys of every dict of the payload that is not a state dict (learn.state checks those)."""
INFO_KEYS = ("critic_loss", "actor_loss", "alpha", "assignment_entropy")
"""trainer.info, and a history row's losses after the seed steps: what SAC.update returns."""
ROW_KEYS = ("step", "mean_return", "std_return", "returns", "seeds", "subpolicy_usage", "distinct_subpolicies",
            "elapsed_s", "updates_per_s", "steps_per_s")
"""A history row's keys (learn.train's run_eval), with INFO_KEYS once the updates have begun."""
MAX_NODES = 1 << 24
"""Values in the whole payload, a shared container counted once per place it appears. A written
snapshot shares nothing and holds about 30 + 2 x episodes + d_G values per evaluation: a
million-step run evaluated every 1,000 steps at d_G 4,096 holds 4.2M. torch.save memoises
shared objects, so a file of a few kB can hold a list that holds one list twice, 44 times over
(2^44 values once expanded): without this bound the first json.dumps of it never ends."""
MAX_TEXT = 100_000
"""Characters of the command and of the version string."""
MAX_RETURN = 1e12
"""Bound on an evaluation return in the history: a dm_control return lies in [0, episode
steps]; this keeps mean +- std and the curve's arithmetic finite."""
_CONTAINERS = (dict, list, tuple)
_SCALARS = (str, int, float, bool, type(None), bytes)


class BadSnapshot(BadInput):
    """A snapshot that is missing, corrupt, unsafe or from another format (exit 2)."""


def path_for(out: Path) -> Path:
    """Where the run writing checkpoint ``out`` keeps its snapshot: model.pt -> model.snapshot.pt."""
    return Path(out).with_suffix(".snapshot.pt")


def fail(path: Path, what: str) -> BadSnapshot:
    return BadSnapshot(f"snapshot {str(path)!r}: {what}")


def write(path: Path, data: bytes) -> None:
    """Atomically: a temporary file beside ``path``, fsync, rename. A kill at any moment leaves
    either the previous snapshot or the new one, never a half-written file under this name (and
    a symbolic link planted under the name is replaced, never written through)."""
    atomic_write_bytes(Path(path), data)


def show(v: Any) -> str:
    """A value as a refusal names it, in bounded time whatever it is: short text and numbers as
    their repr, anything else by its type and length (a crafted value may be huge)."""
    if isinstance(v, (bool, float, type(None))) or (isinstance(v, int) and v.bit_length() <= 128):
        return repr(v)
    if isinstance(v, int):
        return f"an integer of {v.bit_length()} bits"
    if isinstance(v, (str, bytes)):
        return short_repr(v[:60])
    if is_tensor(v):
        return f"a tensor of shape {list(v.shape)[:8]}"
    if isinstance(v, (list, tuple)) and len(v) <= 8 and not any(isinstance(x, _CONTAINERS) for x in v):
        inner = ", ".join(show(x) for x in v)
        return f"[{inner}]" if isinstance(v, list) else f"({inner}{',' if len(v) == 1 else ''})"
    if isinstance(v, _CONTAINERS):
        return f"a {type(v).__name__} of {len(v)}"
    return f"a {type(v).__name__}"


def is_tensor(v: Any) -> bool:
    """A torch tensor, told without importing torch (this layer reads files where torch is not)."""
    return type(v).__module__.startswith("torch") and type(v).__name__ in ("Tensor", "Parameter")


class _KeyRefused(Exception):
    pass


def _children(node: Any) -> Iterator[Any]:
    if isinstance(node, dict):
        for k, v in node.items():
            if isinstance(k, bool) or not isinstance(k, (str, int)):
                raise _KeyRefused(show(k))
            yield k
            yield v
    else:
        yield from node


def _check_tree(path: Path, data: dict[str, Any]) -> None:
    """Walk the payload once, without recursion, each container once (memoised by id). Refuse a
    container that holds itself, an object that is not a dict, list, tuple, scalar or tensor, a
    dict key that is neither a string nor an integer, and more than MAX_NODES values counting a
    shared container as often as it appears; name the top-level field at fault."""
    memo: dict[int, int] = {}
    total = 0
    for top in TOP_KEYS:
        root = data[top]
        if not isinstance(root, _CONTAINERS):
            total += 1
            continue
        active = {id(root)}
        stack: list[tuple[Any, Iterator[Any]]] = [(root, _children(root))]
        sizes = [1]  # the values counted so far under each container on the stack
        try:
            while stack:
                node, todo = stack[-1]
                for child in todo:
                    if isinstance(child, _CONTAINERS):
                        known = memo.get(id(child))
                        if known is None:
                            if id(child) in active:
                                raise fail(path, f"{top} holds itself (a cyclic structure); a snapshot is a tree")
                            active.add(id(child))
                            stack.append((child, _children(child)))
                            sizes.append(1)
                            break
                        sizes[-1] += known
                    elif isinstance(child, _SCALARS) or is_tensor(child):
                        sizes[-1] += 1
                    else:
                        raise fail(path, f"{top} holds a {type(child).__name__}; a snapshot holds tensors and plain "
                                         f"data only")
                    if total + sum(sizes) > MAX_NODES:
                        raise fail(path, f"{top} holds more than {MAX_NODES:,} values once its shared parts are "
                                         f"counted where they appear (one container held many times over); a "
                                         f"snapshot the trainer writes shares nothing")
                else:
                    stack.pop()
                    active.discard(id(node))
                    memo[id(node)] = done = sizes.pop()
                    if sizes:
                        sizes[-1] += done
                    else:
                        total += done
        except _KeyRefused as e:
            raise fail(path, f"{top} has a dict key {e}; keys are strings or integers") from None


def check_plain(path: Path, value: Any, where: str) -> None:
    """``value`` is plain data, no tensor anywhere in it (a bounded walk: read() has passed
    MAX_NODES over the whole payload; the place is spelt out only for the refusal)."""
    nodes: list[tuple[int, Any]] = [(-1, where)]  # (parent, key) of every container seen
    todo = [(value, 0)]
    while todo:
        v, at = todo.pop()
        if is_tensor(v):
            trail = []
            while at >= 0:
                parent, key = nodes[at]
                trail.append(key if parent < 0 else f".{key[:40]}" if isinstance(key, str) else f"[{show(key)}]")
                at = parent
            raise fail(path, f"{''.join(reversed(trail))} is a tensor; expected plain data there")
        if isinstance(v, (dict, list, tuple)):
            for k, x in (v.items() if isinstance(v, dict) else enumerate(v)):
                nodes.append((at, k))
                todo.append((x, len(nodes) - 1))


def require_keys(path: Path, d: Any, keys: tuple[Any, ...], where: str) -> None:
    if not isinstance(d, dict):
        raise fail(path, f"{where} is {show(d)}, expected a dict")
    for k in keys:
        if k not in d:
            raise fail(path, f"missing key {where}.{k}")
    extra = sorted(show(k) for k in d if k not in keys)
    if extra:
        raise fail(path, f"unexpected key {extra[0]} in {where}")


def _integer(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any, limit: float = math.inf) -> bool:
    """A finite int or float (not a bool) of magnitude at most ``limit``."""
    if _integer(v):
        return abs(v) <= min(limit, 1e300)  # compared as an integer: no float conversion to overflow
    return isinstance(v, float) and math.isfinite(v) and abs(v) <= limit


def _text(path: Path, v: Any, where: str) -> None:
    if not isinstance(v, str):
        raise fail(path, f"{where} is {show(v)}, expected a string")
    if len(v) > MAX_TEXT:
        raise fail(path, f"{where} has {len(v):,} characters, over the limit of {MAX_TEXT:,}")
    problem = text_problem(v)
    if problem:
        raise fail(path, f"{where} {problem}")


def _check_fields(path: Path, data: dict[str, Any]) -> None:
    """The keys of every dict that is not a state dict, and the plain-data fields."""
    for key, keys in KEYS.items():
        top, _, sub = key.partition(".")
        require_keys(path, data[top][sub] if sub else data[top], keys, key)
    _text(path, data["command"], "command")
    _text(path, data["hcexport_version"], "hcexport_version")
    for where in ("config", "history"):
        check_plain(path, data[where], where)
    check_plain(path, data["rng"]["numpy"], "rng.numpy")
    tr = data["trainer"]
    if not _integer(tr["updates"]) or tr["updates"] < 0:
        raise fail(path, f"trainer.updates is {show(tr['updates'])}, expected a non-negative integer")
    info = tr["info"]
    if not isinstance(info, dict):
        raise fail(path, f"trainer.info is a {type(info).__name__}, expected a dict of the last update's losses")
    for k, v in info.items():
        if not isinstance(k, str) or not _number(v):
            raise fail(path, f"trainer.info[{show(k)}] is {show(v)}, expected a finite number under a loss's name")
    if not _integer(data["replay"]["replay_transitions"]):
        raise fail(path, f"replay.replay_transitions is {show(data['replay']['replay_transitions'])}, "
                         f"expected an integer")
    env = data["env"]
    if not _integer(env["step_count"]) or env["step_count"] < 0:
        raise fail(path, f"env.step_count is {show(env['step_count'])}, expected a non-negative integer")
    if not isinstance(env["reset_next_step"], bool):
        raise fail(path, f"env.reset_next_step is {show(env['reset_next_step'])}, expected a boolean")
    r = env["task_random"]
    if r["kind"] != "MT19937":
        raise fail(path, f"env.task_random.kind is {show(r['kind'])}, expected 'MT19937'")
    if not _integer(r["pos"]) or not 0 <= r["pos"] <= 624:
        raise fail(path, f"env.task_random.pos is {show(r['pos'])}, expected an integer 0 .. 624")
    if not _integer(r["has_gauss"]) or r["has_gauss"] not in (0, 1):
        raise fail(path, f"env.task_random.has_gauss is {show(r['has_gauss'])}, expected 0 or 1")
    if not isinstance(r["cached_gaussian"], float) or not math.isfinite(r["cached_gaussian"]):
        raise fail(path, f"env.task_random.cached_gaussian is {show(r['cached_gaussian'])}, expected a "
                         f"finite float")


def check_run(path: Path, data: dict[str, Any]) -> None:
    """The fields that follow from the run's config (which the caller has matched against its
    flags): the step, the update count, the losses, the replay's row count, and every history
    row as the trainer writes it (learn.train): one evaluation every eval_every steps below
    --steps, of eval_episodes returns on task seeds 0..N-1, and in a snapshot of the last step,
    the final evaluation's row."""
    cfg, step = data["config"], data["step"]
    if step > cfg["steps"]:
        raise fail(path, f"step is {step}, beyond the run's --steps {cfg['steps']}")
    updates = max(0, step - cfg["seed_steps"])  # one update per step after the seed steps
    if data["trainer"]["updates"] != updates:
        raise fail(path, f"trainer.updates is {show(data['trainer']['updates'])}; a run at step {step} with "
                         f"--seed-steps {cfg['seed_steps']} has made {updates}")
    info = data["trainer"]["info"]
    want = sorted(INFO_KEYS) if updates else []
    if sorted(info) != want:
        raise fail(path, f"trainer.info holds {short_repr(sorted(info), 120)}, expected {want} (the last "
                         f"update's losses)")
    if data["replay"]["replay_transitions"] != step:
        raise fail(path, f"replay.replay_transitions is {show(data['replay']['replay_transitions'])}, expected {step} "
                         f"(one transition per step)")
    every = cfg["eval_every"]
    expected = [(s, cfg["eval_episodes"]) for s in range(every, min(step, cfg["steps"] - 1) + 1, every)]
    history = data["history"]
    if step == cfg["steps"] and len(history) == len(expected) + 1:
        expected.append((step, cfg["final_eval_episodes"]))  # a snapshot taken after the final evaluation
    if len(history) != len(expected):
        raise fail(path, f"history holds {len(history)} rows; a run at step {step} evaluated every {every} "
                         f"steps has {len(expected)}")
    for i, (row, (at, episodes)) in enumerate(zip(history, expected)):
        _check_row(path, f"history[{i}]", row, at, episodes, cfg["subpolicies"], at > cfg["seed_steps"])


def _check_row(path: Path, where: str, row: Any, step: int, episodes: int, d_g: int, updated: bool) -> None:
    require_keys(path, row, ROW_KEYS + (INFO_KEYS if updated else ()), where)

    def bad(key: str, want: str) -> BadSnapshot:
        return fail(path, f"{where}.{key} is {show(row[key])}, expected {want}")

    if not _integer(row["step"]) or row["step"] != step:
        raise bad("step", f"{step}")
    for key in ("mean_return", "std_return"):
        if not _number(row[key], MAX_RETURN):
            raise bad(key, f"a finite number of magnitude at most {MAX_RETURN:g}")
    returns = row["returns"]
    if not isinstance(returns, list) or len(returns) != episodes or not all(_number(r, MAX_RETURN) for r in returns):
        raise bad("returns", f"a list of {episodes} finite returns")
    seeds = row["seeds"]
    if not isinstance(seeds, list) or not all(_integer(s) for s in seeds) or seeds != list(range(episodes)):
        raise bad("seeds", f"the task seeds 0..{episodes - 1}")
    usage = row["subpolicy_usage"]
    if not isinstance(usage, list) or len(usage) != d_g or not all(_integer(u) and u >= 0 for u in usage) \
            or not sum(usage):
        raise bad("subpolicy_usage", f"{d_g} counts of evaluation steps, not all 0")
    used = sum(u > 0 for u in usage)
    if not _integer(row["distinct_subpolicies"]) or row["distinct_subpolicies"] != used:
        raise bad("distinct_subpolicies", f"{used}, the sub-policies the usage shows")
    if not _number(row["elapsed_s"]) or row["elapsed_s"] < 0:
        raise bad("elapsed_s", "a finite number of seconds >= 0")
    for key in ("updates_per_s", "steps_per_s"):
        if row[key] is not None and (not _number(row[key]) or row[key] < 0):
            raise bad(key, "None or a finite rate >= 0")
    for key in INFO_KEYS if updated else ():
        if not _number(row[key]):
            raise bad(key, "a finite number")


def read(path: Path) -> dict[str, Any]:
    """Read a snapshot safely and check its format, its keys, its size once expanded and its
    plain-data fields; every problem is one line naming the path (BadSnapshot, exit 2)."""
    path = Path(path)
    if not path.exists():
        raise fail(path, "no such file; there is nothing to resume (run without --resume to start the run)")
    try:
        data, _ = checkpoint.read_plain(path, MAX_FILE_BYTES)
    except BadCheckpoint as e:
        text = str(e)
        prefix = f"checkpoint {str(path)!r}: "
        raise fail(path, text[len(prefix):] if text.startswith(prefix) else text) from None
    if not isinstance(data, dict):
        raise fail(path, f"holds a {type(data).__name__}, expected an hcexport snapshot dict")
    fmt = data.get("format")
    if not isinstance(fmt, str) or not fmt.startswith(FORMAT_PREFIX):
        raise fail(path, f"format is {show(fmt)}, expected {FORMAT!r}")
    if fmt != FORMAT:
        raise fail(path, f"unknown format version {fmt!r}; this hcexport reads {FORMAT!r}")
    missing = [k for k in TOP_KEYS if k not in data]
    if missing:
        raise fail(path, f"missing key {missing[0]!r}")
    extra = sorted(show(k) for k in data if k not in TOP_KEYS)
    if extra:
        raise fail(path, f"unexpected key {extra[0]}")
    _check_tree(path, data)
    for key in ("config", "trainer", "replay", "rng", "env"):
        if not isinstance(data[key], dict):
            raise fail(path, f"{key} is a {type(data[key]).__name__}, expected a dict")
    if not isinstance(data["history"], list):
        raise fail(path, f"history is a {type(data['history']).__name__}, expected a list of evaluation rows")
    step = data["step"]
    if not _integer(step) or step < 1:
        raise fail(path, f"step is {show(step)}, expected a positive integer")
    _check_fields(path, data)
    return data
