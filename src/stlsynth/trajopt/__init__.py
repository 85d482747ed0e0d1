"""Solvers of the per-instance optimal-control problem (paper eq. (12))."""

from stlsynth.trajopt.ipopt import IpoptSolver
from stlsynth.trajopt.receding import (
    OpenLoopResult,
    RecedingOptions,
    RecedingResult,
    plan_open_loop,
    receding_horizon,
)
from stlsynth.trajopt.result import SolveResult, StartResult, evaluate_controls, to_optimal_set
from stlsynth.trajopt.shrinking import ShrinkingHorizon

__all__ = [
    "IpoptSolver",
    "OpenLoopResult",
    "RecedingOptions",
    "RecedingResult",
    "ShrinkingHorizon",
    "SolveResult",
    "StartResult",
    "evaluate_controls",
    "plan_open_loop",
    "receding_horizon",
    "to_optimal_set",
]
