"""An artifact's build-system packages (issue 25, item 5) are artifact files like the C: an edited
one, consistently rehashed, is refused before anything is built, by every command that reads an
artifact. A CMakeLists.txt is code that CMake runs at configure time, so the payloads are live ones:
a command run by execute_process, a compile flag the header does not need, a Zephyr module that
points its CMake elsewhere, a PlatformIO build flag; and the "packages" flag must match the files.
"""

from __future__ import annotations

import json
from pathlib import Path

from cases import Case, Env, compile_argv, explain_argv, prove_argv, verify_argv

import faults


def _append(file_name: str, text: str):
    def plant(e: Env, art: Path) -> None:
        with open(art / file_name, "a", encoding="ascii") as f:
            f.write(text.replace("CANARY", str(e.canary)))
        faults.rehash(art)
    return plant


def _library_json_flags(e: Env, art: Path) -> None:
    lib = json.loads((art / "library.json").read_text())
    lib["build"]["flags"] = ["-ffast-math", f"-include {e.canary}"]
    (art / "library.json").write_text(json.dumps(lib, indent=2) + "\n")
    faults.rehash(art)


def _packages_flag(value):
    def plant(e: Env, art: Path) -> None:
        m = json.loads((art / "manifest.json").read_text())
        m["c"]["packages"] = value
        (art / "manifest.json").write_text(json.dumps(m, indent=2))
    return plant


def _cmakelists_removed(e: Env, art: Path) -> None:
    (art / "CMakeLists.txt").unlink()
    m = json.loads((art / "manifest.json").read_text())
    del m["files"]["CMakeLists.txt"]
    (art / "manifest.json").write_text(json.dumps(m, indent=2))


FAULTS = {
    "cmakelists_runs_a_command": (_append("CMakeLists.txt", 'execute_process(COMMAND touch "CANARY")\n'), 1,
                                  r"CMakeLists\.txt: differs from what hcexport"),
    "cmakelists_adds_a_flag": (_append("CMakeLists.txt", "target_compile_options(hcexport_hc_policy INTERFACE "
                                                         "-ffast-math)\n"), 1, r"CMakeLists\.txt: differs"),
    "module_yml_points_elsewhere": (_append("module.yml", "  kconfig: ../../etc/passwd\n"), 1, r"module\.yml: differs"),
    "library_json_build_flags": (_library_json_flags, 1, r"library\.json: differs"),
    "library_properties_precompiled": (_append("library.properties", "precompiled=true\nldflags=-lcanary\n"), 1,
                                       r"library\.properties: differs"),
    "cmakelists_removed": (_cmakelists_removed, 1, r"missing \['CMakeLists\.txt'\]"),
    "packages_flag_not_a_bool": (_packages_flag("yes"), 1, r"'c\.packages' is 'yes'; expected true or false"),
}
"""name -> (plant it in a fresh artifact, exit code, what the error says)."""


def cases() -> list[Case]:
    out = []
    for name, (plant, rc, says) in FAULTS.items():
        for command, argv in (("verify", None), ("compile", compile_argv), ("explain", explain_argv),
                              ("prove", prove_argv)):
            def build(e: Env, plant=plant, argv=argv) -> list[str]:
                art = e.art()
                plant(e, art)
                return verify_argv(e, e.ckpt(), art) if argv is None else argv(e, art)
            out.append(Case(f"artifact-packages-{name}-{command}", build, rc, says))
    return out
