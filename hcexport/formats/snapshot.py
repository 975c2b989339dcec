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

The tensors are checked where they are used (learn.state: strict state-dict loads, shapes);
this module checks the container, the format string and the top-level keys, and names the
snapshot's path in every refusal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hcexport.errors import BadCheckpoint, BadInput
from hcexport.formats import checkpoint
from hcexport.formats.fsutil import atomic_write_bytes

FORMAT = "hcexport-snapshot/1"
FORMAT_PREFIX = "hcexport-snapshot/"
MAX_FILE_BYTES = 8 * 1024 ** 3
"""8 GiB: a 1M-transition replay buffer of a 67-feature, 21-action task (humanoid) is 0.6 GiB."""
TOP_KEYS = ("format", "hcexport_version", "config", "command", "step", "trainer", "replay", "rng", "env",
            "history")


class BadSnapshot(BadInput):
    """A snapshot that is missing, corrupt, unsafe or from another format (exit 2)."""


def path_for(out: Path) -> Path:
    """Where the run writing checkpoint ``out`` keeps its snapshot: model.pt -> model.snapshot.pt."""
    return Path(out).with_suffix(".snapshot.pt")


def fail(path: Path, what: str) -> BadSnapshot:
    return BadSnapshot(f"snapshot {str(path)!r}: {what}")


def write(path: Path, data: bytes) -> None:
    """Atomically: a temporary file beside ``path``, fsync, rename. A kill at any moment leaves
    either the previous snapshot or the new one, never a half-written file under this name."""
    atomic_write_bytes(Path(path), data)


def read(path: Path) -> dict[str, Any]:
    """Read a snapshot safely and check its format and keys; every problem is one line naming
    the path (BadSnapshot, exit 2)."""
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
        raise fail(path, f"format is {str(fmt)[:60]!r}, expected {FORMAT!r}")
    if fmt != FORMAT:
        raise fail(path, f"unknown format version {fmt!r}; this hcexport reads {FORMAT!r}")
    missing = [k for k in TOP_KEYS if k not in data]
    if missing:
        raise fail(path, f"missing key {missing[0]!r}")
    extra = sorted(str(k) for k in data if k not in TOP_KEYS)
    if extra:
        raise fail(path, f"unexpected key {extra[0]!r}")
    for key in ("config", "trainer", "replay", "rng", "env"):
        if not isinstance(data[key], dict):
            raise fail(path, f"{key} is a {type(data[key]).__name__}, expected a dict")
    if not isinstance(data["history"], list) or not isinstance(data["command"], str):
        raise fail(path, "history must be a list and command a string")
    step = data["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 1:
        raise fail(path, f"step is {str(step)[:40]!r}, expected a positive integer")
    return data
