"""The Python API (issue 27, hcexport.api): the snippet of the issue runs as written in a fresh virtual
environment; each function runs its command's code path (the same bytes as the command line); bad
input raises the HcexportError class whose exit code the command exits with, never SystemExit."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

import hcexport
from hcexport import api
from hcexport.cli import main
from hcexport.errors import BadArtifact, BadCheckpoint, BadInput, FileError, HcexportError
from hcexport.resources import examples_dir

from conftest import REPO

CKPT = examples_dir() / "cartpole_swingup_hc8.pt"
SNIPPET = '''import hcexport
policy = hcexport.load("examples/cartpole_swingup_hc8.pt")   # checkpoint or artifact folder
art = hcexport.compile(policy, "out/cartpole", target="c")    # returns the artifact
report = hcexport.verify(art, env="cartpole_swingup", episodes=3)
assert report.passed
verdicts = hcexport.prove(policy)
hcexport.explain(policy, "out/card")
'''
HEAVY = ("torch", "onnx", "onnxruntime", "dm_control", "mujoco", "scipy")


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_the_snippet_is_the_docs_one():
    assert SNIPPET in (REPO / "docs" / "api.md").read_text()


def test_the_snippet_runs_as_written_in_a_fresh_venv(tmp_path):
    """A wheel of the checkout (built from a copy of it) installed (no network, no dependencies) in a new virtual environment
    whose only other packages are this one's dependencies (a .pth line naming their folder); the
    snippet runs from a folder holding examples/, and its artifact is the command line's, byte for byte."""
    src = tmp_path / "src"  # a copy: setuptools builds in the source folder, and test_packaging builds from REPO
    for name in ("hcexport", "templates", "c_runtime", "examples"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path / "dist"), str(src)], check=True, timeout=300)
    wheel = next((tmp_path / "dist").glob("hcexport-*.whl"))
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}  # nothing but the venv
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, timeout=300, env=env)
    here = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # The dependencies' folder as a plain path: its .pth files (this checkout's editable hook) are not run.
    (here / "deps.pth").write_text("".join(p + "\n" for p in site.getsitepackages()))
    work = tmp_path / "work"
    (work / "examples").mkdir(parents=True)
    shutil.copy(CKPT, work / "examples")
    (work / "snippet.py").write_text(SNIPPET + "print(hcexport.__file__, sorted(v['verdict'] for v in verdicts))\n")
    r = subprocess.run([str(py), "snippet.py"], cwd=work, capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    where, verdicts = r.stdout.strip().splitlines()[-1].split(" ", 1)
    assert Path(where).is_relative_to(here), where  # the installed package ran, not the checkout
    assert "reachable" in verdicts
    assert main(["compile", str(CKPT), "--target", "c", "-o", str(tmp_path / "cli")]) == 0
    assert _files(work / "out" / "cartpole") == _files(tmp_path / "cli")
    usage = json.loads((work / "out" / "card" / "usage.json").read_text())
    assert usage["env"] == "cartpole_swingup" and (work / "out" / "card" / "card.html").is_file()


def test_import_hcexport_is_light_and_compile_imports_no_torch(tmp_path):
    """`import hcexport` imports no command and nothing heavy; the API's compile of a checkpoint
    imports no torch, onnx or simulator, as the command's does (tests/test_cli.py)."""
    probe = ("import sys, hcexport; heavy = %r; "
             "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy or m.startswith('hcexport.'))); "
             "hcexport.compile(hcexport.load(sys.argv[1]), sys.argv[2]); "
             "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))").replace("%r", repr(HEAVY))
    r = subprocess.run([sys.executable, "-c", probe, str(CKPT), str(tmp_path / "o")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-1000:]
    at_import, after_compile = r.stdout.strip().splitlines()
    assert at_import == "[]"
    assert after_compile == "[]"
    assert (tmp_path / "o" / "hc_policy.h").is_file()


def test_the_api_is_at_the_top_and_in_dir():
    for name in ("load", "compile", "verify", "prove", "explain"):
        assert getattr(hcexport, name) is getattr(api, name)
        assert name in dir(hcexport)


@pytest.mark.parametrize("source", ["cartpole_swingup_hc8.pt", "cartpole_swingup_hc8_tree.pt"])
def test_compile_writes_what_the_command_writes(tmp_path, source):
    path = examples_dir() / source
    art = hcexport.compile(hcexport.load(path), tmp_path / "api", target="c")
    assert main(["compile", str(path), "--target", "c", "-o", str(tmp_path / "cli")]) == 0
    assert _files(tmp_path / "api") == _files(tmp_path / "cli")
    assert (art.out_dir, art.source, art.source_kind) == (tmp_path / "api", path, "checkpoint")
    assert art.files == tuple(sorted(_files(tmp_path / "cli")))
    again = hcexport.compile(str(tmp_path / "api"), tmp_path / "from_artifact", target="onnx")  # an artifact source
    assert again.source_kind == "artifact" and again.policy.env == "cartpole_swingup"


def test_verify_prove_and_explain_answer_as_the_commands(tmp_path):
    art = hcexport.compile(CKPT, tmp_path / "art")
    report = hcexport.verify(art, episodes=1, max_steps=20, workers=1)
    assert report.passed and report.summary() == "" and report.report["env"] == "cartpole_swingup"
    assert sorted(report.report["backends"]) == ["c", "onnx"]
    by_path = hcexport.verify(str(tmp_path / "art"), episodes=1, max_steps=20, workers=1)  # the task read off it
    assert by_path.passed and by_path.report["env"] == "cartpole_swingup"
    proof = hcexport.prove(art.out_dir, time_limit=30, samples=2000, episodes=0, backends=["numpy"])
    assert len(proof) == 8 and [v["k"] for v in proof] == list(range(8)) and proof[6] == proof.verdicts[6]
    assert proof.reachable == [v["k"] for v in proof if v["verdict"] == "reachable"]
    assert proof.report["witness_backends"].keys() == {"numpy"}
    out = hcexport.explain(art.out_dir, tmp_path / "card", episodes=1, max_steps=20)
    assert "card.html" in out["files"] and out["backend"] == "c"


def _tampered(tmp_path: Path) -> Path:
    art = hcexport.compile(CKPT, tmp_path / "t")
    data = bytearray((art.out_dir / "coefficients.npy").read_bytes())
    data[-1] ^= 1
    (art.out_dir / "coefficients.npy").write_bytes(bytes(data))
    return art.out_dir


BAD = {  # what the function is given -> the class it raises, the command's exit code, the message
    "missing checkpoint": (lambda t: api.load(t / "nope.pt"), BadCheckpoint, 2, "no such file"),
    "not a path": (lambda t: api.load(42), BadInput, 2, "the source is 42; expected a path"),
    "folder, no manifest": (lambda t: api.load(t), BadInput, 2, "no manifest.json"),
    "tampered artifact": (lambda t: api.load(_tampered(t)), BadArtifact, 1, "the file was changed"),
    "unknown target": (lambda t: api.compile(CKPT, t / "o", target="rust"), BadInput, 2, "rust"),
    "unknown precision": (lambda t: api.compile(CKPT, t / "o", precision="int4"), BadInput, 2, "int4"),
    "output exists": (lambda t: api.compile(CKPT, t), BadInput, 2, "already exists"),
    "output through a file": (lambda t: api.compile(CKPT, t / "f.txt" / "x" / "o"), FileError, 1, "Not a directory"),
    "policy not a path": (lambda t: api.compile(None, t / "o"), BadInput, 2, "the policy is None"),
    "verify nothing": (lambda t: api.verify(3.5), BadInput, 2, "the artifact is 3.5"),
    "verify tampered": (lambda t: api.verify(_tampered(t), episodes=1, max_steps=5), BadArtifact, 1, "was changed"),
    "verify 0 episodes": (lambda t: api.verify(CKPT, episodes=0), BadInput, 2, "--episodes"),
    "verify unknown backend": (lambda t: api.verify(CKPT, backends=["cuda"]), BadInput, 2, "unknown backend 'cuda'"),
    "verify backends as text": (lambda t: api.verify(CKPT, backends="c"), BadInput, 2, "sequence of backend names"),
    "verify other task": (lambda t: api.verify(CKPT, env="walker_walk", episodes=1), BadInput, 2, "not 'walker_walk'"),
    "prove time limit": (lambda t: api.prove(CKPT, time_limit=-1), BadInput, 2, "--time-limit"),
    "prove box": (lambda t: api.prove(CKPT, box="nonsense"), BadInput, 2, "--box"),
    "explain backend": (lambda t: api.explain(CKPT, t / "o", backend="cuda"), BadInput, 2, "unknown backend"),
    "explain over itself": (lambda t: api.explain(t, t / "o"), BadInput, 2, "overlap"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_raises_its_class_with_its_exit_code(tmp_path, case):
    (tmp_path / "f.txt").write_text("a file")
    call, cls, code, words = BAD[case]
    with pytest.raises(cls) as info:
        call(tmp_path)
    assert isinstance(info.value, HcexportError) and info.value.exit_code == code
    assert words in str(info.value)


@pytest.mark.parametrize("argv, call", [
    (["compile", str(CKPT), "-o", "{t}/f.txt/x/o"], lambda t: api.compile(CKPT, t / "f.txt" / "x" / "o")),
    (["compile", str(CKPT), "--precision", "int4", "-o", "{t}/o"], lambda t: api.compile(CKPT, t / "o", precision="int4")),
    (["verify", "--env", "cartpole_swingup", "--artifact", "{t}/t"], lambda t: api.verify(t / "t")),
    (["prove", str(CKPT), "--time-limit", "-1"], lambda t: api.prove(CKPT, time_limit=-1.0)),
])
def test_the_command_exits_with_the_code_and_line_the_api_raises(tmp_path, capsys, argv, call):
    (tmp_path / "f.txt").write_text("a file")
    _tampered(tmp_path)
    rc = main([a.replace("{t}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip()
    with pytest.raises(HcexportError) as info:
        call(tmp_path)
    assert rc == info.value.exit_code
    assert err == f"hcexport {argv[0]}: error: {info.value}"
