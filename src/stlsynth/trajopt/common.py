"""Pieces the solvers share: option checks and random initial controls."""

from __future__ import annotations

from typing import Any

import numpy as np

from stlsynth.errors import ConfigError
from stlsynth.systems import System

__all__ = ["check_ranges", "random_controls"]


def check_ranges(section: str, options: Any, checks: dict[str, bool]) -> None:
    """Raise a ConfigError naming ``section.field`` for the first failed check, and refuse
    options that enable no start at all."""
    for name, ok in checks.items():
        if not ok:
            raise ConfigError(f"{section}.{name} is out of range: {getattr(options, name)!r}")
    if not (options.zero_start or options.heuristic_starts or options.random_starts):
        raise ConfigError(f"{section}: no starts enabled (zero, heuristic and random are all off)")


def random_controls(
    system: System, horizon: int, rng: np.random.Generator, count: int, scale: float
) -> np.ndarray:
    """``count`` random control sequences (count, T, n_u), uniform in ``scale`` times the
    control range around its centre."""
    lo, hi = np.asarray(system.u_min), np.asarray(system.u_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return mid + half * rng.uniform(-1, 1, size=(count, horizon, len(lo)))
