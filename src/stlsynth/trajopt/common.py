"""Pieces the solvers share: the solver base, the start options, random initial controls."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from stlsynth.scenarios import Scenario
from stlsynth.systems import System
from stlsynth.validation import FieldError, at_least, between, check_fields, option

__all__ = ["Solver", "StartOptions", "random_controls"]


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


@dataclass(frozen=True)
class StartOptions:
    """The initial guesses each instance is solved from; the base of the solvers' options.

    Parameters
    ----------
    zero_start
        Start from zero control.
    heuristic_starts
        Start from the scenario's homotopy-aware guesses (one per transit region and
        obstacle side).
    random_starts
        Start from this many random controls.
    random_scale
        Random starts draw each control uniformly in ``random_scale`` times its range.

    Attributes
    ----------
    section
        Where the options belong, named in errors (``"ipopt"``).

    Raises
    ------
    FieldError
        For a field of the wrong type or out of range, or when no start is enabled.
    """

    section: ClassVar[str] = "starts"

    zero_start: bool = True
    heuristic_starts: bool = True
    random_starts: int = option(1, at_least(0))
    random_scale: float = option(0.3, between(0, 1, lo_open=True))

    def __post_init__(self) -> None:
        check_fields(self, self.section)
        if not (self.zero_start or self.heuristic_starts or self.random_starts):
            raise FieldError(
                "",
                "no starts enabled (zero, heuristic and random are all off)",
                self.section,
                colon=True,
            )


def random_controls(
    system: System, horizon: int, rng: np.random.Generator, count: int, scale: float
) -> np.ndarray:
    """``count`` random control sequences (count, T, n_u), uniform in ``scale`` times the
    control range around its centre."""
    lo, hi = np.asarray(system.u_min), np.asarray(system.u_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return mid + half * rng.uniform(-1, 1, size=(count, horizon, len(lo)))
