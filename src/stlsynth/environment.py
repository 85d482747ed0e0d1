"""The environment schema: named sets of objects, each set of one kind.

An instance's environment parameters are one array ``params`` (N_rows, width): the rows of
each set in the schema's order, one row per object, its kind's features first and zeros
after them up to the widest kind. The schema says which rows are which, so the classifier
pools each set on its own (permutation invariant within a set, not across sets) and the
controller encodes each object by its kind, relative to the robot's position.

Kinds (``d`` is the dimension of the position):

``disc``
    ``[c_1 .. c_d, r]``: a ball of centre ``c`` and radius ``r``.
``box``
    ``[lo_1 .. lo_d, hi_1 .. hi_d]``: an axis-aligned box.
``point``
    ``[c_1 .. c_d]``: a point (a target, a landmark).
``vector``
    Any ``size`` numbers with no spatial meaning: the controller sees them as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

__all__ = ["KINDS", "Environment", "ObjectSet", "object_inputs"]

#: The object kinds and their feature sizes for a position of dimension ``d``
#: (``vector`` has the size its set gives).
KINDS: dict[str, str] = {
    "disc": "d + 1 (centre, radius)",
    "box": "2 d (lower corner, upper corner)",
    "point": "d (position)",
    "vector": "size (any numbers, not spatial)",
}


@dataclass(frozen=True)
class ObjectSet:
    """A named set of ``count`` objects of one kind.

    Attributes
    ----------
    name
        The set's name (its members are ``name1``, ``name2``, ... in specifications).
    kind
        One of :data:`KINDS`.
    count
        Number of objects (>= 0).
    dim
        Dimension of the position the objects live in (spatial kinds).
    size
        Features per object; only for ``vector`` (the others derive it from ``dim``).
    """

    name: str
    kind: str
    count: int
    dim: int = 2
    size: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            known = ", ".join(KINDS)
            raise ValueError(f"object set {self.name!r}: unknown kind {self.kind!r} ({known})")
        if self.kind == "vector" and (self.size is None or self.size < 1):
            raise ValueError(f"object set {self.name!r}: a vector kind needs a size >= 1")
        if self.kind != "vector" and self.size not in (None, self.width):
            raise ValueError(
                f"object set {self.name!r}: a {self.kind} has {self.width} features, "
                f"not {self.size}"
            )
        if self.count < 0 or self.dim < 1:
            raise ValueError(f"object set {self.name!r}: need count >= 0 and dim >= 1")

    @property
    def width(self) -> int:
        """Features per object."""
        d = self.dim
        sizes = {"disc": d + 1, "box": 2 * d, "point": d}
        return sizes[self.kind] if self.kind in sizes else int(self.size or 0)

    @property
    def spatial(self) -> bool:
        """Whether the objects have a position (all kinds but ``vector``)."""
        return self.kind != "vector"

    def encoding_size(self, heading: bool) -> int:
        """Size of :func:`object_inputs` per object (``heading``: with body-frame offsets)."""
        d = self.dim
        sizes = {"disc": d + 2, "box": 2 * d + 1, "point": d + 1, "vector": self.width}
        extra = 2 if heading and self.spatial else 0
        return sizes[self.kind] + extra


@dataclass(frozen=True)
class Environment:
    """The schema of an instance's environment parameters: its object sets, in order.

    Attributes
    ----------
    sets
        The object sets; their rows follow each other in this order.
    """

    sets: tuple[ObjectSet, ...]

    def __post_init__(self) -> None:
        names = [s.name for s in self.sets]
        if len(set(names)) != len(names):
            raise ValueError(f"environment: object set names must differ, got {names}")

    @classmethod
    def of_width(cls, width: int, position_dims: int = 2, count: int = 0) -> Environment:
        """One set ``"obstacles"`` of rows of ``width``: discs where ``width`` is one more
        than the position's dimension, otherwise plain vectors."""
        if width == position_dims + 1:
            return cls((ObjectSet("obstacles", "disc", count, position_dims),))
        return cls((ObjectSet("obstacles", "vector", count, position_dims, width),))

    @property
    def width(self) -> int:
        """Columns of the parameter array: the widest kind (0 without sets)."""
        return max((s.width for s in self.sets), default=0)

    @property
    def n_rows(self) -> int:
        """Rows of the parameter array: every object of every set."""
        return sum(s.count for s in self.sets)

    def rows(self, name: str) -> slice:
        """The rows of set ``name``."""
        start = 0
        for s in self.sets:
            if s.name == name:
                return slice(start, start + s.count)
            start += s.count
        raise KeyError(f"environment has no object set {name!r}")

    def split(self, params: torch.Tensor) -> list[torch.Tensor]:
        """Each set's parameters (..., count, set width) from ``params`` (..., N_rows,
        width). A lone set takes whatever rows there are, so a model built for one count
        serves any count."""
        if len(self.sets) == 1:
            return [params[..., : self.sets[0].width]]
        out, start = [], 0
        for s in self.sets:
            out.append(params[..., start : start + s.count, : s.width])
            start += s.count
        return out

    def describe(self) -> list[list[object]]:
        """The schema as plain lists ``[name, kind, count, dim, width]`` (for model files)."""
        return [[s.name, s.kind, s.count, s.dim, s.width] for s in self.sets]

    @classmethod
    def from_description(cls, rows: Sequence[Sequence[object]]) -> Environment:
        """The inverse of :meth:`describe`."""
        sets = []
        for name, kind, count, dim, width in rows:
            size = int(width) if kind == "vector" else None  # type: ignore[call-overload]
            sets.append(ObjectSet(str(name), str(kind), int(count), int(dim), size))  # type: ignore[call-overload]
        return cls(tuple(sets))


def object_inputs(
    objects: ObjectSet, position: torch.Tensor, heading: torch.Tensor | None, params: torch.Tensor
) -> torch.Tensor:
    """What a controller sees of each object of a set, relative to the robot.

    Parameters
    ----------
    objects
        The set (its kind decides the encoding).
    position
        The robot's position (B, d).
    heading
        Its heading angle (B,), or ``None``: with it, spatial kinds add the offset of the
        object in the body frame (ahead, left).
    params
        The set's parameters (B, count, width).

    Returns
    -------
    torch.Tensor
        (B, count, :meth:`ObjectSet.encoding_size`): for a disc the offset of its centre,
        its radius and the clearance ``||offset|| - r``; for a box the offset of its centre,
        its half sides and the distance outside it (negative inside: the depth); for a point
        the offset and the distance; for a vector the parameters themselves.
    """
    if objects.kind == "vector":
        return params
    d = objects.dim
    if position.shape[-1] != d:
        raise ValueError(
            f"object set {objects.name!r} lives in {d} dimensions but the system's position "
            f"has {position.shape[-1]}"
        )
    p = position[:, None, :]
    if objects.kind == "box":
        lo, hi = params[..., :d], params[..., d : 2 * d]
        offset, half = (lo + hi) / 2 - p, (hi - lo) / 2
        excess = offset.abs() - half
        sq = (excess.clamp(min=0) ** 2).sum(-1, keepdim=True)
        # sqrt only where positive: its gradient at 0 is infinite (and inside it is 0).
        outside = torch.where(sq > 0, torch.sqrt(torch.where(sq > 0, sq, 1.0)), 0.0)
        inside = excess.max(-1, keepdim=True).values.clamp(max=0)
        parts = [offset, half, outside + inside]
    else:
        offset = params[..., :d] - p
        distance = torch.sqrt((offset * offset).sum(-1, keepdim=True) + 1e-12)
        if objects.kind == "disc":
            parts = [offset, params[..., d:], distance - params[..., d:]]
        else:
            parts = [offset, distance]
    if heading is not None:
        cos, sin = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
        ahead = cos * offset[..., 0] + sin * offset[..., 1]
        left = -sin * offset[..., 0] + cos * offset[..., 1]
        parts.append(torch.stack([ahead, left], -1))
    return torch.cat(parts, -1)
