"""c_runtime/tests/test_hc_runtime.c, built and run with gcc and clang.

With the project's warnings at -O0 and -O2, and under -ffast-math and -Ofast, where the
bit-test non-finite checks must still hold (the checks that depend on IEEE sums are skipped
there by the C file itself, via __FAST_MATH__).
"""

from __future__ import annotations

import re

import pytest
from test_cgen import COMPILERS, WARNINGS, compile_c, run_exe

from hcexport.targets.c import generate as cgen

TEST_C = cgen.c_runtime_dir() / "tests" / "test_hc_runtime.c"



@pytest.mark.parametrize("flags", [["-O0"], ["-O2"], ["-O2", "-ffast-math"], ["-Ofast"]], ids=" ".join)
@pytest.mark.parametrize("compiler", COMPILERS)
def test_runtime_unit_tests(tmp_path, compiler, flags):
    exe = tmp_path / "test_hc_runtime"
    compile_c(compiler, TEST_C, exe, ["-std=c99", *flags, *WARNINGS])
    out = run_exe(exe)
    m = re.search(r"(\d+) checks, (\d+) failed", out)
    # 68 checks; under -ffast-math the 3 that depend on IEEE sums are skipped (see TEST_C).
    fast = "-ffast-math" in flags or "-Ofast" in flags
    assert m and int(m.group(2)) == 0 and int(m.group(1)) == (65 if fast else 68), out


def test_runtime_header_is_plain_c99():
    text = (cgen.c_runtime_dir() / "hc_runtime.h").read_text(encoding="ascii")
    code = re.sub(r"/\*.*?\*/", "", text, flags=re.DOTALL)
    assert re.findall(r"^\s*#\s*include\s*(.*)$", code, re.MULTILINE) == ["<stdint.h>", "<stddef.h>", "<math.h>"]
    functions = re.findall(r"^HC_INLINE\s+\w+\s+(\w+)\(", code, re.MULTILINE)
    assert functions and all(f.startswith("hc_") for f in functions)
    assert "double" not in code and "tanh(" not in code and "malloc" not in code
