"""`hcexport firmware`: the project builds with make on every Cortex-M board without warnings, runs
under qemu-system-arm with its self-test and CRC passing, and reports plausible figures (the RISC-V
and AArch64 boards: tests/test_boards_riscv_aarch64.py); and the
failures: a header altered in the project (the board's self-test and CRC catch it), a tampered
artifact (refused before anything is written), an unknown board, a missing compiler, a board
that never answers (stopped, no qemu left).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from test_cortex_m import flip_coefficient_sign

from hcexport.cli import main
from hcexport.commands import firmware
from hcexport.commands.compile import compile_file
from hcexport.errors import CompileError
from hcexport.targets.firmware import build, project
from hcexport.targets.firmware.boards import BOARDS

import faults
from conftest import REPO
from factories import random_checkpoint

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
CORTEX_M = [name for name, b in BOARDS.items() if b.arch == "cortex-m"]


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    out = tmp_path_factory.mktemp("fw") / "cartpole"
    compile_file(MODEL, out)
    return out


def cli(capfd, *argv) -> tuple[int, str, str]:
    capfd.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code
    out, err = capfd.readouterr()
    return rc, out, err


@pytest.mark.parametrize("board", CORTEX_M)
def test_project_builds_with_make_without_warnings(art, tmp_path, capfd, board):
    out = tmp_path / "fw"
    rc, stdout, err = cli(capfd, "firmware", art, "--board", board, "-o", out)
    assert rc == 0 and not err, err
    names = {p.name for p in out.iterdir()}
    assert names == {"main.c", "startup.c", "hc_measure.c", "hc_measure.h", "link.ld", "Makefile", "README.md",
                     "hc_policy.h", "hc_runtime.h", "hc_policy_selftest.h", "hc_policy_vectors.h"}
    for h in ("hc_policy.h", "hc_runtime.h", "hc_policy_selftest.h"):  # the checked bytes
        assert (out / h).read_bytes() == (art / h).read_bytes()
    assert (out / "startup.c").read_bytes() == (REPO / "c_runtime" / "firmware" / "startup.c").read_bytes()
    readme = (out / "README.md").read_text()
    assert "make\n" + " ".join(["qemu-system-arm", *build.qemu_args(BOARDS[board]), "-kernel", "firmware.elf"]) in readme
    makefile = (out / "Makefile").read_text()
    assert "--specs=nano.specs" in makefile and "-Wl,--gc-sections" in makefile and "-Werror" in makefile
    assert "\n\t$(CC) $(CFLAGS) $(LDFLAGS)" in makefile  # recipes start with a tab
    proc = subprocess.run(["make", "-C", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in (proc.stdout + proc.stderr).lower(), proc.stdout + proc.stderr
    assert (out / "firmware.elf").is_file() and (out / "baseline.elf").is_file()


def test_timed_observations_lie_inside_the_training_ranges(art, tmp_path):
    from hcexport import trusted

    policy = trusted.open_artifact(art).policy
    obs, label, source = project.timing_observations(policy)
    assert obs.shape == (1000, policy.obs_dim) and obs.dtype == np.float32 and label == "in_range"
    assert (obs >= policy.ranges.min.astype(np.float32)).all() and (obs <= policy.ranges.max.astype(np.float32)).all()
    # every feature's range is covered, not one corner of it
    assert (obs.max(axis=0) - obs.min(axis=0) > 0.9 * (policy.ranges.max - policy.ranges.min)).all()
    # no ranges: standard normal x 2
    ckpt = random_checkpoint(tmp_path / "r.pt", obs_dim=3, act_dim=2, num_subpolicies=2, gate_hidden=(4,), seed=1)
    compile_file(ckpt, tmp_path / "r")
    bare = trusted.open_artifact(tmp_path / "r").policy
    assert bare.ranges is None
    obs, label, source = project.timing_observations(bare)
    assert label == "random" and "standard normal x 2" in source and 1.5 < obs.std() < 2.5


# Plausible figures per board: emulated instructions per step inside the training ranges.
STEP_INSNS = {"mps2-an386": (8_000, 60_000), "mps2-an500": (8_000, 60_000),  # 12,960 at -Os, blocked kernel
              "mps2-an385": (200_000, 1_000_000), "microbit": (400_000, 2_000_000)}


@pytest.mark.parametrize("board", CORTEX_M)
def test_run_on_the_board_passes_and_reports_its_figures(art, tmp_path, capfd, board):
    out, report = tmp_path / "fw", tmp_path / "fw.json"
    rc, stdout, err = cli(capfd, "firmware", art, "--board", board, "-o", out, "--run", "--json", report)
    assert rc == 0 and not err, err
    assert "emulated instructions" in stdout and "not cycles" in stdout
    r = json.loads(report.read_text())
    assert r["pass"] and r["qemu_exit_status"] == 0
    assert r["selftest"] == {"failed": 0, "vectors": 32, "first_failure": None}
    assert r["crc32"]["match"] and r["crc32"]["computed"] == r["crc32"]["expected"]
    assert r["unit"] == "emulated instructions (QEMU -icount), not cycles"
    # the controller's flash holds at least its weights (20,468 B of float32); its RAM is nothing
    assert 20_468 < r["flash"]["controller"] < 40_000 and r["flash"]["controller"] >= r["flash"]["controller_symbols"]
    assert r["ram"]["controller"] == 0 and r["ram"]["total"] == r["ram"]["baseline"]
    assert 512 < r["stack_bytes"] < 2048  # two 256-byte scratch buffers and a frame
    b = BOARDS[board]
    assert r["timer"]["insns_per_tick"] == b.insns_per_tick == {"systick": 40, "nrf51-timer0": 62.5}[b.timer]
    steps = r["steps"]
    assert steps["in_range"]["n"] == 1000 and steps["selftest"]["n"] == 32 and steps["all"]["n"] == 1032
    lo, hi = STEP_INSNS[board]
    for s in ("selftest", "in_range"):
        assert steps[s]["min"] <= steps[s]["median"] <= steps[s]["max"], steps
    assert lo < steps["in_range"]["min"] and steps["in_range"]["max"] < hi, steps
    assert steps["selftest"]["min"] < 1000  # the NaN and Inf vectors return before the gate
    assert steps["overhead"]["max"] <= b.insns_per_tick  # the timer reads: less than a tick
    if b.fpu:  # nearly constant with an FPU
        assert steps["in_range"]["max"] - steps["in_range"]["min"] <= 0.01 * steps["in_range"]["median"]
    readme = (out / "README.md").read_text()
    assert "## Measured" in readme and f"{steps['in_range']['median']:,}" in readme
    # the measured figures as macros, beside the untouched hc_policy.h
    device = (out / "hc_policy_device.h").read_text()
    macros = dict(re.findall(r"#define HC_POLICY_DEVICE_(\w+) (\S+)", device))
    assert macros["BOARD"] == f'"{board}"' and int(macros["STACK_BYTES"]) == r["stack_bytes"]
    assert int(macros["FLASH_BYTES"]) == r["flash"]["controller"] and int(macros["RAM_BYTES"]) == 0
    assert [int(macros[f"STEP_INSNS_{q}"]) for q in ("MIN", "MEDIAN", "MAX")] == \
        [steps["in_range"][q] for q in ("min", "median", "max")]
    assert (out / "hc_policy.h").read_bytes() == (art / "hc_policy.h").read_bytes()


def test_a_header_altered_in_the_project_fails_on_the_board(art, tmp_path, capfd):
    """The project's copy of hc_policy.h edited after it was written: make builds it, and the
    board's self-test and tables CRC catch it; the report says so and exits 1."""
    out = tmp_path / "fw"
    assert cli(capfd, "firmware", art, "--board", "mps2-an386", "-o", out)[0] == 0
    flip_coefficient_sign(out / "hc_policy.h", 0, 1)
    report = firmware.run_project(out, BOARDS["mps2-an386"], "hc_policy", timeout_s=60)
    assert not report["pass"] and not report["crc32"]["match"] and report["selftest"]["failed"] > 0, report
    assert report["qemu_exit_status"] == 1
    capfd.readouterr()
    assert firmware.show(report) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "self-test failed" in err[0] and "CRC-32" in err[0], err


@pytest.mark.parametrize("rehash", [False, True], ids=["hash", "regenerated"])
def test_a_tampered_artifact_is_refused_before_anything_is_built(art, tmp_path, capfd, rehash):
    bad = tmp_path / "bad"
    shutil.copytree(art, bad)
    flip_coefficient_sign(bad / "hc_policy.h", 0, 1)
    if rehash:  # the manifest's hashes rewritten too: only the regeneration can tell
        faults.rehash(bad)
    out = tmp_path / "fw"
    rc, _, err = cli(capfd, "firmware", bad, "--board", "microbit", "-o", out, "--run")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1, err
    assert ("differs from what hcexport" if rehash else "sha256") in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".fw.*"))


def test_an_unknown_board_gets_the_list_of_boards(art, tmp_path, capfd):
    rc, _, err = cli(capfd, "firmware", art, "--board", "stm32f4", "-o", tmp_path / "fw")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "stm32f4" in lines[0], err
    assert all(b in lines[0] for b in BOARDS)
    assert not (tmp_path / "fw").exists()


def test_a_missing_compiler_names_the_debian_package(art, tmp_path, capfd, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in ("make", "qemu-system-arm", "arm-none-eabi-size", "arm-none-eabi-nm"):
        os.symlink(shutil.which(name), bin_dir / name)
    monkeypatch.setenv("PATH", str(bin_dir))
    rc, _, err = cli(capfd, "firmware", art, "--board", "mps2-an386", "-o", tmp_path / "fw", "--run")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "arm-none-eabi-gcc" in lines[0] and "gcc-arm-none-eabi" in lines[0], err
    assert not (tmp_path / "fw").exists()


HANG = "int main(void);\nint main(void)\n{\n    for (;;) {\n    }\n}\n"


def test_a_board_that_never_answers_is_stopped_with_its_qemu(tmp_path, monkeypatch):
    started = []
    popen = subprocess.Popen

    def recording(*args, **kwargs):
        started.append(popen(*args, **kwargs))
        return started[-1]

    (tmp_path / "hang.c").write_text(HANG)
    b = BOARDS["microbit"]
    elf = build.build_elf(b, [tmp_path / "hang.c"], [], tmp_path / "hang.elf")
    monkeypatch.setattr(build.subprocess, "Popen", recording)
    with pytest.raises(CompileError) as e:
        build.run_qemu(b, elf, timeout_s=1.5)
    assert re.fullmatch(r"microbit did not finish within 1\.5 s; qemu was stopped", str(e.value))
    (proc,) = started
    assert proc.returncode is not None  # reaped
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)  # nothing of its process group is left


def test_a_hung_project_is_one_line_and_exit_1(art, tmp_path, capfd, monkeypatch):
    """The command's run path with a main.c that never returns: one line, exit 1, no DIR."""
    real = project.Project.files

    def hanging(self, *args, **kwargs):
        files = real(self, *args, **kwargs)
        files["main.c"] = HANG.encode()
        return files

    monkeypatch.setattr(project.Project, "files", hanging)
    out = tmp_path / "fw"
    rc, _, err = cli(capfd, "firmware", art, "--board", "mps2-an386", "-o", out, "--run", "--timeout", "1")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "did not finish within 1 s; qemu was stopped" in lines[0], err
    assert not out.exists() and not list(tmp_path.glob(".fw.*"))


def test_an_existing_project_needs_force(art, tmp_path, capfd):
    out = tmp_path / "fw"
    assert cli(capfd, "firmware", art, "--board", "microbit", "-o", out)[0] == 0
    (out / "main.c").write_text("edited")
    rc, _, err = cli(capfd, "firmware", art, "--board", "microbit", "-o", out)
    assert rc == 2 and "already exists; pass --force" in err and (out / "main.c").read_text() == "edited"
    rc, _, err = cli(capfd, "firmware", art, "--board", "microbit", "-o", out, "--force", "--opt", "-O2")
    assert rc == 0 and (out / "main.c").read_text() != "edited", err
    assert "OPT = -O2\n" in (out / "Makefile").read_text()


def test_an_artifact_without_c_is_refused(tmp_path, capfd):
    compile_file(MODEL, tmp_path / "onnx", target="onnx")
    rc, _, err = cli(capfd, "firmware", tmp_path / "onnx", "--board", "microbit", "-o", tmp_path / "fw")
    assert rc == 2 and "holds no C; compile it with --target c" in err and not (tmp_path / "fw").exists(), err


def test_a_c_name_that_would_replace_a_project_file_is_refused(tmp_path, capfd):
    ckpt = random_checkpoint(tmp_path / "r.pt", obs_dim=3, act_dim=1, num_subpolicies=2, gate_hidden=(4,), seed=2)
    compile_file(ckpt, tmp_path / "art", name="hc_measure")
    rc, _, err = cli(capfd, "firmware", tmp_path / "art", "--board", "microbit", "-o", tmp_path / "fw")
    assert rc == 2 and "C name 'hc_measure' makes hc_measure.h, a file the" in err and not (tmp_path / "fw").exists(), err
