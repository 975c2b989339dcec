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
