"""Dynamical systems: the :class:`System` interface, the paper's :class:`Vehicle`, and a
:class:`DoubleIntegrator` for tests and other scenarios; :func:`trajectory` gives the states
that open-loop controls drive a system through."""

from stlsynth.systems.base import (
    System,
    rollout,
    rollout_casadi,
    trajectory,
    trajectory_casadi,
)
from stlsynth.systems.vehicle import DoubleIntegrator, Vehicle

__all__ = [
    "DoubleIntegrator",
    "System",
    "Vehicle",
    "rollout",
    "rollout_casadi",
    "trajectory",
    "trajectory_casadi",
]
