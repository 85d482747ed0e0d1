"""An exact, smooth (epigraph) encoding of ``r <= rho(X)`` for nonlinear programs.

The exact robustness is a min/max tree over predicate values (negations pushed to the
leaves; :func:`stlsynth.stl.casadi.robustness_tree`). ``bound <= min(children)`` becomes
``bound <= child`` for every child; ``bound <= max(children)`` becomes ``bound <= sum_i
lambda_i z_i`` with ``lambda`` on the simplex and ``z_i <= child_i`` (a new variable per
non-leaf child). Maximising ``r`` then reaches ``rho`` exactly at a vertex of every simplex,
with smooth constraints only (bilinear ones), unlike ``fmin``/``fmax``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi

from stlsynth.errors import SpecError
from stlsynth.stl.casadi import MinMaxNode

__all__ = ["Epigraph", "build_epigraph", "exact_value"]


@dataclass
class Epigraph:
    """The variables and constraints of ``r <= rho``.

    Attributes
    ----------
    r
        The robustness variable (maximise it).
    variables
        Every new variable (``r`` first), a CasADi column.
    lower, upper
        Their bounds.
    g, g_lower, g_upper
        Constraints ``g_lower <= g <= g_upper``.
    guesses
        For each variable, a CasADi expression of the trajectory giving a consistent initial
        value (the exact value of its subtree; one-hot simplex weights).
    """

    r: Any
    variables: list = field(default_factory=list)
    lower: list = field(default_factory=list)
    upper: list = field(default_factory=list)
    g: list = field(default_factory=list)
    g_lower: list = field(default_factory=list)
    g_upper: list = field(default_factory=list)
    guesses: list = field(default_factory=list)


def exact_value(node: Any) -> Any:
    """The exact value of a tree (``fmin``/``fmax``), as a CasADi expression or float."""
    if isinstance(node, MinMaxNode):
        values = [exact_value(c) for c in node.children]
        op = casadi.fmin if node.op == "min" else casadi.fmax
        out = values[0]
        for v in values[1:]:
            out = op(out, v)
        return out
    return node


def build_epigraph(root: Any) -> Epigraph:
    """The epigraph encoding of ``r <= root`` (see the module docstring)."""
    r = casadi.SX.sym("r")
    epi = Epigraph(r=r)
    epi.variables.append(r)
    epi.lower.append(-math.inf)
    epi.upper.append(math.inf)
    epi.guesses.append(exact_value(root))

    def at_least(bound: Any, node: Any) -> None:
        if isinstance(node, float):
            if node == -math.inf:
                raise SpecError("the specification cannot be satisfied within the horizon")
            return  # bound <= +inf always holds
        if not isinstance(node, MinMaxNode):
            epi.g.append(node - bound)
            epi.g_lower.append(0.0)
            epi.g_upper.append(math.inf)
            return
        if node.op == "min":
            for child in node.children:
                at_least(bound, child)
            return
        children = [c for c in node.children if not (isinstance(c, float) and c == -math.inf)]
        if any(isinstance(c, float) for c in children):
            return  # a +inf child: the max is +inf
        lam = casadi.SX.sym("lam", len(children))
        values = [exact_value(c) for c in children]
        stacked = casadi.vertcat(*values)
        top = casadi.mmax(stacked)
        for i in range(len(children)):
            epi.variables.append(lam[i])
            epi.lower.append(0.0)
            epi.upper.append(1.0)
            # one-hot at the first maximising child (ties broken by position)
            earlier = [values[j] < top for j in range(i)]
            is_first = values[i] >= top
            for e in earlier:
                is_first = casadi.logic_and(is_first, e)
            epi.guesses.append(casadi.if_else(is_first, 1.0, 0.0))
        epi.g.append(casadi.sum1(lam) - 1)
        epi.g_lower.append(0.0)
        epi.g_upper.append(0.0)
        terms = []
        for i, child in enumerate(children):
            if isinstance(child, MinMaxNode):
                z = casadi.SX.sym("z")
                epi.variables.append(z)
                epi.lower.append(-math.inf)
                epi.upper.append(math.inf)
                epi.guesses.append(values[i])
                at_least(z, child)
                terms.append(lam[i] * z)
            else:
                terms.append(lam[i] * child)
        epi.g.append(sum(terms[1:], terms[0]) - bound)
        epi.g_lower.append(0.0)
        epi.g_upper.append(math.inf)

    at_least(r, root)
    return epi
