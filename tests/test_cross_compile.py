"""The generated C cross-compiles for Cortex-M0, M4 and M7 with every warning as an error, and
holds no mutable data (.data and .bss are empty): flash is code plus const tables, RAM is stack.

arm-none-eabi-gcc comes from Debian's gcc-arm-none-eabi, installed by scripts/setup.sh --dev.
"""

import shutil
import subprocess

import pytest

from hcexport.commands.compile import compile_file

from conftest import REPO, WARNINGS

CPUS = {
    "cortex-m0": ["-mcpu=cortex-m0", "-mthumb"],
    "cortex-m4f": ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"],
    "cortex-m7": ["-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv5-d16"],
}
MAIN = """#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
int controller_step(const float *obs, float *action);
int controller_step(const float *obs, float *action) { return hc_policy_act(obs, action); }
"""


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    out = tmp_path_factory.mktemp("x") / "art"
    compile_file(REPO / "examples" / "cartpole_swingup_hc8.pt", out)
    (out.parent / "main.c").write_text(MAIN)
    return out


@pytest.mark.parametrize("cpu", CPUS)
@pytest.mark.parametrize("std", ["c99", "c11"])
def test_cortex_m_builds_warning_free_with_no_mutable_data(art, cpu, std):
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc, "arm-none-eabi-gcc missing: run scripts/setup.sh --dev"
    obj = art.parent / f"main-{cpu}-{std}.o"
    subprocess.run([gcc, *CPUS[cpu], f"-std={std}", "-Os", *WARNINGS, "-I", str(art), "-c", str(art.parent / "main.c"),
                    "-o", str(obj)], check=True, capture_output=True, text=True, timeout=120)
    size = subprocess.run(["arm-none-eabi-size", "-A", str(obj)], check=True, capture_output=True, text=True).stdout
    sections = {line.split()[0]: int(line.split()[1]) for line in size.splitlines() if line.startswith(".")}
    assert sections.get(".data", 0) == 0 and sections.get(".bss", 0) == 0, sections
    assert sections[".text"] < 4096  # the code; the weights are const tables in .rodata
