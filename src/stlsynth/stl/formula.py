"""STL formulas as an immutable abstract syntax tree.

Formulas are frozen dataclasses, so they compare by value, hash, and can be shared freely.
Time is discrete: intervals are in steps, ``[a, b]`` with integers ``0 <= a <= b``, and ``b``
may be ``None`` (unbounded: to the end of the signal). Build formulas with the classes or with
the operators ``&`` (and), ``|`` (or), ``~`` (not) and :meth:`Formula.implies`, or parse them
from text with :func:`stlsynth.stl.parse`. ``str(phi)`` is text that parses back to ``phi``.

Every operation on a formula (printing, comparing, hashing, evaluating) recurses once per level
of nesting, so a formula may nest at most :data:`MAX_DEPTH` levels and have at most
:data:`MAX_NODES` nodes; building a deeper or larger one raises :class:`SpecError`. Each node
records its depth, size and horizons when it is built, so these checks cost nothing later.

The semantics (paper section II, with predicates true when ``h(x) > 0``) live in
:mod:`stlsynth.stl.robustness` and :mod:`stlsynth.stl.casadi`.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from stlsynth.errors import SignalError, SpecError

__all__ = [
    "MAX_DEPTH",
    "MAX_NODES",
    "RESERVED_NAMES",
    "Always",
    "And",
    "Eventually",
    "Formula",
    "Implies",
    "Interval",
    "NaryOperator",
    "Not",
    "Or",
    "Predicate",
    "TemporalOperator",
    "Until",
    "as_interval",
    "check_length",
    "check_width",
    "real_float64",
]

#: The deepest a formula may nest: nodes on its longest root-to-leaf path, the predicate
#: included (a predicate alone has depth 1). Printing, comparing and evaluating a formula each
#: recurse once or a few times per level; at this depth they stay well inside Python's default
#: recursion limit of 1000 frames, even when called from deep inside other code.
MAX_DEPTH = 100

#: The most nodes a formula may have, a sub-formula shared by several parents counted once per
#: parent (as printing and evaluating visit it). Guards against formulas built by repeated
#: sharing (``phi = phi & ~phi`` in a loop), whose text and evaluation grow exponentially.
MAX_NODES = 100_000

#: Words of the text syntax that cannot name a predicate.
RESERVED_NAMES = frozenset({"F", "G", "U", "x", "inf"})
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def _check_int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, np.integer):
            return int(value)
        raise SpecError(f"{what} must be an integer number of steps, got {value!r}")
    return value


@dataclass(frozen=True)
class Interval:
    """A discrete time interval ``[start, end]`` in steps, both ends included.

    Parameters
    ----------
    start
        First step offset, an integer ``>= 0``.
    end
        Last step offset, an integer ``>= start``, or ``None`` for "to the end of the signal".
    """

    start: int = 0
    end: int | None = None

    def __post_init__(self) -> None:
        start = _check_int(self.start, "interval start")
        object.__setattr__(self, "start", start)
        if start < 0:
            raise SpecError(f"interval start must be >= 0, got {start}")
        if self.end is not None:
            end = _check_int(self.end, "interval end")
            object.__setattr__(self, "end", end)
            if end < start:
                raise SpecError(f"interval [{start}, {end}] has start > end")

    def window(self, horizon: int) -> tuple[int, int]:
        """Offsets ``(a, b)`` of the interval cut at a signal's last step.

        Parameters
        ----------
        horizon
            The largest offset that can matter (the last step index ``T``).

        Returns
        -------
        tuple of int
            ``(a, min(b, horizon))``; the window is empty when ``a > b``.
        """
        end = horizon if self.end is None else min(self.end, horizon)
        return self.start, end

    def __str__(self) -> str:
        end = "inf" if self.end is None else str(self.end)
        return f"[{self.start},{end}]"


def as_interval(value: Interval | tuple[int, int | None] | list | None) -> Interval:
    """Convert ``None``, ``(a, b)`` or an :class:`Interval` to an :class:`Interval`.

    ``None`` means ``[0, inf)``: the whole remaining signal.
    """
    if value is None:
        return Interval(0, None)
    if isinstance(value, Interval):
        return value
    if isinstance(value, (tuple, list)) and len(value) == 2:
        return Interval(value[0], value[1])
    raise SpecError(f"interval must be (start, end) or an Interval, got {value!r}")


class Formula(ABC):
    """Base class of all STL formulas (abstract).

    Subclasses are frozen dataclasses. ``precedence`` orders the binding strength of the text
    syntax, from ``->`` (0, weakest) to atoms (5).
    """

    precedence: ClassVar[int]

    @property
    @abstractmethod
    def children(self) -> tuple[Formula, ...]:
        """The direct sub-formulas, in order."""

    def __and__(self, other: Formula) -> And:
        _check_formula(other, "right operand of &")
        left = self.args if isinstance(self, And) else (self,)
        right = other.args if isinstance(other, And) else (other,)
        return And(*left, *right)

    def __or__(self, other: Formula) -> Or:
        _check_formula(other, "right operand of |")
        left = self.args if isinstance(self, Or) else (self,)
        right = other.args if isinstance(other, Or) else (other,)
        return Or(*left, *right)

    def __invert__(self) -> Not:
        return Not(self)

    def implies(self, other: Formula) -> Implies:
        """The formula ``self -> other``."""
        return Implies(self, other)

    def walk(self) -> Iterator[Formula]:
        """Every node of the formula, parents before children (pre-order)."""
        stack: list[Formula] = [self]
        while stack:
            node = stack.pop()
            yield node
            stack.extend(reversed(node.children))

    @property
    def depth(self) -> int:
        """Number of nodes on the longest root-to-leaf path (a predicate has depth 1)."""
        return self._measures()[0]

    @property
    def size(self) -> int:
        """Number of nodes, a sub-formula shared by several parents counted once per parent."""
        return self._measures()[1]

    @property
    def min_horizon(self) -> int:
        """The smallest last step index ``T`` at which no window is empty at step 0.

        An operator evaluated at step ``s`` with interval ``[a, b]`` looks at steps from
        ``s + a`` on, and its operand is needed from step ``s + a`` (the left operand of Until
        from ``s``). ``min_horizon`` is the largest sum of interval starts along a path from the
        root to a predicate: a signal of ``T + 1`` steps with ``T >= min_horizon`` gives every
        operator at least one step at the first step it is evaluated.
        """
        return self._measures()[2]

    @property
    def horizon(self) -> int | None:
        """How many steps after step ``t`` the robustness at ``t`` reads, ``None`` if unbounded.

        The usual STL horizon: ``0`` for a predicate, ``b + horizon(arg)`` for ``F[a,b]`` and
        ``G[a,b]``, ``b + max(horizon(left), horizon(right))`` for ``U[a,b]``, the largest
        horizon of the operands otherwise. On a signal with ``T >= horizon`` the robustness at
        step 0 involves no window cut at the last step.
        """
        return self._measures()[3]

    def _measures(self) -> tuple[int, int, int, int | None]:
        """``(depth, size, min_horizon, horizon)``, recorded when the node was built."""
        cached = self.__dict__.get("_measured")
        return cached if cached is not None else _measure(self)

    def __str__(self) -> str:
        return _format(self)


def _check_formula(value: Any, what: str) -> None:
    if not isinstance(value, Formula):
        raise SpecError(f"{what} must be an STL Formula, got {type(value).__name__}")


def _measure(node: Formula) -> tuple[int, int, int, int | None]:
    """``(depth, size, min_horizon, horizon)`` of ``node`` from its children's records."""
    kids = [c._measures() for c in node.children]
    depth = 1 + max((k[0] for k in kids), default=0)
    size = 1 + sum(k[1] for k in kids)
    interval = getattr(node, "interval", None)
    start = interval.start if isinstance(interval, Interval) else 0
    end = interval.end if isinstance(interval, Interval) else 0
    # The left operand of Until is needed from step s, every other operand from s + start.
    offsets = [0, start] if isinstance(node, Until) else [start] * len(kids)
    min_horizon = max((off + k[2] for off, k in zip(offsets, kids)), default=0)
    horizons = [k[3] for k in kids]
    horizon = None if end is None or None in horizons else end + max(horizons, default=0)
    return depth, size, min_horizon, horizon


def _record_measures(node: Formula) -> None:
    """Store the node's measures; refuse a node deeper than MAX_DEPTH or larger than
    MAX_NODES."""
    measures = _measure(node)
    depth, size = measures[0], measures[1]
    if depth > MAX_DEPTH:
        raise SpecError(
            f"formula is nested too deeply: {depth} levels, and the limit is MAX_DEPTH = "
            f"{MAX_DEPTH} (nodes on the longest root-to-leaf path)"
        )
    if size > MAX_NODES:
        raise SpecError(f"formula has {size} nodes; the limit is MAX_NODES = {MAX_NODES}")
    object.__setattr__(node, "_measured", measures)


def check_length(formula: Formula, steps: int) -> None:
    """Refuse a signal too short for ``formula``: one on which a window at step 0 is empty.

    Windows that reach past the last step are cut there; a window that holds no step of the
    signal at all, at the first step its operator is evaluated, would make the robustness at
    step 0 ``+inf`` or ``-inf`` only because the signal ended, so it is an error.

    Parameters
    ----------
    formula
        The formula to evaluate.
    steps
        The number of steps ``T + 1`` of the signal.

    Raises
    ------
    SignalError
        When ``steps - 1 < formula.min_horizon``, naming both and the formula's horizon.
    """
    need = formula.min_horizon
    if steps - 1 >= need:
        return
    horizon = "unbounded" if formula.horizon is None else f"{formula.horizon} steps"
    raise SignalError(
        f"signal has {steps} steps (T = {steps - 1}) but the formula needs at least "
        f"{need + 1}: its operators' windows start up to {need} steps after step 0 (its "
        f"horizon is {horizon}), so a window would hold no step of the signal"
    )


def check_width(formula: Formula, width: int, what: str) -> None:
    """Refuse a signal with fewer components than a predicate of ``formula`` reads.

    Parameters
    ----------
    formula
        The formula to evaluate.
    width
        The number of components of the signal.
    what
        The signal in the message, as its noun phrase (``"signal"``, ``"trajectory"``).

    Raises
    ------
    SignalError
        Naming the first predicate that reads past the last component.
    """
    for node in formula.walk():
        if isinstance(node, Predicate) and node.required_width > width:
            raise SignalError(
                f"{what} has {width} components but predicate {node} reads component "
                f"{node.required_width - 1}"
            )


def real_float64(value: Any, what: str, error: type[Exception]) -> np.ndarray:
    """``value`` as a float64 array; complex values are refused, not cut to their real part.

    Parameters
    ----------
    value
        Numbers, nested sequences or an array.
    what
        What ``value`` is, for the message (``"signal"``, ``"Circle.center"``).
    error
        The error to raise (:class:`SignalError` for signals, :class:`SpecError` for the
        parameters of a formula).
    """
    try:
        arr = np.asarray(value)
        real = arr.dtype.kind != "c"
        if real:
            arr = arr.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{what} must be a numeric array, got {type(value).__name__}") from exc
    if not real:
        raise error(f"{what} must be real, got complex values ({arr.dtype})")
    return arr


class Predicate(Formula):
    """An atomic proposition ``h(x) > 0`` (abstract; see :mod:`stlsynth.stl.predicates`).

    Concrete predicates are frozen dataclasses with a ``name`` field; a named predicate prints
    as its name, so it round-trips through :func:`~stlsynth.stl.parse` when the same name is
    passed in ``predicates=``. Parameters may be arrays, so equality compares values with
    :func:`numpy.array_equal` rather than the dataclass default.
    """

    precedence: ClassVar[int] = 5
    name: str | None

    @property
    def children(self) -> tuple[Formula, ...]:
        return ()

    @property
    def required_width(self) -> int:
        """The smallest number of signal components the predicate can read (0 if unknown):
        one past the largest of its ``dims``, for a predicate on signal components."""
        dims = getattr(self, "dims", ())
        return max(dims) + 1 if dims else 0

    @abstractmethod
    def describe(self) -> str:
        """A description of the predicate for messages and unnamed printing."""

    def _check_name(self) -> None:
        name = self.name
        if name is None:
            return
        if not isinstance(name, str) or not _NAME_RE.match(name) or name in RESERVED_NAMES:
            raise SpecError(
                f"predicate name {name!r} is not usable in the text syntax: it must be an "
                f"identifier and not one of {sorted(RESERVED_NAMES)}"
            )

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        from dataclasses import fields

        return all(
            _values_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
        )

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.name))

    def __str__(self) -> str:
        return self.name if self.name is not None else self.describe()


def _values_equal(a: Any, b: Any) -> bool:
    if a is b:
        return True
    try:
        import torch

        if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
            if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
                return False
            return a.shape == b.shape and bool(torch.equal(a.cpu(), b.cpu()))
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        return a.shape == b.shape and bool(np.array_equal(a, b))
    if isinstance(a, (int, float, str, tuple, type(None), bool)):
        return bool(a == b)
    return False  # symbolic (CasADi) or opaque values: only identical objects are equal


@dataclass(frozen=True)
class Not(Formula):
    """Negation: robustness ``-rho(arg)``."""

    arg: Formula
    precedence: ClassVar[int] = 4

    def __post_init__(self) -> None:
        _check_formula(self.arg, "argument of Not")
        _record_measures(self)

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.arg,)


@dataclass(frozen=True, init=False)
class NaryOperator(Formula):
    """An operator over two or more formulas (abstract): And and Or."""

    args: tuple[Formula, ...]

    def __init__(self, *args: Formula) -> None:
        if type(self) is NaryOperator:
            raise TypeError("NaryOperator is abstract: build an And or an Or")
        _check_nary(args, type(self).__name__)
        object.__setattr__(self, "args", tuple(args))
        _record_measures(self)

    @property
    def children(self) -> tuple[Formula, ...]:
        return self.args


@dataclass(frozen=True, init=False)
class And(NaryOperator):
    """Conjunction of two or more formulas: robustness ``min`` of the arguments."""

    precedence: ClassVar[int] = 2


@dataclass(frozen=True, init=False)
class Or(NaryOperator):
    """Disjunction of two or more formulas: robustness ``max`` of the arguments."""

    precedence: ClassVar[int] = 1


def _check_nary(args: tuple[Any, ...], name: str) -> None:
    if len(args) < 2:
        raise SpecError(f"{name} needs at least two arguments, got {len(args)}")
    for i, a in enumerate(args):
        _check_formula(a, f"argument {i} of {name}")


@dataclass(frozen=True)
class Implies(Formula):
    """Implication ``left -> right``, i.e. ``~left | right``."""

    left: Formula
    right: Formula
    precedence: ClassVar[int] = 0

    def __post_init__(self) -> None:
        _check_formula(self.left, "left side of Implies")
        _check_formula(self.right, "right side of Implies")
        _record_measures(self)

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.left, self.right)


@dataclass(frozen=True)
class TemporalOperator(Formula):
    """An operator over the steps ``t + [a, b]`` of one argument (abstract): Eventually and
    Always."""

    arg: Formula
    interval: Interval = field(default_factory=Interval)
    precedence: ClassVar[int] = 4

    def __post_init__(self) -> None:
        if type(self) is TemporalOperator:
            raise TypeError("TemporalOperator is abstract: build an Eventually or an Always")
        _check_formula(self.arg, f"argument of {type(self).__name__}")
        object.__setattr__(self, "interval", as_interval(self.interval))
        _record_measures(self)

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.arg,)


@dataclass(frozen=True)
class Eventually(TemporalOperator):
    """``F[a,b] arg``: ``arg`` holds at some step of ``t + [a, b]``; robustness the max."""


@dataclass(frozen=True)
class Always(TemporalOperator):
    """``G[a,b] arg``: ``arg`` holds at every step of ``t + [a, b]``; robustness the min."""


@dataclass(frozen=True)
class Until(Formula):
    """``left U[a,b] right``, with the paper's semantics (``t1`` included).

    ``rho(t) = max over t1 in t+[a,b] of min(rho_right(t1), min over t2 in [t, t1] of
    rho_left(t2))``. RTAMT and some other tools take ``t2`` in ``[t, t1)`` instead; the two
    agree whenever ``rho_left(t1) >= rho_right(t1)``.
    """

    left: Formula
    right: Formula
    interval: Interval = field(default_factory=Interval)
    precedence: ClassVar[int] = 3

    def __post_init__(self) -> None:
        _check_formula(self.left, "left side of Until")
        _check_formula(self.right, "right side of Until")
        object.__setattr__(self, "interval", as_interval(self.interval))
        _record_measures(self)

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.left, self.right)


def _wrap(phi: Formula, min_precedence: int) -> str:
    text = _format(phi)
    return text if phi.precedence >= min_precedence else f"({text})"


def _format(phi: Formula) -> str:
    """Text of ``phi`` in the grammar of :func:`stlsynth.stl.parse`, minimally parenthesised."""
    if isinstance(phi, Predicate):
        return str(phi)
    if isinstance(phi, Not):
        return "!" + _unary_operand(phi.arg)
    if isinstance(phi, (Eventually, Always)):
        op = "F" if isinstance(phi, Eventually) else "G"
        return f"{op}{phi.interval} " + _unary_operand(phi.arg)
    if isinstance(phi, And):
        return " & ".join(_wrap(a, 3) for a in phi.args)
    if isinstance(phi, Or):
        return " | ".join(_wrap(a, 2) for a in phi.args)
    if isinstance(phi, Implies):
        return f"{_wrap(phi.left, 1)} -> {_wrap(phi.right, 0)}"
    if isinstance(phi, Until):
        return f"{_wrap(phi.left, 4)} U{phi.interval} {_wrap(phi.right, 4)}"
    raise SpecError(f"cannot print formula node of type {type(phi).__name__}")


def _unary_operand(arg: Formula) -> str:
    # Unnamed comparisons are atoms, but "!(x[0] > 1.0)" reads better than "!x[0] > 1.0".
    if isinstance(arg, Predicate) and arg.name is None:
        return f"({arg})"
    return _wrap(arg, 4)
