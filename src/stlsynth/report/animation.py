"""The report's animation of episodes flown step by step (a GIF, matplotlib's Pillow
writer)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stlsynth.report.tables import policy_label

if TYPE_CHECKING:
    from stlsynth.scenarios import Scenario

__all__ = ["ANIMATION", "animate_flights"]


ANIMATION = "fig_episodes.gif"
"""The report's animation of flown episodes (when the evaluation flies any)."""


def _flight_to_show(arrays: Mapping[str, np.ndarray]) -> str:
    """The flown policy the animation shows: the refined one with the backup if flown,
    else the best-placed of the others."""
    names = [k.removesuffix(".X") for k in arrays if k.endswith(".X")]
    for want in ("clustered_refined_backup", "clustered_backup", "clustered_refined_flown"):
        if want in names:
            return want
    return names[0]


def animate_flights(
    scenario: Scenario, flights: Mapping[str, np.ndarray], out: Path, episodes: int = 3
) -> Path:
    """A GIF of a few flown episodes, one row each: the robot in its environment (a star
    where the backup switched controller) beside the monitor's robustness interval so far
    (an infinite bound drawn at the edge of the axes).

    Parameters
    ----------
    scenario
        Draws the environment (:meth:`~stlsynth.scenarios.Scenario.plot`).
    flights
        The evaluation's ``flown.npz`` (:func:`~stlsynth.report.reading.read_figure_inputs`):
        ``params`` (E, N_rows, width) and, for each flown policy, ``<name>.X``
        (E, T+1, n_x), ``<name>.intervals`` (E, T+1, 2) and ``<name>.switched`` (E, T).
    out
        The GIF to write (replaced whole).
    episodes
        How many of the first flown episodes.
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    arrays = flights
    name = _flight_to_show(arrays)
    X, bounds = arrays[f"{name}.X"], arrays[f"{name}.intervals"]
    switched = arrays[f"{name}.switched"]
    n, T = min(episodes, len(X)), X.shape[1] - 1
    fig, axes = plt.subplots(n, 2, figsize=(8, 3.2 * n), squeeze=False)
    i0, i1 = scenario.system.position_dims[:2]
    rows = [_flight_axes(scenario, axes[e], arrays["params"][e], bounds[e], T) for e in range(n)]
    for e in range(n):
        axes[e][0].set_title(f"{policy_label(name)}, episode {e + 1}", fontsize=8)

    def frame(k: int) -> list:
        for e, (line, dot, stars, lo_line, hi_line, ylim) in enumerate(rows):
            line.set_data(X[e, : k + 1, i0], X[e, : k + 1, i1])
            dot.set_data([X[e, k, i0]], [X[e, k, i1]])
            where = np.nonzero(switched[e, :k])[0]
            stars.set_data(X[e, where, i0], X[e, where, i1])
            steps = np.arange(k + 1)
            lo_line.set_data(steps, np.clip(bounds[e, : k + 1, 0], *ylim))
            hi_line.set_data(steps, np.clip(bounds[e, : k + 1, 1], *ylim))
        return [a for row in rows for a in row[:5]]

    movie = FuncAnimation(fig, frame, frames=T + 1, blit=False)
    tmp = out.with_suffix(".tmp.gif")
    movie.save(tmp, writer=PillowWriter(fps=4))
    plt.close(fig)
    tmp.replace(out)
    return out


def _flight_axes(scenario: Scenario, axes: Any, params: np.ndarray, bounds: np.ndarray, T: int):
    """One row of :func:`animate_flights`: the environment and the interval's axes, their
    (empty) lines, and the interval axes' limits."""
    left, right = axes
    scenario.plot(left, params)
    line = left.plot([], [], "-", color="tab:red")[0]
    dot = left.plot([], [], "o", color="tab:red")[0]
    stars = left.plot([], [], "*", color="black", markersize=10, linestyle="")[0]
    values = bounds[np.isfinite(bounds)]
    low, high = (values.min(), values.max()) if values.size else (-1.0, 1.0)
    pad = 0.1 * max(high - low, 1.0)
    ylim = (low - pad, high + pad)
    right.set_xlim(0, T)
    right.set_ylim(*ylim)
    right.axhline(0.0, color="gray", linewidth=0.8)
    right.set_xlabel("step")
    right.set_ylabel("robustness interval")
    lo_line = right.plot([], [], color="tab:blue", label="lower bound")[0]
    hi_line = right.plot([], [], color="tab:orange", label="upper bound")[0]
    right.legend(fontsize=7, loc="lower right")
    return line, dot, stars, lo_line, hi_line, ylim
