"""Lint and type checks over the package, as tests (ruff and mypy, configured in pyproject.toml)."""

import subprocess
import sys

from conftest import REPO


def test_ruff():
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "hcexport", "tests", "benchmarks"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path), "hcexport"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
