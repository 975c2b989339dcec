"""Where the Jinja templates, the C runtime and the bundled controllers live.

In a checkout they are the top-level folders templates/, c_runtime/ and examples/; a wheel
carries the same folders as the package hcexport.data.* (see pyproject.toml), and
importlib.resources finds them either way.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def _package_dir(package: str) -> Path:
    return Path(str(resources.files(package)))


def templates_dir() -> Path:
    return _package_dir("hcexport.data.templates")


def c_runtime_dir() -> Path:
    return _package_dir("hcexport.data.c_runtime")


def examples_dir() -> Path:
    return _package_dir("hcexport.data.examples")
