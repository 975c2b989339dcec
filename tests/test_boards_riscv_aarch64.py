"""The RISC-V and AArch64 boards (issue 28): `hcexport firmware --run` passes on each with the
bundled cartpole, float32 and int8, and reports its figures; `verify --backends torch,c,pil:BOARD`
passes with every PIL step bit-identical to the host C; and the planted faults: a board whose
firmware flips one bit of one action in its answer frames fails verify naming the step, a tables
CRC that does not match fails the firmware run (exit 1), a trap is reported as a FAULT, and a
missing compiler or C library names its Debian package. The int8 artifact: its firmware runs the
int8 self-test and the tables CRC on every board (Cortex-M mps2-an386 too), one int8 weight +1 in
the project's header fails the run; `verify --backends torch,c-int8,pil:mps2-an386` passes with
every board step bit-identical to c-int8, runs the int8 self-test, and fails on a one-bit flip.

    sifive-e      QEMU sifive_e, SiFive E31, rv32imac (no FPU), riscv64-unknown-elf-gcc + picolibc
    riscv32-virt  QEMU virt -cpu rv32,d=off, rv32imafc, riscv64-unknown-elf-gcc + picolibc
    aarch64-virt  QEMU virt -cpu cortex-a53, EL1 bare metal, aarch64-linux-gnu-gcc -ffreestanding -nostdlib

Each test skips, saying which package is missing, when a board's toolchain or qemu is not
installed (scripts/setup.sh --dev installs them).
"""

from __future__ import annotations

import dataclasses
import json
import re
import stat

import numpy as np
import pytest

from hcexport import trusted
from hcexport.cli import main
from hcexport.commands import firmware
from hcexport.commands.compile import compile_file
from hcexport.errors import BadInput
from hcexport.targets.firmware import build, pil
from hcexport.targets.firmware.boards import BOARDS

from conftest import REPO

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
NEW = [name for name, b in BOARDS.items() if b.arch != "cortex-m"]


def missing(board: str) -> str | None:
    """Why ``board`` cannot run here (the tool and its Debian package), or None."""
    try:
        build.tools(BOARDS[board], make_too=True)
    except BadInput as e:
        return str(e)
    return None


def needs(board: str):
    return pytest.param(board, marks=pytest.mark.skipif(missing(board) is not None, reason=missing(board) or ""))


BOARD_PARAMS = [needs(b) for b in NEW]


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    root = tmp_path_factory.mktemp("boards")
    compile_file(MODEL, root / "f32")
    compile_file(MODEL, root / "int8", precision="int8")
    return {"float32": root / "f32", "int8": root / "int8"}


def cli(capfd, *argv) -> tuple[int, str, str]:
    capfd.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code
    out, err = capfd.readouterr()
    return rc, out, err


# Plausible emulated instructions per step inside the training ranges, -Os (measured 2026-12-24:
# sifive-e 826,993 (soft float), riscv32-virt 17,703, aarch64-virt 13,481).
STEP_INSNS = {"sifive-e": (300_000, 2_000_000), "riscv32-virt": (8_000, 60_000), "aarch64-virt": (8_000, 60_000)}


@pytest.mark.parametrize("board", BOARD_PARAMS)
def test_firmware_run_passes_with_its_figures(arts, tmp_path, capfd, board):
    out, report = tmp_path / "fw", tmp_path / "fw.json"
    rc, stdout, err = cli(capfd, "firmware", arts["float32"], "--board", board, "-o", out, "--run", "--json", report)
    assert rc == 0 and not err, err
    b = BOARDS[board]
    t = b.toolchain
    assert f"on {board} ({b.core}), {t.cc} -Os, {t.libc}" in stdout and "not cycles" in stdout
    r = json.loads(report.read_text())
    assert r["pass"] and r["qemu_exit_status"] == 0 and r["qemu_machine"] == b.qemu_machine
    assert r["selftest"] == {"failed": 0, "vectors": 32, "first_failure": None}
    assert r["crc32"]["match"] and r["crc32"]["computed"] == r["crc32"]["expected"]
    # the controller's flash holds at least its weights (20,468 B of float32); its RAM is nothing
    assert 20_468 < r["flash"]["controller"] < 40_000 and r["ram"]["controller"] == 0
    assert set(r["flash"]["sections"]) == {".text", ".data"} and set(r["ram"]["sections"]) == {".data", ".bss"}
    assert 256 < r["stack_bytes"] < 2048
    assert r["timer"]["name"] == b.timer_name and r["timer"]["insns_per_tick"] == b.insns_per_tick == 1
    steps = r["steps"]
    assert steps["in_range"]["n"] == 1000 and steps["selftest"]["n"] == 32
    lo, hi = STEP_INSNS[board]
    assert lo < steps["in_range"]["min"] <= steps["in_range"]["median"] <= steps["in_range"]["max"] < hi, steps
    assert steps["selftest"]["min"] < 1000  # the NaN and Inf vectors return before the gate
    assert 0 < steps["overhead"]["max"] < 20  # the two counter reads and the call, to one instruction
    if b.fpu:  # nearly constant with an FPU
        assert steps["in_range"]["max"] - steps["in_range"]["min"] <= 0.01 * steps["in_range"]["median"]
    # the project is the board's: its compiler, C library, start-up, memory map and qemu
    makefile, readme = (out / "Makefile").read_text(), (out / "README.md").read_text()
    assert f"CC = {t.cc}\n" in makefile and f"QEMU = {t.qemu}\n" in makefile and t.startup in makefile
    assert all(f in makefile for f in (*b.cflags, *t.project_link_flags, *t.libs, "-Werror", "-ffp-contract=off"))
    assert (out / t.startup).read_bytes() == (REPO / "c_runtime" / "firmware" / t.startup).read_bytes()
    assert f"ORIGIN = 0x{b.flash_origin:08x}" in (out / "link.ld").read_text()
    assert " ".join([t.qemu, *build.qemu_args(b), "-kernel", "firmware.elf"]) in readme
    assert "## Measured" in readme and f"{steps['in_range']['median']:,}" in readme
    assert t.libc in (out / "hc_policy_device.h").read_text()
    assert (out / "hc_policy.h").read_bytes() == (arts["float32"] / "hc_policy.h").read_bytes()


@pytest.mark.parametrize("board", [needs("mps2-an386"), *BOARD_PARAMS])
def test_firmware_run_of_an_int8_artifact_passes(arts, tmp_path, capfd, board):
    """The int8 firmware runs the int8 self-test (the integer bits) and the tables CRC at start-up,
    as the float one does, and reports them the same way."""
    report = tmp_path / "q.json"
    rc, stdout, err = cli(capfd, "firmware", arts["int8"], "--board", board, "-o", tmp_path / "q", "--run", "--json",
                          report)
    assert rc == 0 and not err, err
    r = json.loads(report.read_text())
    assert r["pass"] and r["precision"] == "int8" and r["crc32"]["match"]
    assert r["crc32"]["expected"] == re.search(r"#define HC_POLICY_TABLES_CRC32 (0x[0-9a-f]{8})u",
                                               (arts["int8"] / "hc_policy.h").read_text()).group(1)
    assert r["selftest"] == {"failed": 0, "vectors": 32, "first_failure": None}
    assert 4_000 < r["flash"]["controller"] < 20_000  # int8 weights, a fifth of float32's
    assert 0 < r["flash"]["selftest_symbols"] < r["flash"]["controller"]
    steps = r["steps"]
    assert steps["in_range"]["n"] == steps["act_q"]["n"] == 1000 and steps["selftest"]["n"] == 32
    assert 5_000 < steps["act_q"]["min"] <= steps["act_q"]["median"] <= steps["act_q"]["max"] < 100_000, steps
    assert "0 of 32 vectors failed: pass" in stdout and f"{r['crc32']['computed']}, expected" in stdout
    assert "not in the int8 header" not in stdout


def add_one_to_an_int8_weight(header) -> None:
    """hc_policy_q_weight0[0] (the gate's first int8 weight) + 1, in a project's header."""
    text = header.read_text(encoding="ascii")
    start = text.index("const int8_t hc_policy_q_weight0[64 * 5] = {")
    m = re.compile(r"/\* out 0 \*/\n\s*(-?\d+),").search(text, start)
    w = int(m.group(1))
    assert -128 <= w < 127
    header.write_text(text[:m.start(1)] + str(w + 1) + text[m.end(1):], encoding="ascii")


def test_an_int8_weight_plus_one_fails_the_firmware_run(arts, tmp_path, capfd):
    """One int8 weight of the project's header +1 (its CRC macro left alone): the board's int8
    self-test and its CRC both catch it, in one line, exit 1."""
    board = next((b for b in ("mps2-an386", "riscv32-virt", "aarch64-virt") if missing(b) is None), None)
    if board is None:
        pytest.skip(missing("mps2-an386") or "")
    out = tmp_path / "fw"
    assert cli(capfd, "firmware", arts["int8"], "--board", board, "-o", out)[0] == 0
    add_one_to_an_int8_weight(out / "hc_policy.h")
    report = firmware.run_project(out, BOARDS[board], "hc_policy", timeout_s=60, int8=True)
    assert not report["pass"] and report["qemu_exit_status"] == 1
    assert report["selftest"]["failed"] > 0 and not report["crc32"]["match"], report
    capfd.readouterr()
    assert firmware.show(report) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "self-test failed" in err[0] and "CRC-32" in err[0], err


def verify_int8(tmp_path, art, board: str) -> tuple[int, dict | None]:
    report = tmp_path / "verify.json"
    rc = main(["verify", "--env", "cartpole_swingup", "--artifact", str(art), "--backends",
               f"torch,c-int8,pil:{board}", "--episodes", "1", "--max-steps", "20", "--quiet", "--json", str(report)])
    return rc, (json.loads(report.read_text()) if report.exists() else None)


FLIP_Q = """
#ifdef HC_POLICY_IMPLEMENTATION
/* Planted by tests/test_boards_riscv_aarch64.py: the fifth action answered has one bit flipped. */
static int hc_planted_act(const float *obs, float *action)
{
    static unsigned calls;
    union { float f; uint32_t u; } v;
    const int k = hc_policy_act(obs, action);
    if (++calls == 5u) {
        v.f = action[0];
        v.u ^= 1u;
        action[0] = v.f;
    }
    return k;
}
#define hc_policy_act hc_planted_act
#endif
"""


@pytest.mark.parametrize("planted", [False, True], ids=["identical", "one-bit-flipped"])
def test_pil_of_an_int8_artifact_is_bit_identical_to_c_int8(arts, tmp_path, monkeypatch, planted):
    """The board runs the int8 header; every step (k, action bits, logit bits), probe and forced
    sub-policy equals c-int8's, the CRC is the header's and the self-test verify runs is the int8
    one. Planted: the board's copy answers the fifth 'A' frame with one bit of its action flipped
    (1 ulp, within the quantisation bound against torch): only bit identity catches it."""
    board = "mps2-an386"
    if missing(board) is not None:
        pytest.skip(missing(board) or "")
    if planted:
        def plant(folder):
            with open(folder / "hc_policy.h", "a", encoding="ascii") as f:
                f.write(FLIP_Q)
        monkeypatch.setattr(pil, "HEADER_HOOK", plant)
    rc, r = verify_int8(tmp_path, arts["int8"], board)
    b = r["backends"][f"pil:{board}"]
    p = b["pil"]
    bi = p["bit_identity"]
    assert p["host"] == "c-int8" and p["tables_crc32"]["ok"] and bi["required"]
    assert r["selftest"]["precision"] == "int8" and r["selftest"]["vectors"] == 32 and r["selftest"]["failed"] == 0
    if not planted:
        assert rc == 0 and r["passed"], r["summary"]
        assert bi["passed"] and bi["identical"] == bi["steps"]
        assert bi["by_phase"]["open_loop"] == {"identical": 20, "steps": 20}
        assert bi["by_phase"]["closed_loop"] == {"identical": 20, "steps": 20}
        assert bi["by_phase"]["forced"]["steps"] == 8 * 256 and bi["by_phase"]["probes"]["steps"] > 0
        assert 5_000 < p["instructions_per_step"]["median"] < 100_000
        return
    assert rc == 1 and not r["passed"] and not bi["passed"]
    assert b["first_failure"] is None  # within the quantisation bound against torch
    assert bi["identical"] == bi["steps"] - 1
    d = bi["first_difference"]
    assert d["phase"] == "open_loop" and d["step"] == 4
    assert int(d["host_c_bits"], 16) ^ int(d["backend_bits"], 16) == 1
    assert f"pil:{board} is not bit-identical to c-int8 (the host's int8 C)" in r["summary"]


def test_verify_runs_the_int8_self_test_of_an_int8_artifact(arts, tmp_path):
    """verify's self-test of an int8 artifact is its own NAME_selftest.h (the integer bits): it
    passes as generated and fails once one int8 weight of the header it builds is +1."""
    from hcexport.commands.verify import run as verify_run
    t = trusted.open_artifact(arts["int8"])
    st = verify_run.verify_selftest(t, {"c-int8": None}, tmp_path / "a")
    assert st["precision"] == "int8" and st["failed"] == 0 and st["vectors"] == 32
    fw = tmp_path / "h"
    fw.mkdir()
    (fw / "hc_policy.h").write_bytes(t.files["hc_policy.h"])
    add_one_to_an_int8_weight(fw / "hc_policy.h")
    planted = dataclasses.replace(t, files={**t.files, "hc_policy.h": (fw / "hc_policy.h").read_bytes()})
    assert verify_run.verify_selftest(planted, {"pil:mps2-an386": None}, tmp_path / "b")["failed"] > 0


def verify(tmp_path, art, board: str, max_steps: int = 20) -> tuple[int, dict | None]:
    report = tmp_path / "verify.json"
    rc = main(["verify", "--env", "cartpole_swingup", "--artifact", str(art), "--backends", f"torch,c,pil:{board}",
               "--episodes", "1", "--max-steps", str(max_steps), "--quiet", "--json", str(report)])
    return rc, (json.loads(report.read_text()) if report.exists() else None)


@pytest.mark.parametrize("board", BOARD_PARAMS)
def test_pil_verify_is_bit_identical_to_the_host_c(arts, tmp_path, board):
    rc, r = verify(tmp_path, arts["float32"], board)
    assert rc == 0, r and r["summary"]
    p = r["backends"][f"pil:{board}"]["pil"]
    bi = p["bit_identity"]
    assert bi["passed"] and bi["required"] and bi["identical"] == bi["steps"]
    assert bi["by_phase"]["open_loop"] == {"identical": 20, "steps": 20}
    assert bi["by_phase"]["closed_loop"] == {"identical": 20, "steps": 20}
    assert bi["by_phase"]["forced"]["steps"] == 8 * 256 and bi["by_phase"]["probes"]["steps"] > 0
    assert p["tables_crc32"]["ok"] and p["core"] == BOARDS[board].core
    ins = p["instructions_per_step"]
    assert ins["steps"] == 40 and ins["resolution"] == 1.0  # one tick per instruction
    lo, hi = STEP_INSNS[board]
    assert lo < ins["min"] <= ins["median"] <= ins["max"] < hi, ins


FLIP = """
#ifdef HC_POLICY_IMPLEMENTATION
/* Planted by tests/test_boards_riscv_aarch64.py: the fifth action answered has one bit flipped. */
static int hc_planted_act(const float *obs, float *action)
{
    static unsigned calls;
    const int k = hc_policy_act(obs, action);
    if (++calls == 5u) {
        action[0] = hc_bits_float(hc_float_bits(action[0]) ^ 1u);
    }
    return k;
}
#define hc_policy_act hc_planted_act
#endif
"""


def test_a_board_that_flips_one_bit_of_one_action_fails_verify(arts, tmp_path, monkeypatch):
    """The firmware's copy of the header answers the fifth 'A' frame with the lowest bit of its
    action flipped (the host C keeps the checked header): 1 ulp, far inside the tolerance against
    torch, and the tables CRC is right; only bit identity catches it, naming the step."""
    board = next((b for b in ("riscv32-virt", "aarch64-virt", "sifive-e") if missing(b) is None), None)
    if board is None:
        pytest.skip(missing("riscv32-virt") or "")

    def plant(folder):
        with open(folder / "hc_policy.h", "a", encoding="ascii") as f:
            f.write(FLIP)

    monkeypatch.setattr(pil, "HEADER_HOOK", plant)
    rc, r = verify(tmp_path, arts["float32"], board)
    assert rc == 1 and not r["passed"]
    b = r["backends"][f"pil:{board}"]
    assert b["first_failure"] is None and b["max_abs_action_diff"] < 1e-5  # within the tolerance against torch
    p = b["pil"]
    bi = p["bit_identity"]
    assert not bi["passed"] and p["tables_crc32"]["ok"]
    assert bi["identical"] == bi["steps"] - 1  # exactly one step differs
    d = bi["first_difference"]
    assert d["episode"] == 0 and d["phase"] == "open_loop" and d["step"] == 4
    assert int(d["host_c_bits"], 16) ^ int(d["backend_bits"], 16) == 1
    assert f"pil:{board} is not bit-identical to the host C built from the same header" in r["summary"]
    assert "first at open loop episode 0 step 4:" in r["summary"]


def set_tables_crc(header, value: int) -> None:
    text = header.read_text(encoding="ascii")
    new = re.sub(r"(#define HC_POLICY_TABLES_CRC32 )0x[0-9a-f]{8}u", f"\\g<1>{value:#010x}u", text, count=1)
    assert new != text
    header.write_text(new, encoding="ascii")


@pytest.mark.parametrize("board", BOARD_PARAMS)
def test_a_wrong_crc_fails_the_firmware_run(arts, tmp_path, capfd, board):
    """The project's HC_POLICY_TABLES_CRC32 changed by one bit, the tables left alone: the
    self-test passes, the CRC check fails on the board, the run exits 1 saying so."""
    out = tmp_path / "fw"
    assert cli(capfd, "firmware", arts["float32"], "--board", board, "-o", out)[0] == 0
    expected = int(re.search(r"#define HC_POLICY_TABLES_CRC32 (0x[0-9a-f]{8})u",
                             (out / "hc_policy.h").read_text()).group(1), 16)
    set_tables_crc(out / "hc_policy.h", expected ^ 1)
    report = firmware.run_project(out, BOARDS[board], "hc_policy", timeout_s=60)
    assert not report["pass"] and report["qemu_exit_status"] == 1
    assert report["selftest"]["failed"] == 0 and not report["crc32"]["match"]
    assert int(report["crc32"]["computed"], 16) == expected and int(report["crc32"]["expected"], 16) == expected ^ 1
    capfd.readouterr()
    assert firmware.show(report) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"on {board}: the tables' CRC-32 is {expected:#010x}" in err[0], err


TRAP = "int main(void);\nint main(void)\n{\n    __builtin_trap();\n}\n"


@pytest.mark.parametrize("board", BOARD_PARAMS)
def test_a_trap_is_reported_as_a_fault(tmp_path, board):
    """An exception (ebreak on RISC-V, brk on AArch64) reaches the start-up's trap vector, which
    prints FAULT and exits 1: not a hang until the time limit."""
    (tmp_path / "trap.c").write_text(TRAP)
    b = BOARDS[board]
    elf = build.build_elf(b, [tmp_path / "trap.c"], [], tmp_path / "trap.elf")
    rc, text = build.run_qemu(b, elf, timeout_s=20)
    assert rc == 1 and "firmware: FAULT (unexpected exception)" in text, (rc, text)


def fake_tool(bin_dir, name: str, script: str) -> None:
    path = bin_dir / name
    path.write_text("#!/bin/sh\n" + script)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


@pytest.mark.parametrize("board, compiler, package", [
    ("riscv32-virt", "riscv64-unknown-elf-gcc", "gcc-riscv64-unknown-elf"),
    ("aarch64-virt", "aarch64-linux-gnu-gcc", "gcc-aarch64-linux-gnu"),
])
def test_a_missing_compiler_names_the_debian_package(arts, tmp_path, capfd, monkeypatch, board, compiler, package):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    monkeypatch.setenv("PATH", str(bin_dir))
    rc, _, err = cli(capfd, "firmware", arts["float32"], "--board", board, "-o", tmp_path / "fw", "--run")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and compiler in lines[0] and package in lines[0], err
    assert not (tmp_path / "fw").exists()


def test_a_missing_picolibc_names_its_debian_package(arts, tmp_path, capfd, monkeypatch):
    """A riscv64-unknown-elf-gcc that finds no picolibc.specs (gcc -print-file-name echoes the
    bare name): exit 2 naming picolibc-riscv64-unknown-elf, before anything is built."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake_tool(bin_dir, "riscv64-unknown-elf-gcc", 'echo "${1#-print-file-name=}"\n')
    for name in ("make", "riscv64-unknown-elf-size", "riscv64-unknown-elf-nm", "qemu-system-riscv32"):
        fake_tool(bin_dir, name, "exit 0\n")
    monkeypatch.setenv("PATH", str(bin_dir))
    rc, _, err = cli(capfd, "firmware", arts["float32"], "--board", "sifive-e", "-o", tmp_path / "fw", "--run")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert "riscv64-unknown-elf-gcc finds no picolibc.specs" in lines[0] and "picolibc-riscv64-unknown-elf" in lines[0]
    assert not (tmp_path / "fw").exists()


def test_every_board_is_listed_for_an_unknown_one(arts, tmp_path, capfd):
    rc, _, err = cli(capfd, "firmware", arts["float32"], "--board", "sifive_e", "-o", tmp_path / "fw")
    assert rc == 2 and "unknown board 'sifive_e'" in err and all(b in err for b in NEW), err


def bits(a) -> np.ndarray:
    """The float32 bits of ``a``, every NaN as 0x7fc00000: x86's default NaN is 0xffc00000, Arm's
    and RISC-V's 0x7fc00000 (as on Cortex-M; a NaN's sign is not specified by C)."""
    a = np.asarray(a, np.float32)
    return np.where(np.isnan(a), np.uint32(0x7FC00000), a.view(np.uint32))


@pytest.mark.parametrize("board", [needs("sifive-e")])  # soft float: the most unlike the host
def test_pil_acts_logits_and_forced_sub_policies_as_the_host_c_on_hostile_rows(arts, tmp_path, board):
    """Beyond the episode: NaN, Inf, -0.0, subnormals and the largest float (whose logits overflow
    to NaN) through every frame type, bit for bit against the host C but for a NaN's sign."""
    art = trusted.open_artifact(arts["float32"])
    backend = trusted.make_backend(f"pil:{board}", art, tmp_path)
    try:
        rng = np.random.default_rng(3)
        x = (2.0 * rng.standard_normal((24, backend.obs_dim))).astype(np.float32)
        specials = np.array([np.nan, np.inf, -np.inf, -0.0, 1e-45, np.finfo(np.float32).max], np.float32)
        for i, v in enumerate(specials):
            x[i, i % backend.obs_dim] = v
        a, k = backend.act(x)
        ha, hk = backend.host.act(x)
        assert np.array_equal(k, hk) and np.array_equal(bits(a), bits(ha))
        assert np.array_equal(bits(backend.logits(x)), bits(backend.host.logits(x)))
        s, c = backend.act_subpolicy(3, x)
        hs, hc = backend.host.act_subpolicy(3, x)
        assert np.array_equal(c, hc) and np.array_equal(bits(s), bits(hs))
        assert backend.tables_crc_ok and backend.hello.instructions_per_tick == 1.0
    finally:
        backend.close()


def test_the_cortex_m_boards_are_unchanged():
    """The new fields default to what the Cortex-M boards were: machine = name, flash at 0, RAM at
    0x20000000, arm-none-eabi-gcc and qemu-system-arm."""
    for name, b in BOARDS.items():
        if b.arch == "cortex-m":
            assert (b.qemu_machine, b.FLASH_ORIGIN, b.RAM_ORIGIN, b.toolchain.cc, b.toolchain.qemu) == \
                (name, 0, 0x20000000, "arm-none-eabi-gcc", "qemu-system-arm")
            assert build.startup_c(b) == build.startup_c()


@pytest.mark.parametrize("board", BOARD_PARAMS)
@pytest.mark.parametrize("status", [0, 1])
def test_mains_exit_status_is_qemus(tmp_path, board, status):
    """The start-up's SYS_EXIT: the reason in a1 on RV32, a block of reason and status on A64."""
    (tmp_path / "m.c").write_text(f"int main(void);\nint main(void)\n{{\n    return {status};\n}}\n")
    b = BOARDS[board]
    elf = build.build_elf(b, [tmp_path / "m.c"], [], tmp_path / "m.elf")
    rc, text = build.run_qemu(b, elf, timeout_s=20)
    assert rc == status and text.strip() == "", (rc, text)
