"""Drawing a task on a matplotlib Axes: its regions and, for an instance, its objects."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from stlsynth.scenarios.task import Task

__all__ = ["plot"]

_REGION_COLORS = ("tab:green", "yellowgreen", "tab:olive", "tab:cyan", "tab:purple")


def plot(task: Task, ax: Any, params: np.ndarray | None = None) -> Any:
    """Draw the regions (labelled), and for an instance (objects (N_rows, W)) its objects,
    in the workspace (the first two position components); returns ``ax``."""
    layout = task.layout
    for i, (name, (kind, arr)) in enumerate(layout.regions.items()):
        d = len(task.system.position_dims)
        color = _REGION_COLORS[i % len(_REGION_COLORS)]
        _patch(ax, kind, arr, d, color=color, alpha=0.45, label=name)
    if params is not None:
        params = np.asarray(params, float)
        for j, (name, sampler) in enumerate(layout.samplers.items()):
            color = "0.45" if sampler.obstacle else f"C{j % 10}"
            for k, obj in enumerate(params[task.environment().rows(name)]):
                label = name if k == 0 else None
                _patch(ax, sampler.kind, obj, sampler.dim, color=color, alpha=0.6, label=label)
    (x0, y0), (x1, y1) = task.workspace
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    return ax


def _patch(ax: Any, kind: str, arr: np.ndarray, d: int, **style: Any) -> None:
    """One shape of dimension ``d`` on a matplotlib Axes (its first two coordinates)."""
    from matplotlib.patches import Circle as DiscPatch
    from matplotlib.patches import Rectangle

    if kind == "box":
        lo, hi = arr[:d], arr[d:]
        ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **style))
    elif kind == "disc":
        ax.add_patch(DiscPatch((arr[0], arr[1]), arr[d], **style))
    else:
        ax.plot([arr[0]], [arr[1]], marker="x", linestyle="", **style)
