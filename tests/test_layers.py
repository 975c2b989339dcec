"""The package's layers (ARCHITECTURE.md) hold: every import, including those inside functions,
goes to the same layer or a lower one, and no chain of imports comes back to where it began."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "hcexport"

# Bottom to top. A module belongs to the longest prefix listed here.
LAYERS = [
    ("base", ["hcexport", "hcexport.errors", "hcexport.resources", "hcexport.provenance", "hcexport.data"]),
    ("description", ["hcexport.sensors", "hcexport.tree", "hcexport.policy"]),
    ("reference", ["hcexport.reference"]),
    ("quant", ["hcexport.quant"]),
    ("analysis", ["hcexport.analysis"]),
    ("torch model", ["hcexport.model"]),
    ("formats", ["hcexport.formats"]),
    ("targets", ["hcexport.targets"]),
    ("backends", ["hcexport.backends", "hcexport.trusted"]),
    ("simulation", ["hcexport.sim"]),
    ("learning", ["hcexport.learn"]),
    ("commands", ["hcexport.commands"]),
    ("api", ["hcexport.api"]),
    ("cli", ["hcexport.cli", "hcexport.__main__"]),
]


def layer_of(module: str) -> int:
    best, level = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, level = len(p), i
    assert level is not None, f"{module} is in no layer: add it to LAYERS and ARCHITECTURE.md"
    return level


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports(path: Path, known: set[str]) -> set[str]:
    """Every hcexport module ``path`` imports, anywhere in the file (functions included)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import"
            base = node.module or ""
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for name in names:
            if name == "hcexport" or name.startswith("hcexport."):
                while name not in known and "." in name:
                    name = name.rsplit(".", 1)[0]
                found.add(name)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports(p, set(mods)) - {m} for m, p in mods.items()}


def upward(g: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} ({LAYERS[layer_of(a)][0]}) imports {b} ({LAYERS[layer_of(b)][0]})"
                  for a, deps in g.items() for b in deps if layer_of(b) > layer_of(a))


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    found, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(g.get(node, ())):
            if state.get(nxt) == "open":
                found.append(path[path.index(nxt):] + [nxt] if nxt in path else [node, nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = "done"

    for n in sorted(g):
        if n not in state:
            visit(n, [n])
    return found


def test_no_import_goes_up_a_layer():
    assert upward(graph()) == []


def test_no_import_cycle():
    assert cycles(graph()) == []


def test_every_module_has_a_layer_and_is_in_architecture_md():
    text = (REPO / "ARCHITECTURE.md").read_text()
    for m in modules():
        layer_of(m)
        if m.count(".") >= 1 and not m.startswith("hcexport.data"):
            top = ".".join(m.split(".")[:2])
            assert top.split(".")[1] in text, f"{top} is not described in ARCHITECTURE.md"


def test_the_checks_can_fail():
    """Planted: an upward import (the description importing the CLI) and a two-module cycle,
    including one made by an import inside a function."""
    assert upward({"hcexport.policy": {"hcexport.cli"}}) == [
        "hcexport.policy (description) imports hcexport.cli (cli)"]
    assert cycles({"hcexport.backends": {"hcexport.trusted"}, "hcexport.trusted": {"hcexport.backends"}})
    src = "def f():\n    from hcexport.commands.verify import run\n"
    tmp = PACKAGE.parent / "tests" / "_planted_import.py"
    try:
        tmp.write_text(src)
        assert imports(tmp, set(modules())) == {"hcexport.commands.verify.run"}
    finally:
        tmp.unlink()
