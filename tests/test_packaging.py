"""A regular (non-editable) wheel carries templates/, c_runtime/ and examples/, and runs."""

import subprocess
import sys
import venv

from conftest import REPO


def test_wheel_installs_and_finds_its_data(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path / "dist"), str(REPO)], check=True, timeout=300)
    wheel = next((tmp_path / "dist").glob("hcexport-*.whl"))
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True, timeout=300)
    r = subprocess.run([str(env_dir / "bin" / "hcexport"), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for command in ("train", "compile", "verify", "explain", "evaluate"):
        assert command in r.stdout
    probe = ("from hcexport import resources as r; "
             "assert (r.templates_dir() / 'policy.h.j2').is_file(); "
             "assert (r.c_runtime_dir() / 'hc_runtime.h').is_file(); "
             "assert (r.c_runtime_dir() / 'learn' / 'sac_kernels.c').is_file(); "  # the trainer's C kernels
             "assert (r.examples_dir() / 'cartpole_swingup_hc8.pt').is_file(); "
             "print(r.templates_dir())")
    r = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "site-packages" in r.stdout


def test_every_package_is_listed():
    """A subpackage missing from pyproject's list is missing from the wheel (verify imports
    hcexport.analysis, so a wheel without it cannot verify)."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "hcexport").rglob("__init__.py")}
    assert on_disk - listed == set()
