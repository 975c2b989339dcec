"""The README's C program is a program: extracted, built with the README's own build line
against a compiled artifact, and run."""

from __future__ import annotations

import re
import shlex
import subprocess

from hcexport.commands.compile import compile_file

from conftest import REPO


def _blocks(lang: str) -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.DOTALL)


def test_the_readme_c_program_builds_and_runs(tmp_path):
    programs = [b for b in _blocks("c") if "int main" in b]
    assert len(programs) == 1, "expected one complete C program in README.md"
    build = [b.strip() for b in _blocks("sh") if "main.c" in b]
    assert len(build) == 1, "expected the program's build line in README.md"
    compile_file(REPO / "examples" / "cartpole_swingup_hc8.pt", tmp_path / "out" / "cartpole")
    (tmp_path / "main.c").write_text(programs[0])
    r = subprocess.run(["sh", "-c", build[0]], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (build[0], r.stdout, r.stderr)
    assert re.fullmatch(r"sub-policy [0-7], action\[0\] = -?\d+\.\d+\n", r.stdout), r.stdout
    # the build line uses nothing but a C compiler and the artifact folder: the built-in tanh
    # needs no libm
    words = shlex.split(build[0].split("&&")[0])
    assert words[0] == "cc" and "-lm" not in words and "out/cartpole" in words
