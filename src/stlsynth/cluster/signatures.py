"""The signature of a trajectory under its specification: the option it takes at each choice.

A *choice point* of a specification is a node that a trajectory satisfies by satisfying any
one of several *options*, at a place where the specification's robustness increases with
the node's (under an even number of negations, the left side of an implication counting
as one):

* a disjunction ``a | b | ...`` (:class:`~stlsynth.stl.Or`): its arguments;
* an implication ``a -> b``: ``!a`` and ``b``;
* under an odd number of negations, a conjunction ``a & b & ...``: ``!a``, ``!b``, ...;
* an object set :class:`~stlsynth.stl.AnyOf` of two or more members: its members.

A disjunction or an object set under an odd number of negations is no choice (``G !(a | b)``
avoids both). The *steps* of a choice point are those at which the robustness of the
specification at step 0 reads the node's: step 0 for the root; ``s + [a, b]`` (cut at the
last step ``T``) for every step ``s`` of ``F[a,b] phi`` or ``G[a,b] phi``, for ``phi``;
``s + [0, b]`` and ``s + [a, b]`` for the left and right operand of ``U[a,b]``; the
parent's steps for every other operand.

For one trajectory, option ``i`` of a choice point is *satisfied first* at the earliest of
the point's steps at which its robustness trace (:func:`stlsynth.stl.robustness_trace`,
exact semantics; negated for a negated option) is ``> 0``; its *peak* is the largest value
of the trace over those steps. An option ``F[a,b] psi`` (or ``!G[a,b] psi``, which is
``F[a,b] !psi``) is read through its operand, repeatedly for nested ones: it is satisfied
first at the earliest step of ``s + [a, b]``, ``s`` a step of the point, at which the trace
of ``psi`` is ``> 0`` (the step a path enters a region, not the step 0 at which the ``F``
holds); its peak, and whether it holds at all, are the same either way (``F``'s robustness
is the max of ``psi``'s over the window).

The option the trajectory *takes* is the one satisfied first at the earliest step; among
several satisfied first at the same step, the one of highest peak, then the lowest index.
Where no option is satisfied at any of the steps, it takes the one of highest peak (the
nearest to being satisfied) and its first step is ``-1``. A choice point inside an option
that an enclosing choice point does not take is *inactive*: its option and first step are
both ``-1``.

:func:`cluster_signatures` groups trajectories by their signatures (the cluster stage's
``features = "signature"``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stlsynth.errors import ConfigError, SpecError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import Formula, Interval, check_length
from stlsynth.stl.predicates import AnyOf
from stlsynth.stl.robustness import check_signal, robustness_trace

__all__ = [
    "ChoicePoint",
    "Signature",
    "SignatureClusters",
    "choice_points",
    "cluster_signatures",
    "signature",
]


@dataclass(frozen=True, eq=False)
class ChoicePoint:
    """One choice point of a specification (see the module notes).

    Attributes
    ----------
    path
        Where the node is in the formula, as attribute accesses from ``spec``
        (``"spec.args[0].arg"``).
    text
        The node in the text syntax (``"group1"``, ``"G[0,5] a | G[0,5] b"``).
    options
        The formulas among which the trajectory chooses, (m,), m >= 2.
    negated
        For each option, whether it holds when the formula's robustness is negative (the
        operands of a negated conjunction, the left side of an implication), (m,).
    steps
        Boolean, (T+1,): the steps at which the specification reads the node.
    parent
        ``(p, i)``: the node lies inside option ``i`` of choice point ``p`` (an earlier one
        in the tuple :func:`choice_points` returns); ``None`` when no choice point encloses it.
    """

    path: str
    text: str
    options: tuple[Formula, ...]
    negated: tuple[bool, ...]
    steps: np.ndarray
    parent: tuple[int, int] | None


@dataclass(frozen=True, eq=False)
class Signature:
    """The signatures of a batch of ``B`` trajectories under ``P`` choice points.

    Attributes
    ----------
    points
        The choice points, (P,), parents before the points inside them.
    chosen
        ``chosen[b, p]``: the option trajectory ``b`` takes at point ``p``, ``-1`` where the
        point is inactive; int64, (B, P).
    first
        ``first[b, p]``: the step at which that option is satisfied first, ``-1`` where it is
        never satisfied or the point is inactive; int64, (B, P).
    n_steps
        ``T + 1``, the number of steps of the trajectories.
    """

    points: tuple[ChoicePoint, ...]
    chosen: np.ndarray
    first: np.ndarray
    n_steps: int

    @property
    def paths(self) -> tuple[str, ...]:
        """Each choice point's :attr:`ChoicePoint.path`, (P,)."""
        return tuple(p.path for p in self.points)

    def order(self) -> np.ndarray:
        """The order in which each trajectory satisfies its choice points.

        Returns
        -------
        numpy.ndarray
            int64, (B, P): how many of the trajectory's choice points are satisfied (first
            step ``>= 0``) strictly before point ``p``; ``-1`` where ``p`` is not satisfied.
            Two trajectories have equal rows exactly when they satisfy the same points in the
            same order (ties kept as ties).
        """
        done = self.first >= 0
        earlier = (self.first[:, None, :] < self.first[:, :, None]) & done[:, None, :]
        return np.where(done, earlier.sum(-1), -1).astype(np.int64)

    def keys(self, order: bool = False) -> np.ndarray:
        """What :func:`cluster_signatures` tells apart: ``chosen``, and with ``order`` the
        :meth:`order` beside it; int64, (B, P) or (B, 2P)."""
        return np.hstack([self.chosen, self.order()]) if order else self.chosen.copy()


@dataclass(frozen=True, eq=False)
class SignatureClusters:
    """Trajectories grouped by their signatures (:func:`cluster_signatures`).

    Attributes
    ----------
    labels
        The cluster of each trajectory, 0 the largest; int64, (B,).
    keys
        The signature (:meth:`Signature.keys`) each cluster is named after, (k, d).
    sizes
        Trajectories per cluster, decreasing; int64, (k,).
    n_distinct
        Distinct signatures before the rare ones were merged.
    """

    labels: np.ndarray
    keys: np.ndarray
    sizes: np.ndarray
    n_distinct: int


def choice_points(spec: Formula, n_steps: int) -> tuple[ChoicePoint, ...]:
    """The choice points of ``spec`` on trajectories of ``n_steps = T + 1`` steps.

    Parameters
    ----------
    spec
        The specification (its parameters may be batched).
    n_steps
        The number of steps of the trajectories; a point none of whose steps lies in
        ``0..T`` is left out.

    Returns
    -------
    tuple of ChoicePoint
        In pre-order (parents first); empty when ``spec`` makes no choice.

    Raises
    ------
    SpecError
        For a formula node of unknown type.
    """
    start = np.zeros(n_steps, dtype=bool)
    start[0] = True
    out: list[ChoicePoint] = []
    _walk(spec, "spec", start, True, None, out)
    return tuple(out)


def _options(node: Formula, positive: bool) -> tuple[tuple[Formula, bool], ...]:
    """The options of ``node`` and whether each is negated; empty where it is no choice."""
    if isinstance(node, nodes.Or) and positive:
        return tuple((a, False) for a in node.args)
    if isinstance(node, nodes.And) and not positive:
        return tuple((a, True) for a in node.args)
    if isinstance(node, nodes.Implies) and positive:
        return ((node.left, True), (node.right, False))
    if isinstance(node, AnyOf) and positive and len(node.members) >= 2:
        return tuple((m, False) for m in node.members)
    return ()


def _walk(
    node: Formula,
    path: str,
    steps: np.ndarray,
    positive: bool,
    parent: tuple[int, int] | None,
    out: list[ChoicePoint],
) -> None:
    """Append the choice points of ``node``, read at ``steps`` (T+1,), to ``out``."""
    options = _options(node, positive) if steps.any() else ()
    here = len(out)
    if options:
        steps = steps.copy()
        steps.setflags(write=False)
        opts, negated = zip(*options, strict=True)
        out.append(ChoicePoint(path, str(node), opts, negated, steps, parent))
    for k, (child, where, at, sign) in enumerate(_children(node, path, steps, positive)):
        _walk(child, where, at, sign, (here, k) if options else parent, out)


def _children(
    node: Formula, path: str, steps: np.ndarray, positive: bool
) -> Iterator[tuple[Formula, str, np.ndarray, bool]]:
    """``(child, its path, its steps, its polarity)`` for every operand of ``node``, in the
    order of the node's options where it is a choice point."""
    if isinstance(node, nodes.Predicate):
        return
    if isinstance(node, nodes.Not):
        yield node.arg, f"{path}.arg", steps, not positive
    elif isinstance(node, nodes.NaryOperator):
        for i, a in enumerate(node.args):
            yield a, f"{path}.args[{i}]", steps, positive
    elif isinstance(node, nodes.Implies):
        yield node.left, f"{path}.left", steps, not positive
        yield node.right, f"{path}.right", steps, positive
    elif isinstance(node, nodes.TemporalOperator):
        yield node.arg, f"{path}.arg", _dilate(steps, node.interval, 0), positive
    elif isinstance(node, nodes.Until):
        yield node.left, f"{path}.left", _dilate(steps, node.interval, None), positive
        yield node.right, f"{path}.right", _dilate(steps, node.interval, 0), positive
    else:
        raise SpecError(f"unknown formula node {type(node).__name__}")


def _dilate(steps: np.ndarray, interval: Interval, start: int | None) -> np.ndarray:
    """The steps ``s + [a, b]`` (cut at the last step) for every step ``s`` of ``steps``;
    with ``start = None``, ``s + [0, b]``."""
    last = len(steps) - 1
    out = np.zeros_like(steps)
    for s in np.flatnonzero(steps):
        a, b = interval.window(last - int(s))
        out[s + (a if start is not None else 0) : s + b + 1] = True
    return out


def signature(spec: Formula, X: Any) -> Signature:
    """The signature of each trajectory under ``spec`` (see the module notes).

    Parameters
    ----------
    spec
        The specification, its parameters shared or batched (one row per trajectory).
    X
        Trajectories, (B, T+1, n_x), with ``T >= spec.min_horizon``.

    Returns
    -------
    Signature
        With the choice points of ``spec`` (none: ``chosen`` and ``first`` of shape (B, 0)).

    Raises
    ------
    SignalError
        A bad or too short signal, or a predicate parameter that does not fit the batch.
    """
    signal = check_signal(X, spec)
    check_length(spec, signal.shape[1])
    points = choice_points(spec, signal.shape[1])
    batch = signal.shape[0]
    chosen = np.full((batch, len(points)), -1, dtype=np.int64)
    first = np.full((batch, len(points)), -1, dtype=np.int64)
    with torch.no_grad():
        for p, point in enumerate(points):
            take, when = _choose(point, signal)
            active = np.ones(batch, dtype=bool)
            if point.parent is not None:
                active = chosen[:, point.parent[0]] == point.parent[1]
            chosen[:, p] = np.where(active, take, -1)
            first[:, p] = np.where(active, when, -1)
    return Signature(points, chosen, first, int(signal.shape[1]))


def _choose(point: ChoicePoint, signal: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The option each trajectory takes at ``point`` and its first step: two (B,) arrays."""
    never = len(point.steps)
    firsts, peaks = [], []
    for option, negated in zip(point.options, point.negated, strict=True):
        witness, negated, steps = _witness(option, negated, point.steps)
        trace = robustness_trace(witness, signal).double().cpu().numpy()
        values = (-trace if negated else trace)[:, steps]  # (B, S)
        held = values > 0
        firsts.append(np.where(held.any(-1), steps[held.argmax(-1)], never))
        peaks.append(values.max(-1))
    first, peak = np.stack(firsts, 1), np.stack(peaks, 1)  # (B, m)
    earliest = first.min(1)
    take = np.where(first == earliest[:, None], peak, -np.inf).argmax(1)
    return take, np.where(earliest < never, earliest, -1)


def _witness(option: Formula, negated: bool, steps: np.ndarray) -> tuple[Formula, bool, np.ndarray]:
    """``(formula, negated, steps)``: the option with its leading eventualities peeled off
    (``F[a,b] psi``, and ``!G[a,b] psi``, which is ``F[a,b] !psi``), so that its first step
    is the step at which ``psi`` holds, not the step of the ``F`` that reads it; ``steps``
    (S,) the indices at which it is read. Its peak and whether it holds at all are those of
    the option itself: the max over a window of ``psi`` is ``F``'s robustness."""
    while True:
        if isinstance(option, nodes.Not):
            option, negated = option.arg, not negated
        elif isinstance(option, nodes.Always if negated else nodes.Eventually):
            steps, option = _dilate(steps, option.interval, 0), option.arg
        else:
            return option, negated, np.flatnonzero(steps)


def cluster_signatures(
    sig: Signature, min_share: float = 0.02, order: bool = False
) -> SignatureClusters:
    """Group trajectories by their signatures: one cluster per frequent signature.

    Each distinct row of ``sig.keys(order)`` is a signature. One whose share of the
    trajectories is at least ``min_share`` is *frequent* and names a cluster (where none is,
    the most common one does); every other, rarer one joins the frequent signature nearest
    to it: the fewest choice points with another option (Hamming distance over ``chosen``),
    then the smallest sum over the choice points of the distance between the mean first
    steps of their trajectories (a step of ``-1`` counted as ``T + 1``), then the larger
    cluster, then the first in lexicographic order. So the number of clusters is the
    number of frequent signatures, at most ``1 / min_share``, and follows the task's modes
    rather than a preset bound. Clusters are numbered by decreasing size, equal sizes in
    lexicographic order of their signatures.

    Parameters
    ----------
    sig
        The trajectories' signatures, B of them.
    min_share
        In ``[0, 1]``: the smallest share of the trajectories a signature of its own cluster
        has (0: every distinct signature is a cluster).
    order
        Whether the order in which the choice points are satisfied (:meth:`Signature.order`)
        tells signatures apart too.

    Returns
    -------
    SignatureClusters

    Raises
    ------
    ConfigError
        For ``min_share`` outside ``[0, 1]``.
    """
    if not 0.0 <= min_share <= 1.0:
        raise ConfigError(f"min_share must lie in [0, 1], got {min_share}")
    keys = sig.keys(order)
    batch, width = keys.shape[0], sig.chosen.shape[1]
    uniq, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    frequent = counts / batch >= min_share
    frequent[np.argmax(counts)] = True
    steps = np.where(sig.first >= 0, sig.first, sig.n_steps).astype(np.float64)
    mean_first = np.zeros((len(uniq), width))
    np.add.at(mean_first, inverse, steps)
    mean_first /= counts[:, None]
    target = _nearest(uniq[:, :width], mean_first, counts, frequent)
    sizes = np.bincount(target[inverse], minlength=len(uniq))
    named = np.flatnonzero(frequent)
    named = named[np.argsort(-sizes[named], kind="stable")]
    number = np.full(len(uniq), -1, dtype=np.int64)
    number[named] = np.arange(len(named))
    labels = number[target[inverse]]
    return SignatureClusters(labels, uniq[named], sizes[named].astype(np.int64), len(uniq))


def _nearest(
    chosen: np.ndarray, mean_first: np.ndarray, counts: np.ndarray, frequent: np.ndarray
) -> np.ndarray:
    """For each distinct signature (u,), the frequent one it joins (itself if frequent)."""
    named = np.flatnonzero(frequent)
    hamming = (chosen[:, None, :] != chosen[None, named, :]).sum(-1)  # (u, f)
    distance = np.abs(mean_first[:, None, :] - mean_first[None, named, :]).sum(-1)
    # lexsort sorts by its last key first: Hamming, then distance, larger count, index.
    target = np.empty(len(chosen), dtype=np.int64)
    for u in range(len(chosen)):
        best = np.lexsort((named, -counts[named], distance[u], hamming[u]))[0]
        target[u] = u if frequent[u] else named[best]
    return target
