"""Processor-in-the-loop verify: the bundled controller on emulated Cortex-M4F (mps2-an386) and
Cortex-M0 (microbit) boards, one frame per step over semihosting; its frames, a stalled board,
a planted fault in the firmware's header and an unknown board.

No wall-clock figures are asserted here; benchmarks/bench_pil.py measures them.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys

import numpy as np
import pytest

from hcexport import trusted
from hcexport.cli import main
from hcexport.commands.compile import compile_file
from hcexport.formats import checkpoint
from hcexport.targets.firmware import boards, pil

from conftest import REPO

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
SHORT = ["--episodes", "1", "--max-steps", "100", "--quiet"]


def verify(tmp_path, *backends: str, extra=()):
    report = tmp_path / "report.json"
    rc = main(["verify", "--env", "cartpole_swingup", "--backends", ",".join(("torch", *backends)), *SHORT,
               "--json", str(report), *extra])
    return rc, (json.loads(report.read_text()) if report.exists() else None)


def gone(pid: int) -> bool:
    """No process ``pid`` (killed and reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(scope="module")
def policy():
    return checkpoint.to_policy(checkpoint.load(MODEL))


@pytest.fixture(scope="module")
def m4f(policy, tmp_path_factory):
    """A PIL backend on mps2-an386 (its ELF and host C reused to start fresh boards)."""
    art = trusted.from_policy(policy)
    backend = trusted.make_backend("pil:mps2-an386", art, tmp_path_factory.mktemp("pil"))
    yield backend
    backend.close()


def fresh(b: pil.PilPolicy, tmp_path, timeout_s: float | None = None) -> pil.PilPolicy:
    return pil.PilPolicy(b.board, b.elf, b.host, b.obs_dim, b.act_dim, b.num_subpolicies, tmp_path,
                         timeout_s=timeout_s)


@pytest.mark.parametrize("board", ["mps2-an386", "microbit"])
def test_a_short_pil_verify_passes_bit_identical_with_instruction_counts(tmp_path, board):
    name = f"pil:{board}"
    rc, r = verify(tmp_path, name)
    assert rc == 0, r and r["summary"]
    b = r["backends"][name]
    for key in ("steps", "subpolicy_agreement", "max_abs_action_diff", "flips_within_bound", "flips_unexplained",
                "returns", "first_divergence", "probe", "forced"):
        assert key in b
    assert b["steps"] == 100 and len(b["returns"]) == 1
    p = b["pil"]
    bi = p["bit_identity"]
    assert bi["passed"] and bi["identical"] == bi["steps"]
    assert bi["by_phase"]["open_loop"] == {"identical": 100, "steps": 100}
    assert bi["by_phase"]["closed_loop"] == {"identical": 100, "steps": 100}
    assert bi["by_phase"]["forced"]["steps"] == 8 * 256 and bi["by_phase"]["probes"]["steps"] > 0
    ins = p["instructions_per_step"]
    assert ins["steps"] == 200 and 0 < ins["min"] <= ins["median"] <= ins["max"]
    # one instruction per virtual ns: 25 MHz SysTick on MPS2, 16 MHz on the nRF51
    assert ins["resolution"] == pytest.approx({"mps2-an386": 40, "microbit": 62.5}[board], rel=1e-3)
    assert ins["min"] > {"mps2-an386": 10_000, "microbit": 300_000}[board]  # soft float on M0
    assert p["tables_crc32"]["ok"] and p["core"] == boards.BOARDS[board].core
    assert p["wall"]["frames"] == p["wall"]["frames_by_type"]["A"] + p["wall"]["frames_by_type"]["L"] \
        + p["wall"]["frames_by_type"]["S"]


def test_the_report_prints_bit_identity_and_instructions(tmp_path, capsys):
    """With --artifact and the host C among the backends, as the README's command runs it."""
    compile_file(MODEL, tmp_path / "art")
    rc, r = verify(tmp_path, "c", "pil:mps2-an386", extra=["--artifact", str(tmp_path / "art")])
    out = capsys.readouterr().out
    assert rc == 0 and set(r["backends"]) == {"c", "pil:mps2-an386"} and "pil" not in r["backends"]["c"]
    assert "pil:mps2-an386: 200 of 200 episode steps bit-identical to the host C" in out
    assert re.search(r"emulated instructions per step [\d,]+ / [\d,]+ / [\d,]+ over 200 steps", out)
    assert "tables CRC-32 0x" in out and "as generated" in out


def test_a_frame_corrupted_on_the_way_is_answered_with_an_error(m4f, tmp_path):
    b = fresh(m4f, tmp_path)
    x = np.zeros((1, b.obs_dim), np.float32)
    b.act(x)  # a good frame first
    frame = bytearray(pil.encode_frame("A", b._seq + 1, x.astype("<f4").tobytes()))
    frame[14] ^= 0x01  # one payload bit
    with pytest.raises(pil.BoardError, match=r"answered frame 2 with an error: checksum mismatch") as e:
        b.exchange_bytes(bytes(frame), 2)
    assert "\n" not in str(e.value) and str(e.value).startswith("pil:mps2-an386: ")
    assert b.pid is None  # the board was stopped


@pytest.mark.parametrize("damage, fault", [
    (lambda f: b"XXXX" + f[4:], "bad magic word"),
    (lambda f: f[:4] + struct.pack("<H", ord("Z")) + f[6:], "unknown frame type"),
    (lambda f: f[:6] + struct.pack("<H", 3) + f[8:], "wrong length for its type"),
], ids=["magic", "type", "length"])
def test_other_damaged_frames_are_named(m4f, tmp_path, damage, fault):
    b = fresh(m4f, tmp_path)
    frame = pil.encode_frame("A", 1, np.zeros(b.obs_dim, "<f4").tobytes())
    with pytest.raises(pil.BoardError, match=fault):
        b.exchange_bytes(damage(frame), 1)


def test_an_out_of_order_frame_is_refused(m4f, tmp_path):
    b = fresh(m4f, tmp_path)
    frame = pil.encode_frame("P", 7)
    with pytest.raises(pil.BoardError, match=r"out-of-order sequence number \(it read sequence number 7, "
                                             r"expected 1\)"):
        b.exchange_bytes(frame, 7)


def test_a_damaged_answer_is_refused_on_the_host():
    good = pil.encode_frame("a", 3, struct.pack("<iIf", 2, 800, 0.5))
    frame, used, stray = pil.decode_frame(b"noise" + good)
    assert frame == pil.Frame("a", 3, good[12:-4]) and used == 5 + len(good) and stray == b"noise"
    assert pil.decode_frame(good[:-1])[0] is None  # incomplete: wait for more
    bad = bytearray(good)
    bad[13] ^= 0x80
    with pytest.raises(ValueError, match="checksum mismatch in frame 3"):
        pil.decode_frame(bad)


def test_a_stalled_board_times_out_and_no_qemu_is_left(m4f, tmp_path):
    b = fresh(m4f, tmp_path, timeout_s=0.5)
    pid = b.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    with pytest.raises(pil.BoardError, match=r"no answer to frame 1 within 0.5 s; qemu was stopped") as e:
        b.act(np.zeros((3, b.obs_dim), np.float32))
    assert "\n" not in str(e.value) and gone(pid)


def test_a_stalled_board_fails_verify_in_one_line(tmp_path, monkeypatch, capsys):
    """The whole command: exit 1, one line on stderr, qemu's process group gone."""
    started: list[int] = []
    real = pil.PilPolicy.__init__

    def stop_after_hello(self, *a, **k):
        real(self, *a, **k)
        started.append(self.pid)
        os.kill(self.pid, signal.SIGSTOP)

    monkeypatch.setattr(pil, "ANSWER_TIMEOUT_S", 1.0)
    monkeypatch.setattr(pil.PilPolicy, "__init__", stop_after_hello)
    rc, r = verify(tmp_path, "pil:mps2-an386")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and r is None
    assert len(err) == 1 and "no answer to frame 1 within 1 s" in err[0], err
    assert started and all(gone(pid) for pid in started)


def test_closing_ends_qemu(m4f, tmp_path):
    with fresh(m4f, tmp_path) as b:
        pid = b.pid
        b.act(np.zeros((2, b.obs_dim), np.float32))
    assert pid is not None and gone(pid) and b.pid is None


ABANDONED = """
import os, signal, sys
from pathlib import Path
from hcexport.targets.c.build import CPolicy
from hcexport.targets.firmware import boards, pil
so, elf, workdir = sys.argv[1:]
b = pil.PilPolicy(boards.board("mps2-an386"), Path(elf), CPolicy(Path(so), "hc_policy", 5, 1, 8), 5, 1, 8,
                  Path(workdir))
os.kill(b.pid, signal.SIGSTOP)  # a stalled board does not end on its own when its stdin closes
print(b.pid, flush=True)
"""


def test_a_board_left_open_is_ended_at_exit(m4f, tmp_path):
    """A process that never closes its PIL backend (atexit closes it, killing a stalled qemu)."""
    proc = subprocess.run([sys.executable, "-c", ABANDONED, str(m4f.host.so_path), str(m4f.elf), str(tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert gone(int(proc.stdout.split()[0]))


def nudge_coefficient(header, k: int, feature: int, ulps: int = 16) -> None:
    """Add ``ulps`` units in the last place to coefficients[k][0][feature] in the hexadecimal
    tables of a generated header (those C reads; C++11/14 read a decimal copy)."""
    text = header.read_text(encoding="ascii")
    c_tables = text.index("\n#else\n", text.index("#if defined(__cplusplus) && __cplusplus < 201703L",
                                                  text.index("#ifdef HC_POLICY_IMPLEMENTATION")))
    block = text.index(f"{{ /* sub-policy {k} */", text.index("_coefficients[", c_tables))
    m = list(re.finditer(r"-?0x1\.[0-9a-f]*p[-+]\d+f", text[block:text.index("}", block)]))[feature]
    value = np.float32(float.fromhex(m.group(0)[:-1]))
    nudged = (value.view(np.uint32) + np.uint32(ulps)).view(np.float32)
    a, b = block + m.start(), block + m.end()
    header.write_text(text[:a] + float(nudged).hex() + "f" + text[b:], encoding="ascii")


def test_a_firmware_built_from_an_altered_literal_fails_and_names_the_step(tmp_path, policy, monkeypatch):
    """The firmware's copy of the checked header gets one coefficient 16 ulps off (the host C keeps
    the checked one): a fault too small for the tolerance against torch, caught bit for bit and
    by the firmware's tables CRC."""
    from hcexport.backends import TorchPolicy
    from hcexport.sim import envs

    ckpt = checkpoint.load(MODEL)
    first = envs.flatten(envs.load("cartpole_swingup", seed=0).reset().observation, ckpt.task.observation_keys)
    k0 = int(TorchPolicy(ckpt).act(first.astype(np.float32))[1][0])
    monkeypatch.setattr(pil, "HEADER_HOOK", lambda folder: nudge_coefficient(folder / "hc_policy.h", k0, 1))
    rc, r = verify(tmp_path, "pil:mps2-an386")
    assert rc == 1 and not r["passed"]
    b = r["backends"]["pil:mps2-an386"]
    assert b["first_failure"] is None and b["max_abs_action_diff"] < 1e-5  # within the tolerance against torch
    p = b["pil"]
    d = p["bit_identity"]["first_difference"]
    assert not p["bit_identity"]["passed"] and d["episode"] == 0 and d["phase"] == "open_loop"
    assert d["host_c_bits"] != d["backend_bits"]
    assert not p["tables_crc32"]["ok"]
    assert ("pil:mps2-an386 is not bit-identical to the host C built from the same header" in r["summary"]
            and f"first at open loop episode 0 step {d['step']}:" in r["summary"])
    assert "tables CRC-32" in r["summary"]


def test_an_unknown_board_exits_2_with_the_list_of_boards(tmp_path, capsys):
    rc, r = verify(tmp_path, "pil:nope")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and r is None and len(err) == 1
    assert "unknown board 'nope'" in err[0] and all(name in err[0] for name in boards.BOARDS)


# -- the hello frame, field by field (N17: zero calibration instructions was a ZeroDivisionError) --

FAKE_BOARD = """
import struct, sys, zlib
payload = bytes.fromhex(sys.argv[1])
head = struct.pack("<IHHI", 0x4C504348, ord("H"), len(payload), 0) + payload
sys.stdout.buffer.write(head + struct.pack("<I", zlib.crc32(head)))
sys.stdout.buffer.flush()
sys.stdin.buffer.read(1)  # the host's next frame (close's quit), its closing the pipe, or a kill
"""
"""A board process that sends one hello frame (hex payload in argv[1]) on its stdout, as
qemu-system-arm relays the firmware's; no qemu."""
GOOD_HELLO = {"protocol": pil.PROTOCOL, "obs_dim": 5, "act_dim": 1, "num_subpolicies": 8, "tables_crc32": 0x1234,
              "tables_crc32_expected": 0x1234, "calibration_instructions": pil.CALIBRATION_INSTRUCTIONS,
              "calibration_ticks": 209_715}  # 25 MHz, as MPS2's SysTick counts under -icount shift=0


def fake_board(monkeypatch, **fields):
    """qemu replaced by FAKE_BOARD sending GOOD_HELLO with ``fields`` changed."""
    payload = struct.pack("<8I", *{**GOOD_HELLO, **fields}.values())
    monkeypatch.setattr(pil.build, "qemu_command",
                        lambda board, elf, icount=True: [sys.executable, "-c", FAKE_BOARD, payload.hex()])


def start(tmp_path, icount: bool = True) -> pil.PilPolicy:
    return pil.PilPolicy(boards.board("mps2-an386"), tmp_path / "unused.elf", None, 5, 1, 8, tmp_path, icount=icount)


def test_the_calibration_count_is_pil_main_s():
    text = (REPO / "c_runtime" / "firmware" / "pil_main.c").read_text()
    loops = int(re.search(r"#define CALIBRATION_LOOPS (\d+)u", text).group(1))
    assert pil.CALIBRATION_INSTRUCTIONS == 2 * loops


def test_a_good_hello_frame_is_read(monkeypatch, tmp_path):
    fake_board(monkeypatch)
    b = start(tmp_path)
    try:
        assert b.hello.systick_hz == 25_000_000 and b.hello.instructions_per_tick == 40.0
    finally:
        b.close()


BAD_HELLOS = {
    "zero-instructions": ({"calibration_instructions": 0},
                          r"reports 0 calibration instructions; pil_main.c's calibration loop runs 8388608$"),
    "huge-instructions": ({"calibration_instructions": 2**32 - 1}, "reports 4294967295 calibration instructions"),
    "zero-ticks": ({"calibration_ticks": 0}, r"its SysTick does not count \(0 ticks in the calibration\)$"),
    "ticks-past-24-bits": ({"calibration_ticks": 2**32 - 1}, r"a 24-bit SysTick counts at most 16777215$"),
    "faster-than-the-core": ({"calibration_ticks": 9_000_000}, r"ticked 9000000 times in 8388608 instructions, faster"),
    "under-1-khz": ({"calibration_ticks": 1}, r"counts at under 1 kHz \(1 ticks in 8388608 instructions\)$"),
    "other-clock": ({"calibration_ticks": 100_000}, r"counts at 11921000 Hz under -icount shift=0, not 25000000 Hz$"),
    "other-protocol": ({"protocol": 2}, r"speaks protocol 2 for .* expected 1 for \(5, 1, 8\)$"),
    "other-dims": ({"obs_dim": 2**32 - 1}, r"= \(4294967295, 1, 8\); expected 1 for \(5, 1, 8\)$"),
}


@pytest.mark.parametrize("name", BAD_HELLOS)
def test_a_bad_hello_frame_is_one_line_and_qemu_is_stopped(monkeypatch, tmp_path, name):
    fields, says = BAD_HELLOS[name]
    fake_board(monkeypatch, **fields)
    started: list[int] = []
    real = pil.subprocess.Popen

    def popen(*a, **k):
        started.append(real(*a, **k))
        return started[-1]

    monkeypatch.setattr(pil.subprocess, "Popen", popen)
    with pytest.raises(pil.BoardError, match=says) as e:
        start(tmp_path)
    assert str(e.value).startswith("pil:mps2-an386: ") and "\n" not in str(e.value)
    assert started and all(p.poll() is not None for p in started)  # killed and reaped


def test_without_icount_the_calibration_count_is_still_checked(monkeypatch, tmp_path):
    fake_board(monkeypatch, calibration_instructions=0, calibration_ticks=0)
    with pytest.raises(pil.BoardError, match="reports 0 calibration instructions"):
        start(tmp_path, icount=False)
    assert pil.Hello(**{**GOOD_HELLO, "calibration_instructions": 0}).instructions_per_tick != 1.0  # NaN, no error


def test_a_zero_calibration_hello_fails_verify_in_one_line(tmp_path, monkeypatch, capsys):
    """The whole command, as N17 reported it (a 38-line ZeroDivisionError): exit 1, one line."""
    fake_board(monkeypatch, calibration_instructions=0)
    rc, r = verify(tmp_path, "pil:mps2-an386")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and r is None
    assert len(err) == 1 and "reports 0 calibration instructions" in err[0], err


def test_the_timing_of_no_frames_divides_by_nothing():
    t = pil.Timing(per_kind={"A": 0}, seconds_by_kind={"A": 0.0})
    assert t.to_json()["us_per_frame_by_type"] == {} and t.to_json()["exchange_us_per_frame"] is None
