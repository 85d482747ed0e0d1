"""An exact, smooth (epigraph) encoding of ``r <= rho(X)`` for nonlinear programs.

The exact robustness is a min/max tree over predicate values (negations pushed to the
leaves; :func:`stlsynth.stl.casadi.robustness_tree`). ``bound <= min(children)`` becomes
``bound <= child`` for every child; ``bound <= max(children)`` becomes ``bound <= sum_i
lambda_i z_i`` with ``lambda`` on the simplex and ``z_i <= child_i`` (a new variable per
non-leaf child). Maximising ``r`` then reaches ``rho`` exactly at a vertex of every simplex,
with smooth constraints only (bilinear ones), unlike ``fmin``/``fmax``.

The tree shares sub-trees (overlapping windows of temporal operators), and each shared node
is encoded once: a max node's ``lambda`` and its sum, and a non-leaf child's ``z``, are made
on its first use and reused by every later parent. Each reuse stays exact, because the
shared ``z`` is bounded by its own node only and the shared sum can reach its node's maximum
for every parent at once; the encoding grows with the number of distinct nodes and edges,
not with the number of root-to-leaf paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi

from stlsynth.errors import SpecError
from stlsynth.stl.casadi import MinMaxNode

__all__ = ["Epigraph", "build_epigraph", "exact_value"]


@dataclass(frozen=True)
class Epigraph:
    """The variables and constraints of ``r <= rho``.

    Attributes
    ----------
    r
        The robustness variable (maximise it).
    variables
        Every new variable (``r`` first), CasADi scalars, (n_v,).
    lower, upper
        Their bounds, (n_v,).
    g, g_lower, g_upper
        Constraints ``g_lower <= g <= g_upper``, (n_g,).
    guesses
        For each variable, a CasADi expression of the trajectory giving a consistent initial
        value (the exact value of its subtree; one-hot simplex weights), (n_v,).
    """

    r: Any
    variables: tuple
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    g: tuple
    g_lower: tuple[float, ...]
    g_upper: tuple[float, ...]
    guesses: tuple


def exact_value(node: Any) -> Any:
    """The exact value of a tree (``fmin``/``fmax``), as a CasADi expression or float.

    Each shared node is evaluated once, so the expression is as small as the tree.
    """
    return _exact(node, {})


def _exact(node: Any, memo: dict[int, Any]) -> Any:
    """:func:`exact_value`, with the values of the nodes met so far by identity."""
    if not isinstance(node, MinMaxNode):
        return node
    if id(node) not in memo:
        values = [_exact(c, memo) for c in node.children]
        op = casadi.fmin if node.op == "min" else casadi.fmax
        out = values[0]
        for v in values[1:]:
            out = op(out, v)
        memo[id(node)] = out
    return memo[id(node)]


def build_epigraph(root: Any) -> Epigraph:
    """The epigraph encoding of ``r <= root`` (see the module docstring).

    Parameters
    ----------
    root
        A tree of :func:`~stlsynth.stl.casadi.robustness_tree`: a
        :class:`~stlsynth.stl.casadi.MinMaxNode`, a CasADi scalar or a float.

    Raises
    ------
    SpecError
        When the tree is ``-inf`` where it must be met: the specification cannot be
        satisfied within the horizon.
    """
    encoder = _Encoder(root)
    encoder.at_least(encoder.r, root)
    return encoder.epigraph()


class _Encoder:
    """The encoding under construction, with what is already encoded of each shared node.

    The tree is held for the encoder's life, so node identities stay valid.
    """

    def __init__(self, root: Any) -> None:
        self.root = root
        self.values: dict[int, Any] = {}  # exact values, by node identity
        self.sums: dict[int, Any] = {}  # max node -> its sum_i lambda_i z_i
        self.bounded: dict[int, Any] = {}  # non-leaf child of a max node -> its z
        self.variables: list = []
        self.lower: list[float] = []
        self.upper: list[float] = []
        self.guesses: list = []
        self.g: list = []
        self.g_lower: list[float] = []
        self.g_upper: list[float] = []
        self.r = casadi.SX.sym("r")
        self.add_variable(self.r, -math.inf, math.inf, _exact(root, self.values))

    def epigraph(self) -> Epigraph:
        """The encoding as built so far."""
        return Epigraph(
            r=self.r,
            variables=tuple(self.variables),
            lower=tuple(self.lower),
            upper=tuple(self.upper),
            g=tuple(self.g),
            g_lower=tuple(self.g_lower),
            g_upper=tuple(self.g_upper),
            guesses=tuple(self.guesses),
        )

    def add_variable(self, symbol: Any, lower: float, upper: float, guess: Any) -> None:
        """A new variable with its bounds and initial value."""
        self.variables.append(symbol)
        self.lower.append(lower)
        self.upper.append(upper)
        self.guesses.append(guess)

    def add_constraint(self, expr: Any, lower: float, upper: float) -> None:
        """A constraint ``lower <= expr <= upper``."""
        self.g.append(expr)
        self.g_lower.append(lower)
        self.g_upper.append(upper)

    def at_least(self, bound: Any, node: Any) -> None:
        """Encode ``bound <= node``."""
        if isinstance(node, float):
            if node == -math.inf:
                raise SpecError("the specification cannot be satisfied within the horizon")
            return  # bound <= +inf always holds
        if not isinstance(node, MinMaxNode):
            self.add_constraint(node - bound, 0.0, math.inf)
            return
        if node.op == "min":
            for child in node.children:
                self.at_least(bound, child)
            return
        total = self.max_sum(node)
        if total is not None:
            self.add_constraint(total - bound, 0.0, math.inf)

    def max_sum(self, node: MinMaxNode) -> Any:
        """``sum_i lambda_i z_i`` of a max node, made on its first use; ``None`` when the
        max is ``+inf`` (nothing to encode)."""
        if id(node) not in self.sums:
            children = [c for c in node.children if not (isinstance(c, float) and c == -math.inf)]
            if any(isinstance(c, float) for c in children):
                self.sums[id(node)] = None  # a +inf child: the max is +inf
            else:
                lam = self.simplex(children)
                terms = [lam[i] * self.upper_value(c) for i, c in enumerate(children)]
                self.sums[id(node)] = sum(terms[1:], terms[0])
        return self.sums[id(node)]

    def simplex(self, children: list) -> Any:
        """Weights ``lambda`` (one per child) on the simplex, one-hot at the first maximising
        child (ties broken by position) in the initial guess."""
        lam = casadi.SX.sym("lam", len(children))
        values = [_exact(c, self.values) for c in children]
        top = casadi.mmax(casadi.vertcat(*values))
        for i in range(len(children)):
            is_first = values[i] >= top
            for j in range(i):
                is_first = casadi.logic_and(is_first, values[j] < top)
            self.add_variable(lam[i], 0.0, 1.0, casadi.if_else(is_first, 1.0, 0.0))
        self.add_constraint(casadi.sum1(lam) - 1, 0.0, 0.0)
        return lam

    def upper_value(self, child: Any) -> Any:
        """A child of a max node, or for a non-leaf child its ``z <= child``, made once."""
        if not isinstance(child, MinMaxNode):
            return child
        if id(child) not in self.bounded:
            z = casadi.SX.sym("z")
            self.add_variable(z, -math.inf, math.inf, _exact(child, self.values))
            self.bounded[id(child)] = z
            self.at_least(z, child)
        return self.bounded[id(child)]
