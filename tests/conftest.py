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
# sub-policy flips inside the rounding bound are reported, never hidden.
_AGREEMENT: list[str] = []


def record_agreement(model: str, backend: str, stats, gf) -> None:
    import numpy as np

    _AGREEMENT.append(
        f"{model:48s} {backend:6s} n={stats.steps:6d} same k={100 * stats.agree / stats.steps:8.4f}% "
        f"flips in bound={stats.flips_within_bound} unexplained={stats.flips_unexplained} "
        f"max|da|={stats.max_abs_action_diff:.2e} min margin={np.min(gf.margin()):.2e} "
        f"max bound={np.max(gf.flip_bound()):.2e}")


def pytest_terminal_summary(terminalreporter):
    if _AGREEMENT:
        terminalreporter.section("backend agreement (against the float64 bound)")
        for line in _AGREEMENT:
            terminalreporter.write_line(line)
