"""hcexport: train, export, verify and explain HyperCombinator RL controllers."""

__version__ = "0.1.0"


def __getattr__(name: str):  # PEP 562: ``hcexport.imitate`` imports torch on first use, never at import
    if name == "imitate":
        import importlib

        return importlib.import_module("hcexport.commands.imitate").run
    raise AttributeError(f"module 'hcexport' has no attribute {name!r}")
