"""hcexport: train, export, verify and explain HyperCombinator RL controllers."""

__version__ = "0.1.0"
