import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).parent))

REPO = Path(__file__).resolve().parent.parent

# The warning flags the generated C must pass with zero warnings (issue "compile").
WARNINGS = ["-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wdouble-promotion", "-Wshadow", "-Wvla",
            "-Wstrict-prototypes", "-Wmissing-prototypes", "-Wcast-qual"]

# Agreement figures gathered by tests/test_compile.py, printed at the end of the run so that
# sub-policy flips inside the rounding bound are reported, never hidden. The suite runs on
# pytest-xdist workers (pyproject's addopts), so each worker appends its lines to a file in a
# folder the controlling process made, and the controller prints them all at the end.
_AGREEMENT_DIR = "HCEXPORT_TEST_AGREEMENT_DIR"


def _record(line: str) -> None:
    folder = os.environ.get(_AGREEMENT_DIR)
    if folder is None:  # a test module run outside pytest's session (never in the suite)
        print(line)
        return
    with open(Path(folder) / f"{os.getpid()}.txt", "a", encoding="utf-8") as f:
        f.write(line + "\n")


def record_agreement(model: str, backend: str, stats, gf) -> None:
    import numpy as np

    _record(
        f"{model:48s} {backend:6s} n={stats.steps:6d} same k={100 * stats.agree / stats.steps:8.4f}% "
        f"flips in bound={stats.flips_within_bound} unexplained={stats.flips_unexplained} "
        f"max|da|={stats.max_abs_action_diff:.2e} min margin={np.min(gf.margin()):.2e} "
        f"max bound={np.max(gf.flip_bound()):.2e}")


def record_line(line: str) -> None:
    """One more line for the end-of-run agreement section."""
    _record(line)


_KERNEL_CACHE = "HCEXPORT_CACHE"  # learn/kernels builds the trainer's C (and the tests' mutants of it) here


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # the controlling process, or a run without workers
        import tempfile

        os.environ[_AGREEMENT_DIR] = tempfile.mkdtemp(prefix="hcexport-agreement-")
        os.environ[_KERNEL_CACHE] = tempfile.mkdtemp(prefix="hcexport-kernels-")  # not the user's cache


def pytest_unconfigure(config):
    import shutil
    import tempfile

    folder = os.environ.get(_KERNEL_CACHE, "")
    if not hasattr(config, "workerinput") and folder.startswith(os.path.join(tempfile.gettempdir(), "hcexport-kernels-")):
        shutil.rmtree(folder, ignore_errors=True)


def pytest_terminal_summary(terminalreporter):
    import shutil

    folder = os.environ.get(_AGREEMENT_DIR)
    if folder is None or hasattr(terminalreporter.config, "workerinput"):
        return
    lines = sorted(line for f in sorted(Path(folder).glob("*.txt"))
                   for line in f.read_text(encoding="utf-8").splitlines())
    shutil.rmtree(folder, ignore_errors=True)
    if lines:
        terminalreporter.section("backend agreement (against the float64 bound)")
        for line in lines:
            terminalreporter.write_line(line)
