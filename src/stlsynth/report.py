"""Figures (matplotlib, Agg backend, written to files) and tables of a run.

Nothing here prints or shows a window; every function writes a file and returns its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.data import OptimalSet, atomic_write_bytes

__all__ = ["plot_clusters", "save_figure"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a matplotlib figure to ``path`` (PNG by suffix) atomically and close it."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=130, bbox_inches="tight")
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_clusters(
    scenario: Any,
    optimal: OptimalSet,
    labels: np.ndarray,
    path: str | Path,
    examples: int = 2,
    seed: int = 0,
) -> Path:
    """The paper's Fig. 5: optimal trajectories coloured by cluster, on the environment.

    The first panel overlays every trajectory; then one panel per cluster shows its
    trajectories faintly and ``examples`` of them with their own obstacles.

    Parameters
    ----------
    scenario
        Provides ``plot(ax, params)`` and ``system.position_dims``.
    optimal
        The optimal set (``X`` (N, T+1, n_x), ``params`` (N, N_obs, 3)).
    labels
        Cluster of each trajectory, (N,).
    path
        Output file (``.png``).
    """
    plt = _pyplot()
    k = int(labels.max()) + 1 if len(labels) else 0
    cols = min(k + 1, 4)
    rows = -(-(k + 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.4 * rows), squeeze=False)
    colors = plt.get_cmap("tab10")
    i0, i1 = scenario.system.position_dims
    rng = np.random.default_rng(seed)
    ax = axes[0, 0]
    scenario.plot(ax)
    for c in range(k):
        for x in optimal.X[labels == c]:
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=0.5, alpha=0.35)
    ax.set_title(f"all {len(labels)} optimal trajectories")
    for c in range(k):
        ax = axes[(c + 1) // cols, (c + 1) % cols]
        members = np.nonzero(labels == c)[0]
        picks = rng.choice(members, size=min(examples, len(members)), replace=False)
        scenario.plot(ax, optimal.params[picks[0]] if len(picks) else None)
        for x in optimal.X[members]:
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=0.4, alpha=0.2)
        for j, p in enumerate(picks):
            if j > 0:
                for cx, cy, r in np.asarray(optimal.params[p]).reshape(-1, 3):
                    ax.add_patch(plt.Circle((cx, cy), r, fill=False, ls="--", color="k"))
            x = optimal.X[p]
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=2.0, marker=".", ms=3)
        ax.set_title(f"cluster {c + 1}: {len(members)} trajectories")
    for j in range(k + 1, rows * cols):
        axes[j // cols, j % cols].axis("off")
    fig.tight_layout()
    return save_figure(fig, path)
