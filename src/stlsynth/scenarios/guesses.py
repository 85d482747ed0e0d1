"""The solvers' initial guesses for a task: paths through the centres of the regions and
objects its ``guide`` names, followed by the system's tracking law."""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.scenarios.shapes import centre

if TYPE_CHECKING:
    from stlsynth.scenarios.task import Task

__all__ = ["batch_guesses", "initial_guesses"]


def batch_guesses(
    task: Task, x0: np.ndarray, params: np.ndarray
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """One guess per combination of the ``guide`` stages: a path from the initial
    position through one centre per stage, followed by the system's tracking law
    (:meth:`~stlsynth.systems.System.track`); none without a guide or a law.

    Parameters
    ----------
    task
        The task.
    x0, params
        Initial states (B, n_x) and objects (B, N_rows, W).

    Returns
    -------
    names, controls, valid
        The G guesses' names (the centres visited, joined by ``+``), their controls
        (B, G, T, n_u) and which hold (B, G) bool.
    """
    x0, params = np.asarray(x0, float), np.asarray(params, float)
    system = task.system
    b, T, nu = len(x0), task.horizon, system.n_u
    none = [], np.zeros((b, 0, T, nu)), np.zeros((b, 0), dtype=bool)
    if not task.guide:
        return none
    names, paths = [], []
    choices = [[c for n in stage for c in _centres(task, n, params)] for stage in task.guide]
    for combo in itertools.product(*choices):
        names.append("+".join(name for name, _ in combo))
        paths.append(np.stack([c for _, c in combo], 1))  # (B, W, d)
    start = x0[:, list(system.position_dims)]
    g = len(names)
    waypoints = np.stack(paths, 1).reshape(b * g, -1, start.shape[1])
    positions = _along(np.repeat(start, g, 0), waypoints, T)
    controls = system.track(np.repeat(x0, g, 0), positions)
    if controls is None:
        return none
    return names, controls.reshape(b, g, T, nu), np.ones((b, g), dtype=bool)


def initial_guesses(task: Task, x0: np.ndarray, params: np.ndarray) -> dict[str, np.ndarray]:
    """Zero control and the task's ``batch_guesses`` of one instance (initial state (n_x,),
    objects (N_rows, W)): controls (T, n_u) by name."""
    names, controls, _ = task.batch_guesses(x0[None], params[None])
    guesses = {"zero": np.zeros((task.horizon, task.system.n_u))}
    guesses.update({name: controls[0, i] for i, name in enumerate(names)})
    return guesses


def _centres(task: Task, name: str, params: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The centres (B, d) that a guide name stands for: a region's, or each object's."""
    layout = task.layout
    d = len(task.system.position_dims)
    b = len(params)
    if name in layout.regions:
        kind, arr = layout.regions[name]
        return [(name, np.broadcast_to(centre(kind, arr, d), (b, d)))]
    sampler, rows = layout.samplers[name], task.environment().rows(name)
    return [
        (f"{name}{i + 1}", centre(sampler.kind, params[:, r], d))
        for i, r in enumerate(range(rows.start, rows.stop))
    ]


def _along(start: np.ndarray, waypoints: np.ndarray, T: int) -> np.ndarray:
    """Positions (M, T+1, d) along the path from ``start`` (M, d) through ``waypoints``
    (M, W, d) at constant speed, arriving at the last waypoint at 90% of the horizon."""
    pts = np.concatenate([start[:, None], waypoints], 1)  # (M, W+1, d)
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # (M, W)
    cum = np.concatenate([np.zeros((len(pts), 1)), np.cumsum(seg, 1)], 1)
    total = np.maximum(cum[:, -1:], 1e-9)
    s = total * np.minimum(np.arange(T + 1) / max(0.9 * T, 1), 1.0)[None]  # (M, T+1)
    out = np.empty((len(pts), T + 1, pts.shape[2]))
    for m in range(len(pts)):
        for j in range(pts.shape[2]):
            out[m, :, j] = np.interp(s[m], cum[m], pts[m, :, j])
    return out
