"""The report's figures (matplotlib, Agg backend): each plotting function draws from arrays
it is given, writes one file and returns its path; nothing here reads a run folder, prints
or shows a window."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stlsynth.data import OptimalSet
from stlsynth.io import atomic_write_bytes
from stlsynth.rundir import RunDir

if TYPE_CHECKING:
    from stlsynth.scenarios import Scenario

__all__ = [
    "FIGURES",
    "figure_link",
    "plot_clusters",
    "plot_environment",
    "plot_training",
    "plot_trajectories",
    "save_figure",
]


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
        The optimal set (``X`` (N, T+1, n_x), ``params`` (N, N_rows, width)).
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
        for p in picks:
            x = optimal.X[p]
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=2.0, marker=".", ms=3)
        ax.set_title(f"cluster {c + 1}: {len(members)} trajectories")
    for j in range(k + 1, rows * cols):
        axes[j // cols, j % cols].axis("off")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectories(scenario: Any, evaluation: Any, path: str | Path, cases: int = 8) -> Path:
    """The paper's Fig. 8: clustering-based (red) against single (black) trajectories on test
    cases.

    ``evaluation`` is the loaded ``evaluate.npz`` (keys ``params``, ``single.X``,
    ``clustered.X``, ``clustered.cluster``).
    """
    plt = _pyplot()
    n = min(cases, len(evaluation["params"]))
    cols = min(n, 4)
    rows = max(1, -(-n // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.4 * rows), squeeze=False)
    i0, i1 = scenario.system.position_dims
    for i in range(n):
        ax = axes[i // cols, i % cols]
        scenario.plot(ax, evaluation["params"][i])
        for key, color, label in (("single.X", "k", "single"), ("clustered.X", "r", "clustered")):
            x = evaluation[key][i]
            ax.plot(x[:, i0], x[:, i1], color=color, lw=1.8, marker=".", ms=3, label=label)
        ax.set_title(f"case {i + 1} (cluster {int(evaluation['clustered.cluster'][i]) + 1})")
    for j in range(n, rows * cols):
        axes[j // cols, j % cols].axis("off")
    axes[0, 0].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_training(logs: dict[str, list[dict]], path: str | Path) -> Path:
    """Training curves: fraction satisfied of every controller, the classifier's accuracy."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, rows in logs.items():
        epochs = [r["epoch"] for r in rows]
        if name == "classifier":
            b.plot(epochs, [r["val_accuracy"] for r in rows], label="held out")
            b.plot(epochs, [r["train_accuracy"] for r in rows], label="training")
        else:
            a.plot(
                epochs,
                [r["satisfied"] for r in rows],
                label=name,
                color="k" if name == "single" else None,
            )
    a.set_xlabel("epoch")
    a.set_ylabel("fraction satisfied (training sample, exact)")
    b.set_xlabel("epoch")
    b.set_ylabel("classifier accuracy")
    for ax in (a, b):
        if ax.lines:  # a run folder may lack a log (copied in by hand, say)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_environment(scenario: Scenario, params: np.ndarray, path: str | Path) -> Path:
    """The environment of one instance (obstacles, transit and goal regions).

    Parameters
    ----------
    scenario
        Provides ``plot(ax, params)``.
    params
        The instance's parameters, (N_rows, width).
    path
        Output file (``.png``).
    """
    fig, ax = _pyplot().subplots(figsize=(4, 4))
    scenario.plot(ax, params)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=6)
    return save_figure(fig, path)


FIGURES = ("environment", "clusters", "trajectories", "training")
"""The figures of a report (names of :meth:`~stlsynth.rundir.RunDir.figure`), in the order
it lists them."""


def figure_link(name: str) -> str:
    """The report's link to the figure ``name`` (see :meth:`~stlsynth.rundir.RunDir.figure`):
    its path relative to the run folder, where ``report.md`` lies."""
    rundir = RunDir(".")
    return rundir.figure(name).relative_to(rundir.path).as_posix()
