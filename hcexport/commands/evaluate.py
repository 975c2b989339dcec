"""`hcexport evaluate`: deterministic returns of a checkpoint in its task (or another task with
the same observation and action contract); the recipe is hcexport.pipeline.evaluate. A distilled
checkpoint ("gate": "tree") is evaluated through its tree gate."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hcexport.pipeline.evaluate import checkpoint_returns


def run(model: str | Path, env: str | None = None, episodes: int = 10, seed: int = 0) -> dict[str, Any]:
    """{"env", "returns", "mean", "std", "seeds", "usage"} over task seeds seed .. seed + episodes - 1."""
    return checkpoint_returns(model, env=env, episodes=episodes, seed=seed)
