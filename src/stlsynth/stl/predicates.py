"""Geometric predicates with batched parameters, evaluated in PyTorch and in CasADi.

A predicate is true at a step when ``h(x_k) > 0``; its robustness is ``h(x_k)``. Parameters
(box corners, disc centres and radii, half-space normals) are either shared by the whole batch
(shape ``tail``) or given per batch element (shape ``(B, *tail)``), because every instance of a
scenario has its own obstacles. For CasADi the parameters may be numbers or CasADi symbols
(one instance at a time), so one NLP serves every instance.

Numeric parameters must be finite, radii ``>= 0`` and box corners ordered. Numbers, arrays and
tensors are checked when the predicate is built (:class:`SpecError`). Numbers and arrays are
kept as read-only float64 copies; tensors are the caller's and may change in place, so they
are checked again each time the predicate is evaluated, after conversion to the signal's
dtype (:class:`SignalError` naming the parameter), and so are arrays evaluated in another
dtype than float64, where they could overflow. CasADi symbols cannot be checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl.formula import Predicate, real_float64

__all__ = ["AnyOf", "Box", "Circle", "FunctionPredicate", "Halfspace", "comparison"]

_CASADI_TYPES = (casadi.SX, casadi.MX, casadi.DM)


def _static_param(value: Any, what: str) -> Any:
    """Normalise a parameter: numbers and sequences become float64 arrays; tensors are checked
    for finiteness; CasADi values stay as they are."""
    if isinstance(value, _CASADI_TYPES):
        return value
    if isinstance(value, torch.Tensor):
        if value.is_complex() or not bool(torch.isfinite(value.detach()).all()):
            raise SpecError(f"{what} must be real and finite, got {_brief(value)} that is not")
        return value
    arr = real_float64(value, what, SpecError)
    if not np.all(np.isfinite(arr)):
        raise SpecError(f"{what} must be finite, got {_brief(value)}")
    arr.setflags(write=False)  # real_float64 made a copy: checked here once and for all
    return arr


def _checked(value: Any, signal: torch.Tensor) -> bool:
    """Whether ``value`` is a parameter checked once and for all (a read-only float64
    array of the predicate's own) for a signal in float64."""
    fixed = isinstance(value, np.ndarray) and not value.flags.writeable
    return fixed and signal.dtype == torch.float64


def _brief(value: Any) -> str:
    """``value`` for a one-line message: small values in full, large arrays by their shape."""
    shape = tuple(value.shape) if isinstance(value, (torch.Tensor, np.ndarray)) else None
    if shape is not None and int(np.prod(shape)) > 6:
        kind = "a tensor" if isinstance(value, torch.Tensor) else "an array"
        return f"{kind} of shape {shape}"
    text = repr(value.tolist()) if shape is not None else repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _ordered(lower: Any, upper: Any) -> bool:
    """Whether no entry of ``lower`` exceeds ``upper`` (True unless both are numeric)."""
    numeric = (torch.Tensor, np.ndarray)
    if not (isinstance(lower, numeric) and isinstance(upper, numeric)):
        return True
    if isinstance(lower, np.ndarray) and isinstance(upper, np.ndarray):
        return not bool(np.any(lower > upper))
    lo, up = torch.as_tensor(lower).detach(), torch.as_tensor(upper).detach()
    try:
        return not bool((lo > up.to(lo.device)).any())
    except RuntimeError:  # shapes that do not broadcast are refused when evaluated
        return True


def _non_negative(value: Any) -> bool:
    """Whether a tensor or array has no negative entry (True for other values)."""
    if isinstance(value, torch.Tensor):
        return not bool((value.detach() < 0).any())
    if isinstance(value, np.ndarray):
        return not bool(np.any(value < 0))
    return True


def _dims(dims: Any, what: str) -> tuple[int, ...]:
    items = tuple(dims) if isinstance(dims, (tuple, list, range, np.ndarray)) else (dims,)
    ok = len(items) > 0 and all(
        isinstance(d, (int, np.integer)) and not isinstance(d, bool) and d >= 0 for d in items
    )
    if not ok:
        raise SpecError(f"{what} must be non-negative component indices, got {dims!r}")
    return tuple(int(d) for d in items)


def _torch_param(
    value: Any, signal: torch.Tensor, tail: tuple[int, ...], what: str
) -> torch.Tensor:
    """``value`` as a tensor of shape ``(B or 1, 1, *tail)`` on the signal's dtype and device."""
    if isinstance(value, _CASADI_TYPES):
        raise SignalError(f"{what} is a CasADi value and cannot be evaluated with torch")
    # A read-only array is copied: torch does not wrap one.
    make = torch.tensor if isinstance(value, np.ndarray) else torch.as_tensor
    t = make(value, dtype=signal.dtype, device=signal.device)
    idx = None if _checked(value, signal) else _non_finite_index(t)
    if idx is not None:
        raise SignalError(
            f"{what} has the non-finite value {t.detach()[idx].item()} at index {idx} "
            f"(in {signal.dtype}); predicate parameters must be finite"
        )
    batch = signal.shape[0]
    if tuple(t.shape) == tail:
        return t.reshape(1, 1, *tail)
    if t.ndim == len(tail) + 1 and tuple(t.shape[1:]) == tail and t.shape[0] in (1, batch):
        return t.reshape(t.shape[0], 1, *tail)
    raise SignalError(
        f"{what} has shape {tuple(t.shape)}; expected {tail} or ({batch}, *{tail}) "
        f"for a batch of {batch} signals"
    )


def _non_finite_index(t: torch.Tensor) -> tuple[int, ...] | None:
    """Index of the first NaN or infinite entry of ``t``, or None. A finite sum (one
    synchronisation) proves every entry finite; only a non-finite sum is looked into."""
    t = t.detach()
    if math.isfinite(float(t.sum())):
        return None
    bad = torch.nonzero(~torch.isfinite(t))
    return tuple(int(i) for i in bad[0]) if len(bad) else None


def _select(signal: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """``signal[..., dims]``; a slice (a view, much faster than fancy indexing) when the
    dims are consecutive."""
    if dims == tuple(range(dims[0], dims[0] + len(dims))):
        return signal[..., dims[0] : dims[0] + len(dims)]
    return signal[..., list(dims)]


def _casadi_param(value: Any, size: int, what: str) -> Any:
    """``value`` as a CasADi column of ``size`` entries (a single instance)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, casadi.DM):
        value = np.array(value)
    if isinstance(value, np.ndarray):
        if not np.all(np.isfinite(value)):
            raise SignalError(f"{what} has a non-finite value; predicate parameters must be finite")
        if value.size != size:
            raise SignalError(
                f"{what} has shape {value.shape}; CasADi evaluates one instance, "
                f"so it needs exactly {size} value(s)"
            )
        return casadi.DM(value.reshape(size, 1))
    if value.numel() != size:
        raise SignalError(f"{what} has {value.numel()} entries, expected {size}")
    return casadi.reshape(value, size, 1)


@dataclass(frozen=True, eq=False)
class Halfspace(Predicate):
    """``h(x) = normal . x[dims] - offset``: the half-space beyond a hyperplane.

    Parameters
    ----------
    dims
        Indices of the signal components the normal applies to, length ``d``.
    normal
        Shape ``(d,)`` or ``(B, d)``.
    offset
        Shape ``()`` or ``(B,)``.
    name
        Name used when printing; ``None`` prints ``x[i] > c`` for single-component comparisons.
    """

    dims: tuple[int, ...]
    normal: Any
    offset: Any
    name: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dims", _dims(self.dims, "Halfspace.dims"))
        object.__setattr__(self, "normal", _static_param(self.normal, "Halfspace.normal"))
        object.__setattr__(self, "offset", _static_param(self.offset, "Halfspace.offset"))
        self._check_name()

    def evaluate(self, signal: torch.Tensor, minimum: Callable) -> torch.Tensor:
        """``h`` at every step: ``signal`` (B, L, n) -> (B, L)."""
        d = len(self.dims)
        normal = _torch_param(self.normal, signal, (d,), "Halfspace.normal")
        offset = _torch_param(self.offset, signal, (), "Halfspace.offset")
        return (_select(signal, self.dims) * normal).sum(-1) - offset

    def evaluate_casadi(self, traj: Any, minimum: Callable) -> Any:
        """``h`` at every step: ``traj`` (L, n) CasADi matrix -> (L, 1)."""
        d = len(self.dims)
        normal = _casadi_param(self.normal, d, "Halfspace.normal")
        offset = _casadi_param(self.offset, 1, "Halfspace.offset")
        out = -offset[0] * casadi.DM.ones(traj.shape[0], 1)
        for i, dim in enumerate(self.dims):
            out = out + normal[i] * traj[:, dim]
        return out

    def _comparison_text(self) -> str | None:
        if (
            len(self.dims) == 1
            and isinstance(self.normal, np.ndarray)
            and isinstance(self.offset, np.ndarray)
            and self.normal.shape in ((), (1,))
            and self.offset.shape == ()
        ):
            a = float(self.normal.reshape(()))
            b = float(self.offset)
            if a == 1.0:
                return f"x[{self.dims[0]}] > {b!r}"
            if a == -1.0:
                return f"x[{self.dims[0]}] < {-b!r}"
        return None

    def describe(self) -> str:
        text = self._comparison_text()
        if text is not None:
            return text
        return f"halfspace(dims={self.dims}, normal={self.normal}, offset={self.offset})"


def comparison(index: int, op: str, value: float, name: str | None = None) -> Halfspace:
    """The predicate ``x[index] > value`` (``op=">"``) or ``x[index] < value`` (``op="<"``).

    Robustness is ``x[index] - value`` or ``value - x[index]``. ``>=`` and ``<=`` are accepted
    as synonyms: in robustness semantics they coincide with the strict forms.
    """
    value = float(value)
    if not np.isfinite(value):
        raise SpecError(f"comparison threshold must be finite, got {value!r}")
    if op in (">", ">="):
        return Halfspace((index,), (1.0,), value, name=name)
    if op in ("<", "<="):
        return Halfspace((index,), (-1.0,), -value, name=name)
    raise SpecError(f"comparison operator must be one of > >= < <=, got {op!r}")


@dataclass(frozen=True, eq=False)
class Box(Predicate):
    """An axis-aligned box: ``h(x) = min_i min(x[dims_i] - lower_i, upper_i - x[dims_i])``.

    Positive inside. Under :class:`~stlsynth.stl.Smooth` semantics the min over the ``2d``
    margins is the smooth min, as for the conjunction of the box's half-spaces.

    Parameters
    ----------
    lower, upper
        Corners, shape ``(d,)`` or ``(B, d)``.
    dims
        The signal components of the box's axes (default the first two, a planar position).
    name
        Name used when printing.
    """

    lower: Any
    upper: Any
    dims: tuple[int, ...] = (0, 1)
    name: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dims", _dims(self.dims, "Box.dims"))
        lower = _static_param(self.lower, "Box.lower")
        upper = _static_param(self.upper, "Box.upper")
        if isinstance(lower, np.ndarray) and isinstance(upper, np.ndarray):
            if lower.shape != upper.shape or lower.shape[-1:] != (len(self.dims),):
                raise SpecError(
                    f"Box.lower {lower.shape} and Box.upper {upper.shape} must both have "
                    f"last axis of length len(dims) = {len(self.dims)}"
                )
        if not _ordered(lower, upper):
            raise SpecError(f"Box.lower {_brief(lower)} exceeds Box.upper {_brief(upper)}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        self._check_name()

    def evaluate(self, signal: torch.Tensor, minimum: Callable) -> torch.Tensor:
        """``h`` at every step: ``signal`` (B, L, n) -> (B, L)."""
        d = len(self.dims)
        lower = _torch_param(self.lower, signal, (d,), "Box.lower")
        upper = _torch_param(self.upper, signal, (d,), "Box.upper")
        checked = _checked(self.lower, signal) and _checked(self.upper, signal)
        if not checked and not _ordered(lower, upper):
            raise SignalError("Box.lower exceeds Box.upper in some entry")
        x = _select(signal, self.dims)
        margins = torch.cat([x - lower, upper - x], dim=-1)
        return minimum(margins, -1)

    def evaluate_casadi(self, traj: Any, minimum: Callable) -> Any:
        """``h`` at every step: ``traj`` (L, n) CasADi matrix -> (L, 1)."""
        d = len(self.dims)
        lower = _casadi_param(self.lower, d, "Box.lower")
        upper = _casadi_param(self.upper, d, "Box.upper")
        cols = []
        for i, dim in enumerate(self.dims):
            cols.append(traj[:, dim] - lower[i])
            cols.append(upper[i] - traj[:, dim])
        return minimum(cols)

    def describe(self) -> str:
        return f"box(dims={self.dims}, lower={self.lower}, upper={self.upper})"


@dataclass(frozen=True, eq=False)
class Circle(Predicate):
    """A disc (ball): ``h(x) = radius - ||x[dims] - center||``, positive inside.

    With ``inside=False`` the sign flips: ``h(x) = ||x[dims] - center|| - radius``, positive
    outside (the robustness of "not in the obstacle").

    Parameters
    ----------
    center
        Shape ``(d,)`` or ``(B, d)``.
    radius
        Shape ``()`` or ``(B,)``.
    dims
        The signal components of the position (default ``(0, 1)``).
    inside
        Whether the predicate holds inside (default) or outside the disc.
    name
        Name used when printing.
    """

    center: Any
    radius: Any
    dims: tuple[int, ...] = (0, 1)
    inside: bool = True
    name: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dims", _dims(self.dims, "Circle.dims"))
        object.__setattr__(self, "center", _static_param(self.center, "Circle.center"))
        radius = _static_param(self.radius, "Circle.radius")
        if not _non_negative(radius):
            raise SpecError(f"Circle.radius must be >= 0, got {_brief(radius)}")
        object.__setattr__(self, "radius", radius)
        self._check_name()

    def evaluate(self, signal: torch.Tensor, minimum: Callable) -> torch.Tensor:
        """``h`` at every step: ``signal`` (B, L, n) -> (B, L)."""
        d = len(self.dims)
        center = _torch_param(self.center, signal, (d,), "Circle.center")
        radius = _torch_param(self.radius, signal, (), "Circle.radius")
        if not _checked(self.radius, signal) and not _non_negative(radius):
            raise SignalError("Circle.radius has a negative entry; it must be >= 0")
        dist = torch.linalg.vector_norm(_select(signal, self.dims) - center, dim=-1)
        return radius - dist if self.inside else dist - radius

    def evaluate_casadi(self, traj: Any, minimum: Callable) -> Any:
        """``h`` at every step: ``traj`` (L, n) CasADi matrix -> (L, 1)."""
        d = len(self.dims)
        center = _casadi_param(self.center, d, "Circle.center")
        radius = _casadi_param(self.radius, 1, "Circle.radius")[0]
        sq = 0
        for i, dim in enumerate(self.dims):
            sq = sq + (traj[:, dim] - center[i]) ** 2
        dist = casadi.sqrt(sq)
        return radius - dist if self.inside else dist - radius

    def describe(self) -> str:
        where = "inside" if self.inside else "outside"
        return f"circle(dims={self.dims}, center={self.center}, radius={self.radius}, {where})"


@dataclass(frozen=True, eq=False)
class FunctionPredicate(Predicate):
    """A user-defined predicate ``h`` given as a batched torch function.

    Parameters
    ----------
    fn
        Maps a signal of shape (B, L, n) to ``h`` of shape (B, L). It must be differentiable
        in torch where gradients are wanted. Its values must be finite: robustness refuses a
        NaN or infinite value with :class:`SignalError` (in exact and smooth semantics
        alike), rather than let it vanish in a min, max or log-sum-exp.
    name
        Name used when printing and parsing.
    casadi_fn
        Optional: maps a CasADi (L, n) matrix to an (L, 1) column, so the predicate can also be
        compiled with :func:`stlsynth.stl.to_casadi`.
    width
        The number of signal components ``fn`` reads at least (checked before evaluating).
    """

    fn: Callable[[torch.Tensor], torch.Tensor]
    name: str | None = None
    casadi_fn: Callable[[Any], Any] | None = None
    width: int = 0

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise SpecError(f"FunctionPredicate.fn must be callable, got {self.fn!r}")
        self._check_name()

    @property
    def required_width(self) -> int:
        return self.width

    def evaluate(self, signal: torch.Tensor, minimum: Callable) -> torch.Tensor:
        """``h`` at every step: ``signal`` (B, L, n) -> (B, L)."""
        out = self.fn(signal)
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != tuple(signal.shape[:2]):
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise SignalError(
                f"predicate {self} returned {got}; expected a tensor of shape "
                f"{tuple(signal.shape[:2])} (batch, steps)"
            )
        if not torch.is_floating_point(out):
            raise SignalError(
                f"predicate {self} returned a tensor of dtype {out.dtype}; expected a "
                "floating-point one"
            )
        return out

    def evaluate_casadi(self, traj: Any, minimum: Callable) -> Any:
        """``h`` at every step through ``casadi_fn``: (L, n) -> (L, 1)."""
        if self.casadi_fn is None:
            raise SpecError(f"predicate {self} has no casadi_fn, so it cannot go to CasADi")
        return self.casadi_fn(traj)

    def describe(self) -> str:
        return f"function({getattr(self.fn, '__name__', 'h')})"


@dataclass(frozen=True, eq=False)
class AnyOf(Predicate):
    """``h(x) = max_i h_i(x)``: inside any of several regions (their union).

    The same robustness as the disjunction of the member predicates, as one named
    predicate: a task names a whole set of objects this way (``G !obstacles``). Under
    :class:`~stlsynth.stl.Smooth` semantics the max is the smooth max.

    Parameters
    ----------
    members
        The predicates, at least one.
    name
        Name used when printing.
    """

    members: tuple[Predicate, ...]
    name: str | None = None

    def __post_init__(self) -> None:
        members = tuple(self.members)
        if not members or not all(isinstance(m, Predicate) for m in members):
            raise SpecError(f"AnyOf needs at least one predicate, got {members!r}")
        object.__setattr__(self, "members", members)
        self._check_name()

    @property
    def required_width(self) -> int:
        return max(m.required_width for m in self.members)

    def evaluate(self, signal: torch.Tensor, minimum: Callable) -> torch.Tensor:
        """``h`` at every step: ``signal`` (B, L, n) -> (B, L)."""
        values = torch.stack([m.evaluate(signal, minimum) for m in self.members], -1)
        return -minimum(-values, -1)

    def evaluate_casadi(self, traj: Any, minimum: Callable) -> Any:
        """``h`` at every step: ``traj`` (L, n) CasADi matrix -> (L, 1)."""
        return -minimum([-m.evaluate_casadi(traj, minimum) for m in self.members])

    def describe(self) -> str:
        return "any of (" + ", ".join(str(m) for m in self.members) + ")"
