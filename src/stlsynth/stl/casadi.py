"""STL robustness compiled to CasADi expressions, for nonlinear programs solved by IPOPT.

The same formulas, predicates and semantics as :mod:`stlsynth.stl.robustness`, on one
trajectory: a symbolic (or numeric) matrix of shape ``(T+1, n)``. Predicate parameters may be
CasADi symbols, so a single NLP can be built once and solved for many instances. Values equal
the torch ones (to rounding; the torch log-sum-exp drops terms below ``exp(-60)``).

The same inputs are refused, with :class:`~stlsynth.errors.SignalError`: a numeric trajectory
with a NaN or infinite entry, one too short for the formula (a window at step 0 would be
empty; :func:`~stlsynth.stl.formula.check_length`), and, for a numeric trajectory, a NaN or
infinite predicate value (CasADi's ``fmin`` and ``fmax`` would drop a NaN silently).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import reduce
from typing import Any

import casadi
import numpy as np

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import Formula, Predicate, check_length, check_width, real_float64
from stlsynth.stl.semantics import Exact, Semantics, Smooth, check_evaluation

__all__ = ["MinMaxNode", "robustness_tree", "to_casadi", "to_casadi_trace"]

# An entry of a robustness trace: a CasADi scalar, or a float +-inf where a window is empty.
_Entry = Any


@dataclass(frozen=True, eq=False)
class MinMaxNode:
    """A node of the exact robustness as a tree: ``op`` (``"min"`` or ``"max"``) over
    ``children`` (nodes, CasADi scalars, or +-inf floats). Built by :func:`robustness_tree`,
    with negations pushed down to the predicates and nested min/max of the same kind merged."""

    op: str
    children: tuple


class _Tree:
    """Internal semantics: build :class:`MinMaxNode` trees instead of reducing."""


@dataclass(frozen=True)
class _Columns:
    cols: tuple


def _as_casadi_matrix(trajectory: Any, formula: Formula) -> Any:
    if isinstance(trajectory, (casadi.SX, casadi.MX, casadi.DM)):
        traj = trajectory
    else:
        arr = real_float64(trajectory, "trajectory", SignalError)
        if arr.ndim != 2:
            raise SignalError(f"trajectory must have shape (T+1, n), got {arr.shape}")
        traj = casadi.DM(arr)
    if isinstance(traj, casadi.DM) and not np.all(np.isfinite(np.array(traj))):
        raise SignalError("trajectory has non-finite values")
    rows, cols = traj.shape
    if rows == 0 or cols == 0:
        raise SignalError(f"trajectory has an empty axis: shape {traj.shape}")
    check_width(formula, cols, "trajectory")
    check_length(formula, rows)
    return traj


def to_casadi(formula: Formula, trajectory: Any, semantics: Semantics = Exact()) -> Any:
    """Robustness of ``formula`` at step 0 as a CasADi expression.

    Parameters
    ----------
    formula
        The STL formula.
    trajectory
        CasADi ``SX``/``MX``/``DM`` or array of shape (T+1, n).
    semantics
        :class:`Exact` (``fmin``/``fmax``, non-smooth) or :class:`Smooth` (log-sum-exp).

    Returns
    -------
    casadi.SX or casadi.MX or casadi.DM
        A 1x1 expression (``DM`` when the trajectory is numeric). A window that lies wholly
        past the end at a later step gives +-inf, as in :func:`stlsynth.stl.robustness`.

    Raises
    ------
    SignalError
        A bad or too short trajectory, or a non-finite numeric parameter or predicate value.
    """
    check_evaluation(formula, semantics)
    traj = _as_casadi_matrix(trajectory, formula)
    return _to_expr(_evaluate(formula, traj, 0, 0, semantics)[0], traj)


def to_casadi_trace(formula: Formula, trajectory: Any, semantics: Semantics = Exact()) -> Any:
    """Robustness of ``formula`` at every step ``t = 0..T`` as a CasADi column (T+1, 1)."""
    check_evaluation(formula, semantics)
    traj = _as_casadi_matrix(trajectory, formula)
    entries = _evaluate(formula, traj, 0, traj.shape[0] - 1, semantics)
    return casadi.vertcat(*[_to_expr(e, traj) for e in entries])


def robustness_tree(formula: Formula, trajectory: Any) -> Any:
    """The exact robustness at step 0 as a min/max tree over predicate values.

    Used to build exact (epigraph) formulations of the robustness for an NLP.

    Returns
    -------
    MinMaxNode or casadi.SX or float
        The root: a node, a single predicate value, or +-inf.
    """
    check_evaluation(formula, Exact())
    traj = _as_casadi_matrix(trajectory, formula)
    return _evaluate(formula, traj, 0, 0, _Tree())[0]


def _to_expr(entry: _Entry, traj: Any) -> Any:
    if isinstance(entry, float):
        kind = type(traj) if not isinstance(traj, casadi.DM) else casadi.DM
        return kind(entry)
    return entry


def _is(entry: _Entry, value: float) -> bool:
    return isinstance(entry, float) and entry == value


def _reduce_max(items: list[_Entry], sem: Semantics) -> _Entry:
    items = [x for x in items if not _is(x, -math.inf)]
    if any(_is(x, math.inf) for x in items):
        return math.inf
    if not items:
        return -math.inf
    if len(items) == 1:
        return items[0]
    if isinstance(sem, _Tree):
        return MinMaxNode("max", _merged_children(items, "max"))
    v = casadi.vertcat(*items)
    m = casadi.mmax(v)
    if isinstance(sem, Smooth):
        k = sem.temperature
        return m + casadi.log(casadi.sum1(casadi.exp(k * (v - m)))) / k
    return m


def _merged_children(items: list[_Entry], op: str) -> tuple:
    """The children of ``op`` over ``items``: nested nodes of the same ``op`` merged into it,
    each entry once (min and max ignore repeats), so shared sub-trees stay shared."""
    flat: dict[int, _Entry] = {}
    for x in items:
        for child in x.children if isinstance(x, MinMaxNode) and x.op == op else (x,):
            flat.setdefault(id(child), child)
    return tuple(flat.values())


def _neg(entry: _Entry) -> _Entry:
    if isinstance(entry, MinMaxNode):
        # Negate each node once and remember it, so a sub-tree shared by many parents (windows
        # overlap) is not copied once per parent, which grows exponentially with nesting.
        negation = entry.__dict__.get("_negation")
        if negation is None:
            op = "min" if entry.op == "max" else "max"
            negation = MinMaxNode(op, tuple(_neg(c) for c in entry.children))
            object.__setattr__(entry, "_negation", negation)
            object.__setattr__(negation, "_negation", entry)
        return negation
    return -entry


def _reduce_min(items: list[_Entry], sem: Semantics) -> _Entry:
    if not isinstance(sem, _Tree):
        return _neg(_reduce_max([_neg(x) for x in items], sem))
    # Built directly rather than as -max(-items), so entries keep their identity and repeats
    # are merged.
    items = [x for x in items if not _is(x, math.inf)]
    if any(_is(x, -math.inf) for x in items):
        return -math.inf
    if not items:
        return math.inf
    if len(items) == 1:
        return items[0]
    return MinMaxNode("min", _merged_children(items, "min"))


def _columns_min(cols: list[Any], sem: Semantics) -> Any:
    """Elementwise min of CasADi columns (used inside predicates such as Box)."""
    if len(cols) == 1:
        return cols[0]
    if isinstance(sem, _Tree):
        return _Columns(tuple(cols))
    if isinstance(sem, Smooth):
        k = sem.temperature
        neg = [-c for c in cols]
        m = reduce(casadi.fmax, neg)
        total = reduce(lambda s, c: s + casadi.exp(k * (c - m)), neg, 0)
        return -(m + casadi.log(total) / k)
    return reduce(casadi.fmin, cols)


def _check_numeric(pred: Predicate, col: Any, lo: int) -> None:
    """Refuse a NaN or infinite numeric predicate value (symbolic values cannot be checked)."""
    cols = col.cols if isinstance(col, _Columns) else (col,)
    for c in cols:
        if isinstance(c, casadi.DM):
            values = np.array(c).ravel()
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                raise SignalError(
                    f"predicate {pred} has the non-finite value {values[bad[0]]} at step "
                    f"{lo + int(bad[0])}; predicate values must be finite"
                )


def _evaluate(phi: Formula, traj: Any, lo: int, hi: int, sem: Semantics) -> list[_Entry]:
    """Robustness entries of ``phi`` at steps ``lo..hi``."""
    last = traj.shape[0] - 1
    if isinstance(phi, Predicate):
        col = phi.evaluate_casadi(traj[lo : hi + 1, :], lambda cols: _columns_min(cols, sem))
        _check_numeric(phi, col, lo)
        if isinstance(col, _Columns):
            return [_reduce_min([c[i] for c in col.cols], sem) for i in range(hi - lo + 1)]
        return [col[i] for i in range(hi - lo + 1)]
    if isinstance(phi, nodes.Not):
        return [_neg(e) for e in _evaluate(phi.arg, traj, lo, hi, sem)]
    if isinstance(phi, (nodes.And, nodes.Or)):
        parts = [_evaluate(a, traj, lo, hi, sem) for a in phi.args]
        op = _reduce_min if isinstance(phi, nodes.And) else _reduce_max
        return [op(list(vals), sem) for vals in zip(*parts)]
    if isinstance(phi, nodes.Implies):
        left = _evaluate(phi.left, traj, lo, hi, sem)
        right = _evaluate(phi.right, traj, lo, hi, sem)
        return [_reduce_max([_neg(x), y], sem) for x, y in zip(left, right)]
    if isinstance(phi, (nodes.Eventually, nodes.Always)):
        is_f = isinstance(phi, nodes.Eventually)
        a, b = phi.interval.window(last - lo)
        if a > b:
            return [-math.inf if is_f else math.inf] * (hi - lo + 1)
        clo, chi = lo + a, min(hi + b, last)
        child = _evaluate(phi.arg, traj, clo, chi, sem)
        op = _reduce_max if is_f else _reduce_min
        out = []
        for t in range(lo, hi + 1):
            window = child[t + a - clo : min(t + b, last) - clo + 1]
            out.append(op(window, sem))
        return out
    if isinstance(phi, nodes.Until):
        a, b = phi.interval.window(last - lo)
        if a > b:
            return [-math.inf] * (hi - lo + 1)
        chi = min(hi + b, last)
        left = _evaluate(phi.left, traj, lo, chi, sem)
        right = _evaluate(phi.right, traj, lo, chi, sem)
        out = []
        for t in range(lo, hi + 1):
            candidates = []
            running: _Entry = math.inf
            for j in range(0, b + 1):
                t1 = t + j
                if t1 > last:
                    break
                running = left[t1 - lo] if j == 0 else _reduce_min([running, left[t1 - lo]], sem)
                if j >= a:
                    candidates.append(_reduce_min([right[t1 - lo], running], sem))
            out.append(_reduce_max(candidates, sem))
        return out
    raise SpecError(f"unknown formula node {type(phi).__name__}")
