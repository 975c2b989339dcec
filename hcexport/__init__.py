"""hcexport: train, export, verify and explain HyperCombinator RL controllers."""

__version__ = "0.1.0"

_LAZY = {"load": ("hcexport.api", "load"), "compile": ("hcexport.api", "compile"),
         "verify": ("hcexport.api", "verify"), "prove": ("hcexport.api", "prove"),
         "explain": ("hcexport.api", "explain"),
         "imitate": ("hcexport.commands.imitate", "run"),
         "from_torch": ("hcexport.commands.import_", "from_torch"),
         "from_arrays": ("hcexport.commands.import_", "from_arrays")}
"""The Python API's entry points, each loaded on first use (PEP 562), so that `import hcexport`
imports neither torch nor a command."""


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'hcexport' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
