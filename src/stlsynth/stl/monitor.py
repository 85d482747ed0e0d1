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

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import Formula, Predicate, check_length
from stlsynth.stl.semantics import Exact, check_evaluation

__all__ = ["OnlineMonitor", "Verdict"]

Verdict = Literal["satisfied", "violated", "undecided"]

_Bounds = tuple[np.ndarray, np.ndarray]  # lo, hi: (B,) each
_Steps = tuple[int, int]  # first and last step, both included
_KINDS = (
    ("predicate", Predicate),
    ("not", nodes.Not),
    ("and", nodes.And),
    ("or", nodes.Or),
    ("implies", nodes.Implies),
    ("eventually", nodes.Eventually),
    ("always", nodes.Always),
    ("until", nodes.Until),
)


class OnlineMonitor:
    """The robustness interval of ``formula`` on a signal that grows by one step at a time.

    Incremental: each node of the formula keeps its bounds at the steps its parents read,
    and a new step recomputes only the entries whose window holds it.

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
        self._nodes = _post_order(formula)
        index = {id(n): i for i, n in enumerate(self._nodes)}
        self._children = [[index[id(c)] for c in _operands(n)] for n in self._nodes]
        self._needed = _needed_steps(self._nodes, self.length)
        self._kinds = [_kind(n) for n in self._nodes]
        self._leaves = self._nodes  # where the predicates' parameters come from
        self._reach = [_reach(n, self.length) for n in self._nodes]
        self._bounds: list[np.ndarray] | None = None  # per node: (2, B, L + 2), lo and hi
        self._width: int | None = None

    def update(self, x: Any, formula: Formula | None = None) -> OnlineMonitor:
        """Append the next step: ``x`` (B, n), the B signals' values at step :attr:`steps`.

        ``formula``, if given, is the monitor's formula with other predicate parameters:
        those of this step and, until another is given, of the steps after it (a world
        that changes as the signal runs, e.g. obstacles that move). Returns the monitor
        itself, so calls chain.
        """
        if self.steps >= self.length:
            raise SignalError(f"the signal has all its {self.length} steps already")
        signal = self._signal(x, None)[:, None, :]
        if formula is not None:
            self._use(formula)
        k = self.steps
        dirty: list[_Steps] = []
        for i, kind in enumerate(self._kinds):
            if kind == "predicate":
                values = self._leaves[i].evaluate(signal, _minimum)
                self._bounds[i][:, :, k] = values[:, 0].numpy()
                dirty.append((k, k))
            else:
                changed = _affected(kind, self._reach[i], self._children[i], dirty)
                dirty.append(self._refresh(i, changed))
        self.steps += 1
        return self

    def completed(self, rest: Any) -> np.ndarray:
        """The robustness (B,) at step 0 if the signal went on with ``rest`` (B, L - steps,
        n) to its end, the predicates of the last formula given; the monitor is left as it
        was."""
        L, k = self.length, self.steps
        if not k:
            raise SignalError("no step yet: give the whole signal to robustness() instead")
        rest = self._signal(rest, L - k)
        kept = [b.copy() for b in self._bounds]
        try:
            for i, kind in enumerate(self._kinds):
                if kind == "predicate":
                    self._bounds[i][:, :, k:L] = self._leaves[i].evaluate(rest, _minimum).numpy()
            for i, kind in enumerate(self._kinds):
                if kind != "predicate":
                    self._refresh(i, self._needed[i])
            return self._bounds[-1][0, :, 0].copy()
        finally:
            self._bounds = kept

    def _signal(self, x: Any, steps: int | None) -> torch.Tensor:
        """``x`` checked: (B, n) for one step (``steps`` None), else (B, steps, n)."""
        signal = torch.as_tensor(np.asarray(x, dtype=np.float64))
        shape = "(B, n)" if steps is None else f"(B, {steps}, n)"
        wrong = signal.ndim != 2 if steps is None else signal.shape[1:2] != (steps,)
        if wrong or signal.ndim != (2 if steps is None else 3):
            raise SignalError(f"a step must have shape {shape}, got {tuple(signal.shape)}")
        if not bool(torch.isfinite(signal).all()):
            raise SignalError(f"step {self.steps} has a non-finite value")
        if signal.shape[-1] != self._width:
            nodes.check_width(self.formula, signal.shape[-1], "a step")
            self._width = signal.shape[-1]
        if self._bounds is None:
            self._start(len(signal))
        elif self._bounds[0].shape[1] != len(signal):
            raise SignalError(f"every step must hold {self._bounds[0].shape[1]} signals")
        return signal

    def _use(self, formula: Formula) -> None:
        """Take the predicates of ``formula``, the monitor's formula with other parameters."""
        order = _post_order(formula)
        same = len(order) == len(self._nodes) and all(
            _kind(a) == k and getattr(a, "interval", None) == getattr(b, "interval", None)
            for a, b, k in zip(order, self._nodes, self._kinds, strict=True)
        )
        if not same:
            raise SpecError(
                f"{formula} is not the monitored formula {self.formula} with other predicates"
            )
        self._leaves = order

    def interval(self) -> _Bounds:
        """``(lo, hi)``, each (B,): the bounds of the robustness at step 0 of every
        continuation of the steps so far."""
        if not self.steps:
            raise SignalError("no step yet: the interval is (-inf, inf)")
        root = self._bounds[-1]
        return root[0, :, 0].copy(), root[1, :, 0].copy()

    def verdict(self) -> list[Verdict]:
        """Per signal: ``"satisfied"`` (``lo > 0``), ``"violated"`` (``hi <= 0``) or
        ``"undecided"``."""
        lo, hi = self.interval()
        return [
            "satisfied" if a > 0 else "violated" if b <= 0 else "undecided"
            for a, b in zip(lo.tolist(), hi.tolist(), strict=True)
        ]

    def _start(self, batch: int) -> None:
        """Bounds before any step: every predicate value unknown, ``(-inf, inf)``; columns
        ``L`` and ``L + 1`` hold ``-inf`` and ``inf``, the values of an empty window."""
        L = self.length
        bounds = np.empty((2, batch, L + 2))
        bounds[0], bounds[1] = -np.inf, np.inf
        bounds[:, :, L], bounds[:, :, L + 1] = -np.inf, np.inf
        self._bounds = [bounds.copy() for _ in self._nodes]
        for i, kind in enumerate(self._kinds):
            if kind != "predicate":
                self._refresh(i, self._needed[i])

    def _refresh(self, i: int, steps: _Steps | None) -> _Steps | None:
        """Recompute node ``i`` at ``steps`` (first, last) cut to the steps it is read at;
        the steps recomputed, or ``None``."""
        steps = _overlap(steps, self._needed[i])
        if steps is None:
            return None
        kind, t = self._kinds[i], slice(steps[0], steps[1] + 1)
        parts = [self._bounds[j] for j in self._children[i]]
        out = self._bounds[i]
        if kind == "not":
            out[0, :, t], out[1, :, t] = -parts[0][1, :, t], -parts[0][0, :, t]
        elif kind in ("and", "or"):
            reduce = np.minimum if kind == "and" else np.maximum
            out[:, :, t] = reduce.reduce([p[:, :, t] for p in parts])
        elif kind == "implies":
            left, right = parts
            out[0, :, t] = np.maximum(-left[1, :, t], right[0, :, t])
            out[1, :, t] = np.maximum(-left[0, :, t], right[1, :, t])
        elif kind in ("eventually", "always"):
            interval = self._nodes[i].interval
            big = kind == "eventually"
            index = _window_index(self.length, interval.start, interval.end, big)
            window = parts[0][:, :, index[t]]
            out[:, :, t] = window.max(-1) if big else window.min(-1)
        else:  # until
            for b in range(2):
                out[b, :, t] = _until(parts[0][b], parts[1][b], self._nodes[i].interval, steps)
        return steps


def _post_order(formula: Formula) -> list[Formula]:
    """Every node of ``formula`` once, each after its operands (the root last)."""
    order: dict[int, Formula] = {}

    def visit(node: Formula) -> None:
        if id(node) not in order:
            for child in _operands(node):
                visit(child)
            order[id(node)] = node

    visit(formula)
    return list(order.values())


def _operands(node: Formula) -> tuple[Formula, ...]:
    if isinstance(node, nodes.Not | nodes.Eventually | nodes.Always):
        return (node.arg,)
    if isinstance(node, nodes.And | nodes.Or):
        return tuple(node.args)
    if isinstance(node, nodes.Implies | nodes.Until):
        return (node.left, node.right)
    if isinstance(node, Predicate):
        return ()
    raise TypeError(f"cannot monitor a {type(node).__name__}")  # pragma: no cover


def _last(interval: nodes.Interval, length: int) -> int:
    """The window's last offset, ``length - 1`` for an unbounded one."""
    return length - 1 if interval.end is None else interval.end


def _needed_steps(order: list[Formula], length: int) -> list[_Steps | None]:
    """Per node of ``order``: the steps (first, last) its parents read, the root's step 0."""
    index = {id(n): i for i, n in enumerate(order)}
    needed: list[_Steps | None] = [None] * len(order)
    needed[-1] = (0, 0)
    for i in range(len(order) - 1, -1, -1):
        node, steps = order[i], needed[i]
        if steps is None or isinstance(node, Predicate):
            continue
        first, last = steps
        if isinstance(node, nodes.Eventually | nodes.Always | nodes.Until):
            a, b = node.interval.start, _last(node.interval, length)
            reach = (first + a, min(last + b, length - 1))
            reads = [(first, reach[1]), reach] if isinstance(node, nodes.Until) else [reach]
        else:
            reads = [steps] * len(_operands(node))
        for child, read in zip(_operands(node), reads, strict=True):
            j = index[id(child)]
            valid = read if read[0] <= read[1] else None
            needed[j] = _union(needed[j], valid)
    return needed


def _affected(
    kind: str, reach: _Steps | None, children: list[int], dirty: list[_Steps | None]
) -> _Steps | None:
    """The steps of a node whose value reads a changed step of an operand; ``reach``, the
    window's first and last offsets for a temporal node."""
    changed = [dirty[j] for j in children]
    if reach is not None:
        a, b = reach
        shifted = [None if c is None else (c[0] - b, c[1] - a) for c in changed]
        if kind == "until" and changed[0] is not None:
            shifted[0] = (changed[0][0] - b, changed[0][1])
        changed = shifted
    out = None
    for steps in changed:
        out = _union(out, steps)
    return out


def _kind(node: Formula) -> str:
    for kind, cls in _KINDS:
        if isinstance(node, cls):
            return kind
    raise TypeError(f"cannot monitor a {type(node).__name__}")  # pragma: no cover


def _reach(node: Formula, length: int) -> _Steps | None:
    """A temporal node's first and last window offsets, ``None`` for any other."""
    if isinstance(node, nodes.Eventually | nodes.Always | nodes.Until):
        return node.interval.start, _last(node.interval, length)
    return None


def _minimum(values: torch.Tensor, dim: int) -> torch.Tensor:
    return values.min(dim).values


def _union(a: _Steps | None, b: _Steps | None) -> _Steps | None:
    if a is None or b is None:
        return a if b is None else b
    return min(a[0], b[0]), max(a[1], b[1])


def _overlap(a: _Steps | None, b: _Steps | None) -> _Steps | None:
    if a is None or b is None:
        return None
    first, last = max(a[0], b[0]), min(a[1], b[1])
    return (first, last) if first <= last else None


@functools.cache
def _window_index(length: int, start: int, end: int | None, big: bool) -> np.ndarray:
    """(L, w) column numbers of each step's window; where the window holds fewer steps
    than ``w``, the column of the empty window's value: ``L`` (``-inf``, for a max) or
    ``L + 1`` (``inf``, for a min)."""
    last = length - 1
    width = length if end is None else end - start + 1
    t, j = np.arange(length)[:, None], np.arange(width)[None, :]
    col = t + start + j
    stop = last if end is None else np.minimum(t + end, last)
    return np.where(col <= stop, col, length if big else length + 1)


def _until(
    left: np.ndarray, right: np.ndarray, interval: nodes.Interval, steps: _Steps
) -> np.ndarray:
    """``out[s] = max_{t1 in window(s)} min(right[t1], min_{t2 in [s, t1]} left[t2])`` for
    ``s`` in ``steps``; ``left`` and ``right`` (B, L + 2), the last two columns unused."""
    L = left.shape[1] - 2
    left, right = left[:, :L], right[:, :L]
    s, t1 = np.arange(steps[0], steps[1] + 1)[:, None], np.arange(L)[None, :]
    # held[b, s, t1] = min(left[b, s..t1]) for t1 >= s.
    held = np.minimum.accumulate(np.where(t1 >= s, left[:, None, :], np.inf), axis=2)
    end = L - 1 if interval.end is None else np.minimum(s + interval.end, L - 1)
    inside = (t1 >= s + interval.start) & (t1 <= end)
    values = np.where(inside, np.minimum(right[:, None, :], held), -np.inf)
    return values.max(axis=2)
