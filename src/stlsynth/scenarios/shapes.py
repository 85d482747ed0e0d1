"""Geometry of the shapes a task places: boxes (``[lower corner, upper corner]``), discs
(``[centre, radius]``) and points (``[centre]``), each a flat row of numbers of a position
of dimension ``d``."""

from __future__ import annotations

import numpy as np

__all__ = ["centre", "distance", "inside", "signed_distance", "touches"]


def centre(kind: str, rows: np.ndarray, d: int) -> np.ndarray:
    """The centres (..., d) of shapes of one kind, their rows (..., W) as in
    :func:`distance`: a box's middle, a disc's or a point's centre."""
    if kind == "box":
        return (rows[..., :d] + rows[..., d : 2 * d]) / 2
    return rows[..., :d]


def distance(kind_a: str, a: np.ndarray, kind_b: str, b: np.ndarray, d: int) -> float:
    """Distance between two shapes (0 when they touch or overlap; a point is a disc of
    radius 0).

    Parameters
    ----------
    kind_a, kind_b
        ``"box"``, ``"disc"`` or ``"point"``.
    a, b
        The shapes' rows: (2d,) for a box, (d + 1,) for a disc, (d,) for a point (longer
        rows are read from their start).
    d
        Dimension of the positions.
    """
    if kind_a == "box" and kind_b == "box":
        gap = np.maximum(np.maximum(a[:d] - b[d:], b[:d] - a[d:]), 0.0)
        return float(np.linalg.norm(gap))
    if kind_a == "box":
        return distance(kind_b, b, kind_a, a, d)
    c, r = a[:d], (a[d] if kind_a == "disc" else 0.0)
    if kind_b == "box":
        gap = np.maximum(np.maximum(b[:d] - c, c - b[d:]), 0.0)
        return max(float(np.linalg.norm(gap)) - r, 0.0)
    rb = b[d] if kind_b == "disc" else 0.0
    return max(float(np.linalg.norm(c - b[:d])) - r - rb, 0.0)


def touches(kind_a: str, a: np.ndarray, kind_b: str, b: np.ndarray, d: int, gap: float) -> bool:
    """Whether two shapes (rows as in :func:`distance`) come within ``gap`` of each other.
    Two discs compare centres (``|c_a - c_b| <= r_a + r_b + gap``), so the test is exact at
    ``gap = 0``."""
    if kind_a in ("disc", "point") and kind_b in ("disc", "point"):
        ra = a[d] if kind_a == "disc" else 0.0
        rb = b[d] if kind_b == "disc" else 0.0
        return bool(np.linalg.norm(a[:d] - b[:d]) <= ra + rb + gap)
    return distance(kind_a, a, kind_b, b, d) <= gap


def signed_distance(point: np.ndarray, kind: str, obj: np.ndarray, d: int) -> float:
    """Signed distance from a point (d,) to a shape (its row as in :func:`distance`;
    negative inside)."""
    if kind == "box":
        excess = np.maximum(obj[:d] - point, point - obj[d:])
        outside = float(np.linalg.norm(np.maximum(excess, 0.0)))
        return outside + min(float(excess.max()), 0.0)
    r = obj[d] if kind == "disc" else 0.0
    return float(np.linalg.norm(point - obj[:d])) - r


def inside(points: np.ndarray, kind: str, obj: np.ndarray, d: int, margin: float = 0.0) -> bool:
    """Whether every point (V, d) lies strictly inside a shape (its row as in
    :func:`distance`) grown by ``margin`` (so does their hull); never inside a point."""
    if kind == "box":
        return bool(((points > obj[:d] - margin) & (points < obj[d:] + margin)).all())
    if kind == "disc":
        return bool(np.linalg.norm(points - obj[:d], axis=-1).max() < obj[d] + margin)
    return False
