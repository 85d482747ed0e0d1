"""How one set of random objects of a task is drawn: :class:`ObjectSampler`, the options of
a table ``scenario.objects.NAME``, checked as it is built."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stlsynth.validation import (
    FieldError,
    at_least,
    at_most,
    between,
    check_fields,
    each,
    option,
    ordered,
    show,
)

__all__ = ["PLACE", "ObjectSampler"]

#: The check of a coordinate of a place (a centre, a corner): finite, within 1e6 of 0.
PLACE = between(-1e6, 1e6)
_Corners = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True)
class ObjectSampler:
    """How one set of random objects is drawn (a table ``scenario.objects.NAME``).

    Parameters
    ----------
    kind
        ``"disc"``, ``"box"`` or ``"point"``.
    count
        Objects per instance: a number (0 to 1000), or ``[min, max]`` (1 <= min <= max):
        a number drawn uniformly per instance. The set keeps ``max`` rows; those past the
        drawn number repeat the set's first object, which changes no robustness (a max or
        a min over a set is the same with an object twice).
    center
        ``[lower corner, upper corner]`` of the box the centres are drawn from, uniformly.
    radius
        ``[min, max]`` of a disc's radius.
    size
        ``[min sides, max sides]`` of a box's sides, one entry per axis.
    clear_of
        Regions and earlier object sets these objects must not touch (objects of one set
        never touch each other, unless ``overlap``).
    gap
        The distance kept from what they must not touch (>= 0).
    overlap
        Whether the objects of this set may overlap each other (stepping stones, obstacle
        fields); they still keep ``gap`` from what ``clear_of`` names.
    start_clearance
        The distance kept from the initial position (>= 0).
    obstacle
        Whether the specification forbids entering these objects: an instance where every
        position reachable at some step lies inside one of them is provably infeasible.
    order
        The order of the set's rows: ``"drawn"`` (as they were drawn) or ``"nearest"``
        (sorted by the signed distance of the initial position to each object's shape,
        negative inside, nearest first). A set's robustness is the same in any order (a
        max or a min over its members); sorted rows give "the nearest target" a row of
        its own, which a controller that reads the rows in order (``train.pooling =
        "rows"``) and a signature of the cluster stage can name.
    """

    kind: Literal["disc", "box", "point"] = "disc"
    count: Any = 1
    center: _Corners = option(((0.0, 0.0), (1.0, 1.0)), each(each(PLACE)))  # noqa: RUF009
    radius: tuple[float, float] = option((0.5, 0.5), each(at_least(0), at_most(1e6)), ordered())
    size: _Corners = option(((1.0, 1.0), (1.0, 1.0)), each(each(at_least(0), at_most(1e6))))  # noqa: RUF009
    clear_of: tuple[str, ...] = ()
    gap: float = option(0.0, at_least(0), at_most(1e6))
    start_clearance: float = option(0.0, at_least(0), at_most(1e6))
    obstacle: bool = False
    overlap: bool = False
    order: Literal["drawn", "nearest"] = "drawn"

    def __post_init__(self) -> None:
        check_fields(self, None)
        object.__setattr__(self, "count", _count(self.count))
        lo, hi = self.center
        if len(lo) != len(hi) or any(a > b for a, b in zip(lo, hi)):
            problem = f"must be [lower, upper] with lower <= upper, got {show(self.center)}"
            raise FieldError("center", problem)
        slo, shi = self.size
        wrong = len(slo) != len(lo) or len(shi) != len(lo) or any(a > b for a, b in zip(slo, shi))
        if self.kind == "box" and wrong:
            problem = f"must be [min, max] sides, {len(lo)} each, min <= max, got {show(self.size)}"
            raise FieldError("size", problem)

    @property
    def dim(self) -> int:
        """Dimension of the positions."""
        return len(self.center[0])

    @property
    def rows(self) -> int:
        """The set's rows of the environment parameters: its largest number of objects."""
        return self.count if isinstance(self.count, int) else self.count[1]

    def number(self, rng: np.random.Generator) -> int:
        """How many objects an instance gets (drawn from ``rng`` for a range only)."""
        if isinstance(self.count, int):
            return self.count
        return int(rng.integers(self.count[0], self.count[1] + 1))

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One object's features: the centre, then the radius or the sides (box corners)."""
        c = np.array([rng.uniform(a, b) for a, b in zip(*self.center)])
        if self.kind == "disc":
            return np.append(c, rng.uniform(*self.radius))
        if self.kind == "box":
            half = np.array([rng.uniform(a, b) for a, b in zip(*self.size)]) / 2
            return np.concatenate([c - half, c + half])
        return c


def _count(value: Any) -> int | tuple[int, int]:
    """A ``count`` option checked: a number 0..1000 or ``[min, max]``, 1 <= min <= max."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 1000:
        return value
    if (
        isinstance(value, tuple | list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        and 1 <= value[0] <= value[1] <= 1000
    ):
        return (value[0], value[1])
    problem = "must be a number 0..1000 or [min, max] with 1 <= min <= max <= 1000, got "
    raise FieldError("count", problem + show(value))
