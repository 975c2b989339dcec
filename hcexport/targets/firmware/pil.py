"""Processor-in-the-loop: the compiled controller on an emulated board, as a backend.

    checked C folder --build_elf(c_runtime/firmware/pil_main.c)--> pil.elf --the board's qemu (once)-->
    PilPolicy.act(obs [N, obs_dim]): one observation frame out, one answer frame back, per row, in order

The firmware (c_runtime/firmware/pil_main.c, which documents the frames) reads frames from QEMU's
standard input and writes its answers to QEMU's standard output through semihosting
(SYS_OPEN ":tt", SYS_READ, SYS_WRITE): one trap per frame, the same on every board. A frame is a
magic word, its type and length, a sequence number, the payload (float32 bits, little-endian)
and a CRC-32. The answer to an action frame carries k, the action and the ticks that
hc_policy_act took (SysTick on Cortex-M, minstret on RISC-V, PMCCNTR_EL0 on AArch64), which the
hello frame's calibration loop turns into emulated instructions (QEMU -icount shift=0: one
instruction per virtual nanosecond).

A batch (verify's open loop: an episode's observations; the probes) keeps up to WINDOW frames in
flight, still one frame per row and answered in order; the closed loop sends one observation
and waits for its action. In this 2-core VM a pipe round trip between the host and qemu takes
5-15 us when the scheduler keeps both on one core and 80-130 us when it wakes one on the other:
the window hides that from batches.

act, logits and act_subpolicy all run on the board (frame types 'A', 'L', 'S'), so verify's
tie-rule check sees the MCU's own logits and its forced sub-policies are the MCU's. ``host`` is
the host C built from the same checked header, for verify's bit-identity figure: of a
--precision int8 header, the host's c-int8 (hcexport.targets.c_fixed.build.QuantCPolicy; the
header's float API speaks the same frames, so pil_main.c builds against it unchanged).

A board that does not answer within ``timeout_s`` is killed with its whole process group
(BoardError, one line, exit 1); close() (or the context manager, or atexit as a fallback) ends
qemu.
"""

from __future__ import annotations

import atexit
import os
import select
import shutil
import signal
import struct
import subprocess
import tempfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hcexport import resources
from hcexport.errors import BadInput, HcexportError
from hcexport.policy import as_batch
from hcexport.targets.c.build import CPolicy
from hcexport.targets.c.names import FMA_RUNTIME_HEADER, CNames
from hcexport.targets.c_fixed.build import QuantCPolicy
from hcexport.targets.firmware import build
from hcexport.targets.firmware.boards import Board, check_fma

PREFIX = "pil:"
TRANSPORT = "semihosting SYS_READ/SYS_WRITE on \":tt\""
PROTOCOL = 1
MAGIC = 0x4C504348
"""The bytes "HCPL"."""
_HEADER = struct.Struct("<IHHI")  # magic, type, payload length, sequence number
_CRC = struct.Struct("<I")
_MAGIC_BYTES = _CRC.pack(MAGIC)
MAX_PAYLOAD = 4096
FAULTS = {1: "bad magic word (frame sync lost)", 2: "unknown frame type", 3: "wrong length for its type",
          4: "checksum mismatch (the frame was corrupted on the way)", 5: "out-of-order sequence number"}
"""The firmware's error frame faults (PIL_BAD_* in pil_main.c)."""
ANSWER_TIMEOUT_S = 30.0
"""How long a board may take to answer one frame (the hello frame included) before it counts
as stalled: a Cortex-M0 step takes a few milliseconds of wall time."""
OPT = "-Os"
CALIBRATION_INSTRUCTIONS = 2 * 4194304
"""The instructions of the hello frame's calibration loop (pil_main.c: CALIBRATION_LOOPS of subs
and bne), which every hello frame reports."""
SYSTICK_MAX = 0xFFFFFF
"""SysTick is a 24-bit down-counter: the most ticks one calibration can measure."""
CORE_HZ = 1_000_000_000
"""Instructions per second under -icount shift=0 (one per virtual nanosecond): SysTick, clocked by
the core or slower, cannot tick more often."""
WINDOW = 16
"""Frames a batch keeps in flight: 16 frames of 4 * (obs_dim + 5) bytes at most one way and
4 * (max(act_dim, d_G) + 6) the other, far below a pipe's 64 KiB, so neither side ever blocks
writing while the other waits for it."""

HEADER_HOOK: Callable[[Path], None] | None = None
"""Tests only: called with the firmware's private copy of the C folder before it is built, to
plant a fault (an altered literal) that the host C, built from the checked copy, does not have."""


class Int8Host(QuantCPolicy):
    """c-int8 as the host of an int8 board: act, act_subpolicy and logits_q are c-int8's; logits
    are NAME_logits' float32 bits, the ones the board answers 'L' frames with: (float)logits_q
    times NAME_LOGIT_SCALE_F in float32 (hc_q_real), zeros where the step is refused (k < 0).
    (QuantCPolicy.logits is the float64 product, for the comparison with torch.)"""

    def logits(self, obs: np.ndarray) -> np.ndarray:
        lq, k = self.logits_q(obs)
        z = lq.astype(np.float32) * np.float32(self.logit_scale)
        return np.where((k < 0)[:, None], np.float32(0), z).astype(np.float32)


class BoardError(HcexportError):
    """The emulated board failed: no answer within the limit, an error frame, a bad answer or an
    exit (exit 1)."""


def pil_board(backend: str) -> str:
    """The board of a "pil:BOARD" backend name."""
    return backend[len(PREFIX):]


def firmware_main() -> Path:
    return resources.c_runtime_dir() / "firmware" / "pil_main.c"


def encode_frame(kind: str, seq: int, payload: bytes = b"") -> bytes:
    """One frame: magic, type, length, seq, payload, CRC-32 of all before it."""
    head = _HEADER.pack(MAGIC, ord(kind), len(payload), seq) + payload
    return head + _CRC.pack(zlib.crc32(head))


@dataclass(frozen=True)
class Frame:
    kind: str
    seq: int
    payload: bytes


def decode_frame(buf: bytes | bytearray) -> tuple[Frame | None, int, bytes]:
    """(the first frame in ``buf`` or None if it is incomplete, the bytes it used, any bytes before
    its magic word). Raises ValueError for a frame that is complete but damaged."""
    start = buf.find(_MAGIC_BYTES)
    if start < 0:
        keep = max(0, len(buf) - 3)  # a magic word may be arriving
        return None, keep, bytes(buf[:keep])
    if len(buf) - start < _HEADER.size:
        return None, start, bytes(buf[:start])
    _, kind, length, seq = _HEADER.unpack_from(buf, start)
    if length > MAX_PAYLOAD:
        raise ValueError(f"a frame of length {length} (at most {MAX_PAYLOAD})")
    end = start + _HEADER.size + length + _CRC.size
    if len(buf) < end:
        return None, start, bytes(buf[:start])
    body = bytes(buf[start:end - _CRC.size])
    (crc,) = _CRC.unpack_from(buf, end - _CRC.size)
    if crc != zlib.crc32(body):
        raise ValueError(f"checksum mismatch in frame {seq} (got {crc:#010x}, computed {zlib.crc32(body):#010x})")
    return Frame(chr(kind), seq, body[_HEADER.size:]), end, bytes(buf[:start])


@dataclass
class Hello:
    protocol: int
    obs_dim: int
    act_dim: int
    num_subpolicies: int
    tables_crc32: int
    """hc_policy_tables_crc32() on the board: the tables as they are in its flash."""
    tables_crc32_expected: int
    """HC_POLICY_TABLES_CRC32, as generated."""
    calibration_instructions: int
    calibration_ticks: int

    @property
    def systick_hz(self) -> int:
        """SysTick's clock, to the nearest kHz: ticks per nanosecond of the calibration loop, each of
        whose instructions takes one virtual nanosecond under -icount shift=0 (0 when the frame
        reports no instructions; ``problem`` refuses such a frame)."""
        if self.calibration_instructions <= 0:
            return 0
        return round(1e6 * self.calibration_ticks / self.calibration_instructions) * 1000

    @property
    def instructions_per_tick(self) -> float:
        """Emulated instructions per SysTick tick (NaN for a clock ``problem`` refuses)."""
        hz = self.systick_hz
        return CORE_HZ / hz if hz > 0 else float("nan")

    def problem(self, dims: tuple[int, int, int], icount: bool, timer: str = "SysTick") -> str | None:
        """What is wrong with this hello frame for a controller of ``dims`` (obs_dim, act_dim, d_G),
        field by field, or None. Its calibration's ticks are checked only under -icount, where
        the board's ``timer`` (SysTick, 24 bits, on Cortex-M) runs on emulated time."""
        got = (self.obs_dim, self.act_dim, self.num_subpolicies)
        if self.protocol != PROTOCOL or got != dims:
            return (f"the firmware speaks protocol {self.protocol} for (obs_dim, act_dim, d_G) = {got}; "
                    f"expected {PROTOCOL} for {dims}")
        if self.calibration_instructions != CALIBRATION_INSTRUCTIONS:
            return (f"its hello frame reports {self.calibration_instructions} calibration instructions; "
                    f"pil_main.c's calibration loop runs {CALIBRATION_INSTRUCTIONS}")
        if not icount:
            return None
        ticks = self.calibration_ticks
        if ticks == 0:
            return f"its {timer} does not count (0 ticks in the calibration)"
        if timer == "SysTick" and ticks > SYSTICK_MAX:
            return f"its hello frame reports {ticks} calibration ticks; a 24-bit SysTick counts at most {SYSTICK_MAX}"
        if ticks > self.calibration_instructions:
            return (f"its {timer} ticked {ticks} times in {self.calibration_instructions} instructions, faster than "
                    f"the core's {CORE_HZ // 1_000_000} MHz under -icount shift=0")
        if self.systick_hz <= 0:
            return f"its {timer} counts at under 1 kHz ({ticks} ticks in {self.calibration_instructions} instructions)"
        return None


@dataclass
class Timing:
    """Where PIL's wall time goes (seconds)."""

    firmware_build_s: float = 0.0
    host_build_s: float = 0.0
    qemu_start_s: float = 0.0
    """From starting qemu to its hello frame (boot, tables CRC, calibration)."""
    frames: int = 0
    exchange_s: float = 0.0
    """Sum over frames of encode, write, wait for the answer and decode."""
    per_kind: dict[str, int] = field(default_factory=dict)
    seconds_by_kind: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"firmware_build_s": round(self.firmware_build_s, 3), "host_build_s": round(self.host_build_s, 3),
                "qemu_start_s": round(self.qemu_start_s, 3), "frames": self.frames,
                "exchange_s": round(self.exchange_s, 3),
                "exchange_us_per_frame": round(1e6 * self.exchange_s / self.frames, 1) if self.frames else None,
                "frames_by_type": dict(self.per_kind),
                "us_per_frame_by_type": {k: round(1e6 * self.seconds_by_kind[k] / n, 1)
                                         for k, n in self.per_kind.items() if n}}


class PilPolicy:
    """The compiled controller running on an emulated board, one frame per observation.

    Methods as hcexport.targets.c.build.CPolicy: act, logits, act_subpolicy take float32
    observations [N, obs_dim] and return k as int64 [N]. Each act call's emulated instructions
    are appended to ``step_instructions``.
    """

    def __init__(self, board: Board, elf: Path, host: CPolicy | QuantCPolicy, obs_dim: int, act_dim: int, num_subpolicies: int,
                 workdir: Path, timeout_s: float | None = None, timing: Timing | None = None,
                 icount: bool = True) -> None:
        """Start qemu on ``elf`` and read its hello frame; ``timeout_s`` defaults to ANSWER_TIMEOUT_S.
        ``icount=False`` (benchmarks only) emulates faster, but SysTick then runs on host time: no
        instruction counts are recorded."""
        self.icount = icount
        self.board, self.elf, self.host = board, Path(elf), host
        self.name = f"{PREFIX}{board.name}"
        self.obs_dim, self.act_dim, self.num_subpolicies = int(obs_dim), int(act_dim), int(num_subpolicies)
        self.timeout_s = float(ANSWER_TIMEOUT_S if timeout_s is None else timeout_s)
        self.timing = timing or Timing()
        self.step_instructions: list[int] = []
        self._seq = 0
        self._buf = bytearray()
        self._stray = b""
        self._stderr = tempfile.TemporaryFile(dir=workdir)  # what qemu says, for the error message
        started = time.perf_counter()
        self._proc: subprocess.Popen | None = subprocess.Popen(
            build.qemu_command(board, self.elf, icount=icount), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=self._stderr, bufsize=0, start_new_session=True)
        atexit.register(self.close)
        self.hello = self._read_hello()
        self.timing.qemu_start_s = time.perf_counter() - started

    @classmethod
    def build(cls, board: Board, c_dir: Path, c_name: str, obs_dim: int, act_dim: int, num_subpolicies: int,
              workdir: Path, opt: str = OPT, timeout_s: float | None = None,
              logit_scale: float | None = None) -> PilPolicy:
        """Build the host C from ``c_dir`` (the checked C), the firmware from a private copy of it,
        and start the board. ``logit_scale``: ``c_dir`` holds a --precision int8 header (its one
        logit scale); the host is then c-int8 (QuantCPolicy), the backend the board must equal."""
        if (Path(c_dir) / FMA_RUNTIME_HEADER).is_file():  # compile --fma: the board needs a hardware FMA
            check_fma(board, f"{c_name}.h")
        timing = Timing()
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        build.tools(board)
        t = time.perf_counter()
        host: CPolicy | QuantCPolicy
        if logit_scale is None:
            host = CPolicy.build(c_dir, c_name, obs_dim, act_dim, num_subpolicies, workdir / "host")
        else:
            host = Int8Host.build(c_dir, c_name, obs_dim, act_dim, num_subpolicies, logit_scale, workdir / "host")
        timing.host_build_s = time.perf_counter() - t
        t = time.perf_counter()
        fw_dir = workdir / "firmware"
        fw_dir.mkdir(exist_ok=True)
        for header in Path(c_dir).glob("*.h"):
            shutil.copyfile(header, fw_dir / header.name)
        if HEADER_HOOK is not None:
            HEADER_HOOK(fw_dir)
        names = CNames(c_name)
        defines = (f"-DHC_PIL_NAME={names.prefix}", f"-DHC_PIL_MACRO={names.macro}",
                   f'-DHC_PIL_HEADER="{names.header}"', f"-D{names.macro}_IMPLEMENTATION")
        elf = build.build_elf(board, [firmware_main()], [fw_dir], workdir / f"pil-{board.name}.elf", opt=opt,
                              extra=defines)
        timing.firmware_build_s = time.perf_counter() - t
        return cls(board, elf, host, obs_dim, act_dim, num_subpolicies, workdir, timeout_s=timeout_s, timing=timing)

    # -- the frame exchange -------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        atexit.unregister(self.close)
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
        for pipe in (proc.stdin, proc.stdout):
            if pipe is not None:
                pipe.close()

    def _qemu_said(self) -> str:
        if self._stderr.closed:
            return ""
        self._stderr.seek(0)
        lines = [ln.strip() for ln in self._stderr.read().decode("ascii", "replace").splitlines()
                 if ln.strip() and "has no peer" not in ln]
        text = (self._stray.decode("ascii", "replace").strip().splitlines() or [""])[-1]
        said = lines[-1] if lines else text
        return f": {said[:200]}" if said else ""

    def _fail(self, message: str) -> BoardError:
        """Stop qemu (its whole process group) and return the one-line error to raise."""
        proc = self._proc
        status = proc.poll() if proc is not None else None
        self._kill()
        if status is not None:
            message += f" (qemu exited with status {status}{self._qemu_said()})"
        return BoardError(f"{self.name}: {message}")

    def _send(self, frame: bytes) -> None:
        if self._proc is None or self._proc.stdin is None:
            raise BoardError(f"{self.name}: the board was closed")
        try:
            os.write(self._proc.stdin.fileno(), frame)
        except (BrokenPipeError, OSError):
            raise self._fail("qemu stopped reading frames") from None

    def _receive(self, seq: int) -> Frame:
        """The next frame from the board, which must answer frame ``seq``."""
        assert self._proc is not None and self._proc.stdout is not None
        fd = self._proc.stdout.fileno()
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                frame, used, stray = decode_frame(self._buf)
            except ValueError as e:
                raise self._fail(f"a damaged answer to frame {seq}: {e}") from None
            if stray:
                self._stray = (self._stray + stray)[-400:]
            del self._buf[:used]
            if frame is not None:
                break
            left = deadline - time.monotonic()
            ready = select.select([fd], [], [], max(left, 0.0))[0] if left > 0 else []
            if not ready:
                raise self._fail(f"no answer to frame {seq} within {self.timeout_s:g} s; qemu was stopped")
            chunk = os.read(fd, 65536)
            if not chunk:
                self._proc.wait()
                raise self._fail(f"qemu exited before answering frame {seq}")
            self._buf += chunk
        if frame.kind == "E":
            fault, got, expected = struct.unpack("<III", frame.payload[:12].ljust(12, b"\0"))
            raise self._fail(f"the board answered frame {seq} with an error: {FAULTS.get(fault, f'fault {fault}')} "
                             f"(it read sequence number {got}, expected {expected})")
        if frame.seq != seq:
            raise self._fail(f"an answer numbered {frame.seq} to frame {seq}")
        return frame

    def _read_hello(self) -> Hello:
        frame = self._receive(0)
        if frame.kind != "H" or len(frame.payload) != 32:
            raise self._fail(f"its first frame is {frame.kind!r} of {len(frame.payload)} bytes, not a hello")
        hello = Hello(*struct.unpack("<8I", frame.payload))
        timer = self.board.pil_timer_name
        problem = hello.problem((self.obs_dim, self.act_dim, self.num_subpolicies), self.icount, timer)
        if problem:
            raise self._fail(problem)
        if not self.icount:
            return hello
        expected = self.board.pil_timer_hz
        if expected and hello.systick_hz != expected:
            raise self._fail(f"its {timer} counts at {hello.systick_hz} Hz under -icount shift=0, not {expected} Hz")
        return hello

    def exchange(self, kind: str, payload: bytes = b"") -> Frame:
        """Send one frame and return the board's answer to it."""
        t = time.perf_counter()
        self._seq += 1
        frame = self.exchange_bytes(encode_frame(kind, self._seq, payload), self._seq)
        if frame.kind != kind.lower():
            raise self._fail(f"an answer of type {frame.kind!r} to a frame of type {kind!r}")
        self._count(kind, 1, time.perf_counter() - t)
        return frame

    def exchange_bytes(self, frame: bytes, seq: int) -> Frame:
        """Send ``frame`` as it is (the tests send damaged ones) and return the answer to ``seq``."""
        self._send(frame)
        return self._receive(seq)

    def _answers(self, kind: str, x: np.ndarray, width: int, ks: np.ndarray | None = None,
                 record: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame per row of ``x``, in order, up to WINDOW of them in flight: the board reads the
        next frame while the host decodes the last answer, and a batch does not wait out one
        pipe round trip per row (the firmware still answers each frame before it reads the next)."""
        n = len(x)
        out = np.empty((n, width), np.float32)
        codes = np.empty(n, np.int64)
        ticks = np.empty(n, np.int64)
        expected = 8 + 4 * width
        rows = np.ascontiguousarray(x, "<f4")
        first = self._seq + 1
        self._seq += n
        t = time.perf_counter()
        sent = 0
        for i in range(n):
            while sent < n and sent - i < WINDOW:
                payload = rows[sent].tobytes()
                if ks is not None:
                    payload = struct.pack("<i", int(ks[sent])) + payload
                self._send(encode_frame(kind, first + sent, payload))
                sent += 1
            frame = self._receive(first + i)
            if frame.kind != kind.lower():
                raise self._fail(f"an answer of type {frame.kind!r} to a frame of type {kind!r}")
            if len(frame.payload) != expected:
                raise self._fail(f"an answer of {len(frame.payload)} bytes, expected {expected}")
            codes[i], ticks[i] = struct.unpack_from("<iI", frame.payload)
            out[i] = np.frombuffer(frame.payload, "<f4", width, 8)
        self._count(kind, n, time.perf_counter() - t)
        if record and self.icount:
            ipt = self.hello.instructions_per_tick
            self.step_instructions += [int(round(v * ipt)) for v in ticks]
        return out, codes, ticks

    def _count(self, kind: str, frames: int, seconds: float) -> None:
        self.timing.frames += frames
        self.timing.exchange_s += seconds
        self.timing.per_kind[kind] = self.timing.per_kind.get(kind, 0) + frames
        self.timing.seconds_by_kind[kind] = self.timing.seconds_by_kind.get(kind, 0.0) + seconds

    def ping(self) -> float:
        """Wall seconds of one empty frame and its answer: the cost of the exchange alone."""
        t = time.perf_counter()
        self.exchange("P")
        return time.perf_counter() - t

    # -- the Policy interface ---------------------------------------------------------------

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions float32 [N, act_dim], k int64 [N]), one frame per observation, in order."""
        actions, k, _ = self._answers("A", as_batch(obs, self.obs_dim), self.act_dim, record=True)
        return actions, k

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return self._answers("L", as_batch(obs, self.obs_dim), self.num_subpolicies)[0]

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_batch(obs, self.obs_dim)
        kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),))
        if np.any((kk < np.iinfo(np.int32).min) | (kk > np.iinfo(np.int32).max)):
            raise BadInput(f"sub-policy index out of range, expected 0..{self.num_subpolicies - 1}")
        actions, codes, _ = self._answers("S", x, self.act_dim, ks=kk)
        return actions, codes

    @property
    def tables_crc_ok(self) -> bool:
        return self.hello.tables_crc32 == self.hello.tables_crc32_expected

    def close(self) -> None:
        """Ask the firmware to stop; kill qemu's process group if it does not within a second."""
        if self._proc is not None:
            try:
                self._seq += 1
                self._send(encode_frame("Q", self._seq))
                self._proc.wait(timeout=1.0)
            except (BoardError, subprocess.TimeoutExpired):
                pass
            self._kill()
        self._stderr.close()

    def __enter__(self) -> PilPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
