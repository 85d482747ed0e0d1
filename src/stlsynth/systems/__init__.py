"""Dynamical systems: the :class:`System` interface, the paper's :class:`Vehicle`, a
:class:`DoubleIntegrator` and a :class:`Unicycle` (stlpy's benchmark systems);
:func:`trajectory` gives the states that open-loop controls drive a system through."""

from stlsynth.systems.base import (
    System,
    trajectory,
    trajectory_casadi,
)
from stlsynth.systems.vehicle import DoubleIntegrator, Unicycle, Vehicle

__all__ = [
    "DoubleIntegrator",
    "System",
    "Unicycle",
    "Vehicle",
    "trajectory",
    "trajectory_casadi",
]
