"""The build-system packages of an artifact (issue 25, item 5): CMakeLists.txt (a CMake INTERFACE
target hcexport::NAME, an ESP-IDF component under ESP_PLATFORM), module.yml (Zephyr), library.json
(PlatformIO) and library.properties (Arduino, flat layout).

* CMake itself builds the README's program against hcexport::hc_policy with CMake's default flags
  (no -std, no -O), through add_subdirectory of the float artifact, FetchContent of its archive
  (URL file://) and FetchContent of the int8 artifact (SOURCE_DIR), and runs it; the target adds
  nothing but the artifact's folder as an include directory (planted: an INTERFACE compile option
  is seen), and the ESP_PLATFORM branch calls idf_component_register(INCLUDE_DIRS ".") and defines
  nothing else (with a stub of ESP-IDF's function: ESP-IDF itself is not installed here).
* Zephyr, PlatformIO and Arduino are not installed here either: their manifests are parsed (YAML,
  JSON, key=value) and their fields checked against each tool's documented schema and rules.
* They are artifact files like any other: listed with their sha256, regenerated and compared by
  trusted (an edited CMakeLists.txt is refused: tests/hostile/cases_packages.py), and --no-packages
  leaves them out, the artifact still checking out.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import tarfile
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml

from hcexport import trusted
from hcexport.cli import main
from hcexport.commands.compile import calibrate_policy, compile_file, compile_policy
from hcexport.errors import BadArtifact
from hcexport.formats import artifact
from hcexport.targets.render import PACKAGES

from conftest import REPO

MODEL = REPO / "examples" / "cartpole_swingup_hc8.pt"
PROGRAM = re.compile(r"sub-policy [0-7], action\[0\] = -?\d+\.\d+\n")
ZEPHYR_KEYS = {"name", "build", "tests", "samples", "boards", "blobs"}
ZEPHYR_BUILD_KEYS = {"cmake", "kconfig", "cmake-ext", "kconfig-ext", "sysbuild-cmake", "sysbuild-kconfig",
                     "sysbuild-cmake-ext", "sysbuild-kconfig-ext", "depends", "settings"}
"""scripts/zephyr_module.py's pykwalify schema of zephyr/module.yml (a map of exactly these)."""
ARDUINO_REQUIRED = ("name", "version", "author", "maintainer", "sentence", "paragraph", "category", "url",
                    "architectures")
ARDUINO_CATEGORIES = {"Display", "Communication", "Signal Input/Output", "Sensors", "Device Control", "Timing",
                      "Data Storage", "Data Processing", "Other"}
SEMVER = re.compile(r"(0|[1-9]\d*)\.(0|[1-9]\d*)\.(0|[1-9]\d*)")


def readme_program() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    programs = [b for b in re.findall(r"```c\n(.*?)```", text, flags=re.DOTALL) if "int main" in b]
    assert len(programs) == 1
    return programs[0]


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    """{"float": the bundled cartpole compiled, "int8": the same with the integer controller}."""
    work = tmp_path_factory.mktemp("packages")
    compile_file(MODEL, work / "float")
    policy = trusted.open_artifact(work / "float").policy
    compile_policy(policy, work / "int8", quant=calibrate_policy(policy))
    return {"float": work / "float", "int8": work / "int8"}


def cmake_project(folder: Path, body: str) -> Path:
    """A CMake project of the README's program, main.c, with ``body`` making hcexport::hc_policy."""
    folder.mkdir()
    (folder / "main.c").write_text(readme_program())
    (folder / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.14...3.31)\nproject(app C)\n" + body
        + "add_executable(controller main.c)\ntarget_link_libraries(controller PRIVATE hcexport::hc_policy)\n")
    return folder


def build_and_run(folder: Path) -> str:
    """Configure (dev warnings are errors), build with CMake's defaults, run; the program's output."""
    cmake = shutil.which("cmake")
    assert cmake, "cmake missing: apt-get install -y cmake (scripts/setup.sh --dev)"
    for cmd in ([cmake, "-S", str(folder), "-B", str(folder / "b"), "-Wdev", "-Werror=dev"],
                [cmake, "--build", str(folder / "b")]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (cmd, proc.stdout[-3000:], proc.stderr[-3000:])
    run = subprocess.run([str(folder / "b" / "controller")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and PROGRAM.fullmatch(run.stdout), (run.returncode, run.stdout)
    return run.stdout


def compile_flags(folder: Path) -> dict[str, str]:
    """The C_FLAGS, C_DEFINES and C_INCLUDES CMake's Makefile generator gave main.c."""
    text = (folder / "b" / "CMakeFiles" / "controller.dir" / "flags.make").read_text()
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^(C_\w+) =(.*)$", text, flags=re.MULTILINE)}


def test_the_packages_are_artifact_files_listed_with_their_hashes(arts):
    for kind, art in arts.items():
        t = trusted.open_artifact(art)  # every file regenerated and compared, the packages too
        m = json.loads(t.files[artifact.MANIFEST])
        assert set(PACKAGES) <= set(m["files"]) and m["c"]["packages"] is True, (kind, sorted(m["files"]))
        assert not any((art / d).is_dir() for d in ("src", "zephyr", "include")), "one flat folder, no copy"


def test_cmake_add_subdirectory_builds_the_readme_program_with_cmakes_defaults(arts, tmp_path):
    project = cmake_project(tmp_path / "sub", f"add_subdirectory({arts['float']} hc_policy)\n")
    out = build_and_run(project)
    own = subprocess.run(["gcc", "-std=c99", "-O2", "-I", str(arts["float"]), str(project / "main.c"), "-o",
                          str(tmp_path / "own")], capture_output=True, text=True, timeout=120)
    assert own.returncode == 0, own.stderr
    assert subprocess.run([str(tmp_path / "own")], capture_output=True, text=True, timeout=60).stdout == out
    flags = compile_flags(project)
    # the target adds the artifact's folder to the include path, and nothing else
    assert flags == {"C_DEFINES": "", "C_INCLUDES": f"-I{arts['float']}", "C_FLAGS": ""}, flags


def test_the_flag_check_sees_a_planted_interface_option(arts, tmp_path):
    """The control of the check above: an artifact CMakeLists.txt that adds a compile option."""
    planted = tmp_path / "planted"
    shutil.copytree(arts["float"], planted)
    with open(planted / "CMakeLists.txt", "a") as f:
        f.write("target_compile_options(hcexport_hc_policy INTERFACE -ffp-contract=off)\n")
    project = cmake_project(tmp_path / "sub", f"add_subdirectory({planted} hc_policy)\n")
    build_and_run(project)
    assert "-ffp-contract=off" in compile_flags(project)["C_FLAGS"]


def test_fetchcontent_of_the_archive_and_of_the_int8_folder(arts, tmp_path):
    archive = tmp_path / "hc_policy.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(arts["float"], arcname="hc_policy")
    url = cmake_project(tmp_path / "url", "include(FetchContent)\n"
                        f"FetchContent_Declare(hc_policy URL {archive.as_uri()})\nFetchContent_MakeAvailable(hc_policy)\n")
    src = cmake_project(tmp_path / "src", "include(FetchContent)\n"
                        f"FetchContent_Declare(hc_policy SOURCE_DIR {arts['int8']})\nFetchContent_MakeAvailable(hc_policy)\n")
    float_out, int8_out = build_and_run(url), build_and_run(src)
    assert compile_flags(src)["C_FLAGS"] == "" and compile_flags(url)["C_FLAGS"] == ""
    # the same program, two controllers: the int8 one's action is the float's within its bound
    assert abs(float(float_out.split("= ")[1]) - float(int8_out.split("= ")[1])) < 1e-3, (float_out, int8_out)


def test_the_esp_idf_branch_registers_a_header_only_component(arts, tmp_path):
    """With ESP_PLATFORM set and a stub of ESP-IDF's idf_component_register, the file registers the
    folder as the include directory of a component without sources, and defines no other target."""
    stub = tmp_path / "idf"
    stub.mkdir()
    (stub / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.14...3.31)\nproject(stub NONE)\nset(ESP_PLATFORM 1)\n"
        "function(idf_component_register)\n  file(WRITE ${CMAKE_BINARY_DIR}/registered.txt \"${ARGN}\")\nendfunction()\n"
        f"add_subdirectory({arts['float']} hc_policy)\n"
        "if(TARGET hcexport::hc_policy)\n  message(FATAL_ERROR \"the plain CMake target was defined too\")\nendif()\n")
    proc = subprocess.run(["cmake", "-S", str(stub), "-B", str(stub / "b"), "-Wdev", "-Werror=dev"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (stub / "b" / "registered.txt").read_text() == "INCLUDE_DIRS;."


def test_the_zephyr_module_yml_is_zephyrs_schema_and_finds_the_cmake(arts, tmp_path):
    """module.yml parses (PyYAML's safe loader), holds only keys of Zephyr's schema, and with the
    artifact as a module's zephyr/ folder its build.cmake names the folder of the artifact's
    CMakeLists.txt (as zephyr_module.py resolves it, relative to the module)."""
    meta = yaml.safe_load((arts["float"] / "module.yml").read_text())
    assert isinstance(meta, dict) and set(meta) <= ZEPHYR_KEYS and set(meta["build"]) <= ZEPHYR_BUILD_KEYS, meta
    assert meta["name"] == "hc_policy" and re.fullmatch(r"[A-Za-z0-9_-]+", meta["name"])
    assert "kconfig" not in meta["build"]  # none shipped: zephyr_module.py refuses a kconfig that is missing
    module = tmp_path / "module"
    module.mkdir()
    shutil.copytree(arts["float"], module / "zephyr")
    assert (module / "zephyr" / "module.yml").is_file()  # where zephyr_module.py looks (MODULE_YML_PATH)
    assert (module / meta["build"]["cmake"] / "CMakeLists.txt").read_bytes() == (arts["float"] / "CMakeLists.txt").read_bytes()


def test_the_platformio_library_json(arts):
    for art in arts.values():
        lib = json.loads((art / "library.json").read_text())
        assert lib["name"] == "hc_policy" and SEMVER.fullmatch(lib["version"]), lib
        assert lib["frameworks"] == "*" and lib["platforms"] == "*" and lib["build"]["includeDir"] == "."
        headers = sorted(p.name for p in art.glob("*.h"))
        assert lib["headers"] == headers and lib["export"]["include"] == headers and "hc_policy_selftest.h" in headers
        assert lib["build"]["srcFilter"] == ["-<*>"]  # nothing to compile: the headers only


def test_the_arduino_library_properties(arts):
    """The 1.5 format (library.properties at the root) in the flat layout (no src/: the sources at
    the root), so the headers are not written twice."""
    for art in arts.values():
        lines = (art / "library.properties").read_text(encoding="ascii").splitlines()
        props = dict(line.split("=", 1) for line in lines)
        assert len(props) == len(lines) and all(k in props for k in ARDUINO_REQUIRED), props
        assert re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9 _.-]*", props["name"]) and SEMVER.fullmatch(props["version"])
        assert props["category"] in ARDUINO_CATEGORIES and props["architectures"] == "*"
        assert (art / props["includes"]).is_file() and not (art / "src").exists()
        assert all(v.isprintable() and "\\" not in v for v in props.values())


def test_no_packages_leaves_them_out_and_still_verifies(tmp_path, capsys):
    out = tmp_path / "bare"
    assert main(["compile", str(MODEL), "-o", str(out), "--no-packages"]) == 0
    listed = capsys.readouterr().out.splitlines()[0]
    assert "CMakeLists.txt" not in listed and "hc_policy_selftest.h" in listed
    assert not any((out / f).exists() for f in PACKAGES)
    m = json.loads((out / artifact.MANIFEST).read_text())
    assert "packages" not in m["c"] and not set(PACKAGES) & set(m["files"])
    assert trusted.open_artifact(out).files.keys() == {p.name for p in out.iterdir()}
    assert main(["verify", "--env", "cartpole_swingup", "--artifact", str(out), "--episodes", "1", "--max-steps",
                 "20", "--backends", "numpy,c", "--quiet"]) == 0
    # the flag and the files agree: packages claimed but absent is refused, naming them
    m["c"]["packages"] = True
    (out / artifact.MANIFEST).write_text(json.dumps(m, indent=2) + "\n")
    with pytest.raises(BadArtifact, match=r"missing \['CMakeLists.txt', 'library.json', 'library.properties', "
                                          r"'module.yml'\]"):
        trusted.open_artifact(out)
    m["c"]["packages"] = "yes"
    (out / artifact.MANIFEST).write_text(json.dumps(m, indent=2) + "\n")
    with pytest.raises(BadArtifact, match="'c.packages' is 'yes'; expected true or false"):
        trusted.open_artifact(out)


def test_every_template_ships_in_the_wheel():
    """pyproject's package-data covers every file of templates/ (the packages' included): a template
    it misses is missing from the wheel (tests/test_packaging.py builds one)."""
    import tomllib

    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "hcexport.data.templates"]
    files = [p.relative_to(REPO / "templates").as_posix() for p in (REPO / "templates").rglob("*") if p.is_file()]
    assert {f"packages/{t.split('/')[-1]}" for t in PACKAGES.values()} <= set(files)
    missed = [f for f in files if not any(fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)]
    assert missed == [], missed


def test_checkpoint_text_in_the_packages_is_inert(tmp_path):
    """The task's name is the only checkpoint text in the packages: made printable ASCII, one line,
    JSON-encoded in library.json."""
    from hcexport.formats.checkpoint import load, to_policy
    from hcexport.targets.render import render_files

    policy = to_policy(load(MODEL))
    task = dataclasses.replace(policy.task, env="x\"\n}name=evil\\ \u202e{{ 1 }}*/")
    files = render_files(dataclasses.replace(policy, task=task))
    json.loads(files["library.json"])
    props = files["library.properties"].decode("ascii").splitlines()
    assert [line.split("=")[0] for line in props] == ["name", "version", "author", "maintainer", "sentence",
                                                      "paragraph", "category", "url", "architectures", "includes"]
    assert "{{" in props[4] and b"evil" not in files["module.yml"] + files["CMakeLists.txt"]  # data, never source
