"""Pieces the solvers share: the solver base, the start options, random initial controls."""

from __future__ import annotations

from typing import Any

import numpy as np

from stlsynth.scenarios import Scenario
from stlsynth.systems import System

__all__ = ["Solver", "random_controls"]


class Solver:
    """A trajectory-optimisation solver for one scenario.

    Parameters
    ----------
    scenario
        The problem family.
    options
        Solver options (the options class of the solver).

    Attributes
    ----------
    method
        The solver's name, recorded on every result (``"ipopt"``, ``"batched"``, ...).
    """

    method = ""

    def __init__(self, scenario: Scenario, options: Any) -> None:
        self.scenario = scenario
        self.options = options


def random_controls(
    system: System, horizon: int, rng: np.random.Generator, count: int, scale: float
) -> np.ndarray:
    """``count`` random control sequences (count, T, n_u), uniform in ``scale`` times the
    control range around its centre."""
    lo, hi = np.asarray(system.u_min), np.asarray(system.u_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return mid + half * rng.uniform(-1, 1, size=(count, horizon, len(lo)))
