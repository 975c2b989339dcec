"""The package's layers (ARCHITECTURE.md) hold: every import, including those inside functions,
goes to the same layer or a lower one, and no chain of imports comes back to where it began; no
command imports another command (a recipe two commands share lives in pipeline/ or analysis/), and
no module takes a private name (``_name``) from another package."""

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
    ("pipeline", ["hcexport.pipeline"]),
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


def private_names(path: Path, known: set[str]) -> set[tuple[str, str]]:
    """(module, name) for every private name ``path`` takes from an hcexport module: ``from M
    import _x``, or ``m._x`` where ``m`` names a module it imported (dunder names are not private)."""
    found: set[tuple[str, str]] = set()
    tree = ast.parse(path.read_text())
    aliases: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hcexport"):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in known:
                    aliases[a.asname or a.name] = full
                elif a.name.startswith("_") and not a.name.startswith("__"):
                    found.add((node.module or "", a.name))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in known and a.asname:
                    aliases[a.asname] = a.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            found.add((aliases[node.value.id], node.attr))
    return found


def package_of(module: str, mods: dict[str, Path]) -> str:
    """The package a module is in (a package's ``__init__`` is in itself)."""
    return module if mods[module].name == "__init__.py" else module.rsplit(".", 1)[0]


def private_crossings(mods: dict[str, Path]) -> list[str]:
    """Every private name a module takes from a module of another package."""
    known = set(mods)
    return sorted(f"{m} takes {owner}.{name}" for m, p in mods.items() for owner, name in private_names(p, known)
                  if owner in known and package_of(owner, mods) != package_of(m, mods))


def command_of(module: str) -> str | None:
    """X for hcexport.commands.X[.anything], else None."""
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[:2] == ["hcexport", "commands"] else None


def command_crossings(g: dict[str, set[str]]) -> list[str]:
    """Every import of one command's module by another command's."""
    return sorted(f"{a} imports {b}" for a, deps in g.items() for b in deps
                  if command_of(a) and command_of(b) and command_of(a) != command_of(b))


# Left, each with its reason, until the reason goes (ARCHITECTURE.md, "Rules that keep it this way").
ALLOWED_CROSSINGS = {
    # sweep's cells verify through verify's run, which folds with commands/verify/compare.py: that
    # module is pinned where it is while the trust-path mutation run (scripts/mutation.py) uses its path.
    "hcexport.commands.sweep.cells imports hcexport.commands.verify.run",
}
ALLOWED_PRIVATE: set[str] = set()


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


def test_no_command_imports_another_command():
    assert sorted(set(command_crossings(graph())) - ALLOWED_CROSSINGS) == []


def test_no_private_name_crosses_a_package():
    assert sorted(set(private_crossings(modules())) - ALLOWED_PRIVATE) == []


def test_the_allowed_exceptions_are_still_needed():
    """An exception that no longer happens is removed from its list, so it cannot hide a new one."""
    assert ALLOWED_CROSSINGS <= set(command_crossings(graph()))
    assert ALLOWED_PRIVATE <= set(private_crossings(modules()))


def test_the_command_and_private_checks_can_fail():
    """Planted: a command importing another (inside a function), a private name taken with from-import
    and through a module's name; the same inside one package, and between modules of one command, pass."""
    src = ("def f():\n    from hcexport.commands.verify.run import VerifyOptions\n"
           "    from hcexport.learn.train import _validate\n"
           "    from hcexport.formats import checkpoint as ck\n    return ck._scan, ck.__name__\n")
    tmp = PACKAGE / "commands" / "_planted_crossing.py"
    try:
        tmp.write_text(src)
        mods = modules()
        assert "hcexport.commands._planted_crossing imports hcexport.commands.verify.run" in command_crossings(graph())
        assert {"hcexport.commands._planted_crossing takes hcexport.learn.train._validate",
                "hcexport.commands._planted_crossing takes hcexport.formats.checkpoint._scan"} <= set(
                    private_crossings(mods))
        assert not any("__name__" in c for c in private_crossings(mods))
    finally:
        tmp.unlink()
    assert command_crossings({"hcexport.commands.verify.run": {"hcexport.commands.verify.compare",
                                                               "hcexport.pipeline.compile"}}) == []
    assert command_crossings({"hcexport.commands.sweep.run": {"hcexport.commands.compile"}}) == [
        "hcexport.commands.sweep.run imports hcexport.commands.compile"]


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
