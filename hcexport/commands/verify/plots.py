"""--plots for verify: torch's sub-policy sequence above another backend's, and both actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hcexport.sim.rollout import Episode


def write_plots(env: str, episodes: dict[str, list[Episode]], out_dir: Path, action_names: tuple[str, ...] | list[str],
                episode: int = 0) -> list[Path]:
    """subpolicy_sequence.png and actions.png of one episode: torch's own, and the deployed
    backend's (C when it ran) own closed-loop episode from the same task seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ref = episodes["torch"][episode]
    other_name = "c" if "c" in episodes else next((n for n in episodes if n != "torch"), None)
    written = []

    # Sub-policy sequences (paper Fig. 2 left): torch above the deployed backend, closed loop.
    rows = [("torch", ref)] + ([(other_name, episodes[other_name][episode])] if other_name else [])
    fig, axes = plt.subplots(len(rows), 1, figsize=(11, 1.4 + 1.3 * len(rows)), sharex=True, squeeze=False)
    d_g = int(max(int(ep.k.max()) for _, ep in rows) + 1)
    cmap = plt.get_cmap("tab10" if d_g <= 10 else "tab20")
    for ax, (name, ep) in zip(axes[:, 0], rows):
        ax.scatter(np.arange(len(ep.k)), ep.k, c=[cmap(int(k) % cmap.N) for k in ep.k], s=4, marker="s")
        ax.set_ylabel(f"{name}\nsub-policy")
        ax.set_yticks(range(d_g), [f"B{k}" for k in range(d_g)], fontsize=7 if d_g > 16 else 9)
        ax.set_ylim(-0.5, d_g - 0.5)
        ax.set_title(f"{name}: return {ep.ret:.1f}", fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("step (closed loop, same task seed)")
    written.append(_save(fig, f"{env}, episode {episode}: chosen sub-policy per step", out_dir / "subpolicy_sequence.png"))

    # Actions over time: torch's and the backend's, each in its own closed-loop episode.
    act_dim = ref.actions.shape[1]
    fig, axes = plt.subplots(act_dim, 1, figsize=(11, 1.2 + 1.6 * act_dim), sharex=True, squeeze=False)
    for a, ax in enumerate(axes[:, 0]):
        ax.plot(ref.actions[:, a], label="torch", lw=1.2)
        if other_name:
            own = episodes[other_name][episode]
            ax.plot(own.actions[:, a], label=f"{other_name} (own closed loop)", lw=0.9, ls="--")
        ax.set_ylabel(action_names[a] if a < len(action_names) else f"action[{a}]", fontsize=8)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("step")
    written.append(_save(fig, f"{env}, episode {episode}: actions", out_dir / "actions.png"))
    return written


def _save(fig, title: str, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
