"""Selection rules: which of several controllers serves an instance best.

:func:`best_controllers` is the one implementation of the choice, from the robustness and
control cost of every controller on every instance; :class:`Robustness` and
:class:`Objective` are the rules as typed options (of :class:`~stlsynth.models.SimulateSelect`),
:func:`selection_rule` the rule a configuration names.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from stlsynth.errors import ConfigError

__all__ = ["Objective", "Robustness", "SelectionRule", "best_controllers", "selection_rule"]


def best_controllers(
    rho: np.ndarray, control_cost: np.ndarray | None, gamma: float, rule: str = "objective"
) -> np.ndarray:
    """The controller that serves each instance best.

    Parameters
    ----------
    rho, control_cost
        Exact robustness and control cost of every controller on every instance,
        (N, n_controllers); ``control_cost`` is not read with ``rule="robustness"``.
    gamma
        The objective's control weight (paper eq. (12)).
    rule
        ``"objective"``: among the controllers with ``rho > 0``, the lowest
        ``-rho + gamma * control_cost`` (the paper's objective (12)); the highest ``rho``
        where none satisfies. ``"robustness"``: the highest ``rho``.

    Returns
    -------
    numpy.ndarray
        (N,) controller indices.
    """
    rho = np.asarray(rho)
    most_robust = rho.argmax(1)
    if rule == "robustness":
        return most_robust
    if rule != "objective":
        raise ConfigError(f"unknown selection rule {rule!r} (known: objective, robustness)")
    if control_cost is None:
        raise ValueError("rule='objective' needs the control cost")
    objective = np.where(rho > 0, -rho + gamma * np.asarray(control_cost), np.inf)
    return np.where((rho > 0).any(1), objective.argmin(1), most_robust)


@dataclass(frozen=True)
class Robustness:
    """Selection rule: the controller of highest exact robustness."""

    name: ClassVar[str] = "robustness"


@dataclass(frozen=True)
class Objective:
    """Selection rule: among the controllers that satisfy the instance, the lowest
    ``-rho + gamma * control_cost(U)`` (the paper's objective (12)); the most robust where
    none does.

    Parameters
    ----------
    gamma
        The control weight, finite and >= 0.
    control_cost
        Controls (B, T, n_u) -> cost (B,).
    """

    gamma: float
    control_cost: Callable[[torch.Tensor], torch.Tensor]
    name: ClassVar[str] = "objective"

    def __post_init__(self) -> None:
        if not callable(self.control_cost):
            raise TypeError(f"control_cost must be callable, got {self.control_cost!r}")
        if isinstance(self.gamma, bool) or not isinstance(self.gamma, numbers.Real):
            raise TypeError(f"gamma must be a number, got {self.gamma!r}")
        if not math.isfinite(self.gamma):
            raise ValueError(f"gamma must be a finite number, got {self.gamma!r}")
        if self.gamma < 0:
            raise ValueError(f"gamma must be >= 0, got {self.gamma!r}")


SelectionRule = Robustness | Objective
"""How :class:`SimulateSelect` picks a controller per instance."""


def selection_rule(
    name: str,
    gamma: float = 0.0,
    control_cost: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> SelectionRule:
    """The selection rule a configuration names: ``"robustness"`` or ``"objective"``.

    ``gamma`` and ``control_cost`` are read by ``"objective"`` (see :class:`Objective`).
    """
    if name == "robustness":
        return Robustness()
    if name != "objective":
        raise ConfigError(f"unknown selection rule {name!r} (known: objective, robustness)")
    if control_cost is None:
        raise ValueError("the objective rule needs a control cost (control_cost=...)")
    return Objective(gamma, control_cost)
