"""Solvers of the per-instance optimal-control problem (paper eq. (12))."""

from stlsynth.trajopt.ipopt import IpoptOptions, IpoptSolver
from stlsynth.trajopt.result import SolveResult, StartResult, evaluate_controls, to_optimal_set

__all__ = [
    "IpoptOptions",
    "IpoptSolver",
    "SolveResult",
    "StartResult",
    "evaluate_controls",
    "to_optimal_set",
]
