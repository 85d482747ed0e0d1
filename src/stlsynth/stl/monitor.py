"""Online monitoring: the robustness interval of a formula on the prefix of a signal so far.

A signal of known length ``T + 1`` arrives one step at a time. After the steps ``0..k`` the
monitor gives, for each signal of the batch, the interval ``[lo, hi]`` that holds the exact
robustness at step 0 of *every* continuation: the predicates' values at the steps still to
come are unknown, anywhere in ``(-inf, inf)``, and the interval is what min and max make
of that (interval arithmetic through the formula: negation swaps the ends, the other
operators are monotone). So ``lo > 0`` means satisfied whatever comes, ``hi <= 0`` violated
whatever comes; at the last step ``lo == hi`` is the robustness of
:func:`stlsynth.stl.robustness`. The bounds are sound; they are tight where each predicate
occurrence varies on its own (a formula that uses one predicate twice, as in ``p & !p``,
may get looser bounds than its true range).

Windows are cut at the last step ``T`` as in :func:`~stlsynth.stl.robustness`.
"""

from __future__ import annotations

import functools
from typing import Any, Literal

import numpy as np
import torch

from stlsynth.errors import SignalError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import Formula, Predicate, check_length
from stlsynth.stl.semantics import Exact, check_evaluation

__all__ = ["OnlineMonitor", "Verdict"]

Verdict = Literal["satisfied", "violated", "undecided"]

_Bounds = tuple[np.ndarray, np.ndarray]  # lo, hi: (B, T+1) each


class OnlineMonitor:
    """The robustness interval of ``formula`` on a signal that grows by one step at a time.

    Parameters
    ----------
    formula
        The formula; its predicates may hold batched parameters (one row per signal).
    length
        The number of steps ``T + 1`` the whole signal will have.

    Examples
    --------
    >>> from stlsynth.stl import parse
    >>> m = OnlineMonitor(parse("F[0,3] x[0] > 1"), length=4)
    >>> m.update([[0.5]]).verdict()[0], m.update([[1.5]]).verdict()[0]
    ('undecided', 'satisfied')
    """

    def __init__(self, formula: Formula, length: int):
        check_evaluation(formula, Exact())
        if isinstance(length, bool) or not isinstance(length, int | np.integer) or length < 1:
            raise SignalError(f"length must be an integer number of steps >= 1, got {length!r}")
        check_length(formula, int(length))
        self.formula, self.length = formula, int(length)
        self.steps = 0
        self._leaves: dict[int, np.ndarray] = {}
        self._predicates = list(
            {id(n): n for n in formula.walk() if isinstance(n, Predicate)}.values()
        )
        self._width: int | None = None

    def update(self, x: Any) -> OnlineMonitor:
        """Append the next step: ``x`` (B, n), the B signals' values at step :attr:`steps`.

        Returns the monitor itself, so calls chain.
        """
        if self.steps >= self.length:
            raise SignalError(f"the signal has all its {self.length} steps already")
        signal = torch.as_tensor(np.asarray(x, dtype=np.float64))
        if signal.ndim != 2:
            raise SignalError(f"a step must have shape (B, n), got {tuple(signal.shape)}")
        if not bool(torch.isfinite(signal).all()):
            raise SignalError(f"step {self.steps} has a non-finite value")
        if signal.shape[1] != self._width:
            nodes.check_width(self.formula, signal.shape[1], "a step")
            self._width = signal.shape[1]
        for leaf in self._predicates:
            values = leaf.evaluate(signal[:, None, :], lambda v, d: v.min(d).values)
            column = self._leaves.setdefault(id(leaf), _unknown(len(signal), self.length))
            if column.shape[0] != len(signal):
                raise SignalError(f"every step must hold {column.shape[0]} signals")
            column[:, self.steps] = values[:, 0].numpy()
        self.steps += 1
        return self

    def interval(self) -> _Bounds:
        """``(lo, hi)``, each (B,): the bounds of the robustness at step 0 of every
        continuation of the steps so far."""
        if not self.steps:
            raise SignalError("no step yet: the interval is (-inf, inf)")
        lo, hi = self._bounds(self.formula, {})
        return lo[:, 0], hi[:, 0]

    def verdict(self) -> list[Verdict]:
        """Per signal: ``"satisfied"`` (``lo > 0``), ``"violated"`` (``hi <= 0``) or
        ``"undecided"``."""
        lo, hi = self.interval()
        return [
            "satisfied" if a > 0 else "violated" if b <= 0 else "undecided"
            for a, b in zip(lo.tolist(), hi.tolist(), strict=True)
        ]

    def _bounds(self, phi: Formula, memo: dict[int, _Bounds]) -> _Bounds:
        if id(phi) not in memo:
            memo[id(phi)] = self._node_bounds(phi, memo)
        return memo[id(phi)]

    def _node_bounds(self, phi: Formula, memo: dict[int, _Bounds]) -> _Bounds:
        if isinstance(phi, Predicate):
            values = self._leaves[id(phi)]
            known = values.copy()
            known[:, self.steps :] = -np.inf
            values = values.copy()
            values[:, self.steps :] = np.inf
            return known, values
        if isinstance(phi, nodes.Not):
            lo, hi = self._bounds(phi.arg, memo)
            return -hi, -lo
        if isinstance(phi, nodes.And | nodes.Or):
            reduce = np.minimum if isinstance(phi, nodes.And) else np.maximum
            parts = [self._bounds(a, memo) for a in phi.args]
            return reduce.reduce([p[0] for p in parts]), reduce.reduce([p[1] for p in parts])
        if isinstance(phi, nodes.Implies):
            (llo, lhi), (rlo, rhi) = self._bounds(phi.left, memo), self._bounds(phi.right, memo)
            return np.maximum(-lhi, rlo), np.maximum(-llo, rhi)
        if isinstance(phi, nodes.Eventually | nodes.Always):
            big = isinstance(phi, nodes.Eventually)
            lo, hi = self._bounds(phi.arg, memo)
            return _window(lo, phi.interval, big), _window(hi, phi.interval, big)
        if isinstance(phi, nodes.Until):
            left, right = self._bounds(phi.left, memo), self._bounds(phi.right, memo)
            return tuple(_until(left[i], right[i], phi.interval) for i in range(2))
        raise TypeError(f"cannot monitor a {type(phi).__name__}")  # pragma: no cover


def _unknown(batch: int, length: int) -> np.ndarray:
    return np.full((batch, length), np.nan)


def _window(v: np.ndarray, interval: nodes.Interval, big: bool) -> np.ndarray:
    """``out[t] = max`` (``big``) or ``min`` of ``v[t+a .. min(t+b, T)]``; an empty window
    gives ``-inf`` (max) or ``inf`` (min)."""
    fill = -np.inf if big else np.inf
    index = _window_index(v.shape[1], interval.start, interval.end)
    padded = np.concatenate([v, np.full((len(v), 1), fill)], 1)  # column L: the fill
    return (np.max if big else np.min)(padded[:, index], axis=-1)


@functools.cache
def _window_index(length: int, start: int, end: int | None) -> np.ndarray:
    """(L, w) column numbers of each step's window, ``length`` (the fill column) where the
    window holds fewer steps than ``w``."""
    last = length - 1
    width = length if end is None else end - start + 1
    t, j = np.arange(length)[:, None], np.arange(width)[None, :]
    col = t + start + j
    stop = last if end is None else np.minimum(t + end, last)
    return np.where(col <= stop, col, length)


def _until(left: np.ndarray, right: np.ndarray, interval: nodes.Interval) -> np.ndarray:
    """``out[s] = max_{t1 in window(s)} min(right[t1], min_{t2 in [s, t1]} left[t2])``."""
    L = left.shape[1]
    s, t1 = np.arange(L)[:, None], np.arange(L)[None, :]
    # held[b, s, t1] = min(left[b, s..t1]) for t1 >= s.
    held = np.minimum.accumulate(np.where(t1 >= s, left[:, None, :], np.inf), axis=2)
    end = L - 1 if interval.end is None else np.minimum(s + interval.end, L - 1)
    inside = (t1 >= s + interval.start) & (t1 <= end)
    values = np.where(inside, np.minimum(right[:, None, :], held), -np.inf)
    return values.max(axis=2)
