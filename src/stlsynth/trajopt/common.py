"""Pieces the solvers share: random initial controls."""

from __future__ import annotations

import numpy as np

from stlsynth.systems import System

__all__ = ["random_controls"]


def random_controls(
    system: System, horizon: int, rng: np.random.Generator, count: int, scale: float
) -> np.ndarray:
    """``count`` random control sequences (count, T, n_u), uniform in ``scale`` times the
    control range around its centre."""
    lo, hi = np.asarray(system.u_min), np.asarray(system.u_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return mid + half * rng.uniform(-1, 1, size=(count, horizon, len(lo)))
