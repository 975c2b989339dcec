"""The command line: subcommands listed, usage errors exit 2 with one line."""

import subprocess
import sys

from hcexport.cli import main


def test_help_lists_the_subcommands():
    r = subprocess.run([sys.executable, "-m", "hcexport", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for command in ("train", "compile", "verify", "explain", "evaluate"):
        assert command in r.stdout


def test_usage_errors_exit_2(capsys):
    assert main([]) == 2
    capsys.readouterr()
    for argv in (["frobnicate"], ["compile"], ["verify"], ["train", "--steps", "many", "-o", "x.pt"]):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
        assert rc == 2, argv
        assert len(capsys.readouterr().err.strip().splitlines()) == 1, argv


def test_explain_of_a_missing_model_exits_2(tmp_path, capsys):
    assert main(["explain", str(tmp_path / "nope.pt"), "-o", str(tmp_path / "out")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_help_imports_no_torch_onnx_or_dm_control():
    """`hcexport --help` and `hcexport train --help` stay light: the train flags come from the
    torch-free hcexport.learn.config (python -X importtime lists every module imported)."""
    for argv in (["--help"], ["train", "--help"], ["verify", "--help"]):
        r = subprocess.run([sys.executable, "-X", "importtime", "-m", "hcexport", *argv], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr[-500:]
        modules = {line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
        heavy = sorted(m for m in modules if m.split(".")[0] in ("torch", "onnx", "onnxruntime", "dm_control", "mujoco"))
        assert heavy == [], (argv, heavy[:5])


def test_compile_of_a_bundled_checkpoint_imports_no_torch_onnx_or_dm_control(tmp_path):
    """Reading the checkpoint (hcexport's own weights-only unpickler), writing gate.onnx (the
    protobuf written field by field) and the sensor contract (hcexport.sim.recorded) need none
    of them; the artifact is still what verify regenerates (tests/test_recorded_contracts.py,
    tests/test_onnx_export.py)."""
    from conftest import REPO

    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "hcexport", "compile",
                        str(REPO / "examples" / "cartpole_swingup_hc8.pt"), "--target", "c", "-o", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    modules = {line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in modules if m.split(".")[0] in ("torch", "onnx", "onnxruntime", "dm_control", "mujoco",
                                                             "scipy", "ml_dtypes"))
    assert heavy == [], heavy[:5]
    assert (tmp_path / "o" / "gate.onnx").is_file()


def test_every_flag_of_every_command_shows_a_help_text():
    from hcexport.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        for action in p._actions:
            assert action.help, f"hcexport {name} {action.option_strings or action.dest} has no help text"
