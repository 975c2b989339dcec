"""Where the Jinja templates, the C runtime and the bundled controllers live.

In a checkout (and an editable install) they are the top-level folders templates/, c_runtime/
and examples/. A regular wheel carries the same folders as the package data hcexport.data.*
(see pyproject.toml). The checkout wins when both exist, so a developer's edits are what run.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent


def _find(folder: str, marker: str) -> Path:
    local = _CHECKOUT / folder
    if (local / marker).is_file() and (_CHECKOUT / "pyproject.toml").is_file():
        return local
    # hcexport.data is a regular package; its data-only subfolders are reached as paths under it.
    return Path(str(resources.files("hcexport.data"))) / folder


def templates_dir() -> Path:
    return _find("templates", "policy.h.j2")


def c_runtime_dir() -> Path:
    return _find("c_runtime", "hc_runtime.h")


def examples_dir() -> Path:
    return _find("examples", "cartpole_swingup_hc8.pt")
