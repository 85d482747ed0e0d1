"""The STL toolkit: formulas, text syntax, predicates, and robustness in PyTorch and CasADi.

Examples
--------
>>> import torch
>>> from stlsynth.stl import Box, parse, robustness, Smooth
>>> phi = parse("F[0,3] goal", predicates={"goal": Box(lower=(1.0, 1.0), upper=(2.0, 2.0))})
>>> signal = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [1.5, 1.4], [3.0, 3.0]]])
>>> robustness(phi, signal)
tensor([0.4000])
"""

from stlsynth.stl.casadi import to_casadi, to_casadi_trace
from stlsynth.stl.formula import (
    MAX_DEPTH,
    MAX_NODES,
    Always,
    And,
    Eventually,
    Formula,
    Implies,
    Interval,
    Not,
    Or,
    Predicate,
    Until,
    check_length,
)
from stlsynth.stl.monitor import OnlineMonitor, Verdict
from stlsynth.stl.parse import MAX_LENGTH, parse
from stlsynth.stl.predicates import AnyOf, Box, Circle, FunctionPredicate, Halfspace, comparison
from stlsynth.stl.robustness import check_signal, robustness, robustness_trace, satisfied
from stlsynth.stl.semantics import Exact, Semantics, Smooth, check_evaluation

__all__ = [
    "MAX_DEPTH",
    "MAX_LENGTH",
    "MAX_NODES",
    "Always",
    "And",
    "AnyOf",
    "Box",
    "Circle",
    "Eventually",
    "Exact",
    "Formula",
    "FunctionPredicate",
    "Halfspace",
    "Implies",
    "Interval",
    "Not",
    "OnlineMonitor",
    "Or",
    "Predicate",
    "Semantics",
    "Smooth",
    "Until",
    "Verdict",
    "check_evaluation",
    "check_length",
    "check_signal",
    "comparison",
    "parse",
    "robustness",
    "robustness_trace",
    "satisfied",
    "to_casadi",
    "to_casadi_trace",
]
