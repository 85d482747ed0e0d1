"""Proofs that an instance of a task is infeasible: at some step at which the specification
forbids an obstacle, every position the system can reach lies inside it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from stlsynth.scenarios.shapes import inside
from stlsynth.stl import Always, And, AnyOf, Formula, Not, Or, Predicate
from stlsynth.systems import System

if TYPE_CHECKING:
    from stlsynth.scenarios.task import Task

__all__ = ["forbidden_windows", "proven_infeasible", "trapped"]

_MARGIN = 1e-9  # relative rounding between a reachable position and the hull that holds it


def forbidden_windows(formula: Formula) -> dict[str, list[tuple[int, int]]]:
    """The steps at which the specification forbids each named predicate: the windows
    ``[a, b]`` of its top-level conjuncts ``G[a,b] !P`` (``P`` a predicate, an
    :class:`~stlsynth.stl.AnyOf` of predicates, or a disjunction of them), by name of
    each predicate so forbidden. Entering one in its window violates the specification."""
    conjuncts = formula.args if isinstance(formula, And) else (formula,)
    windows: dict[str, list[tuple[int, int]]] = {}
    for c in conjuncts:
        if not (isinstance(c, Always) and isinstance(c.arg, Not)):
            continue
        inner = c.arg.arg
        parts = inner.args if isinstance(inner, Or) else (inner,)
        names: list[str] = []
        for part in parts:
            leaves = part.members if isinstance(part, AnyOf) else (part,)
            if not all(isinstance(p, Predicate) and p.name for p in leaves):
                names = []
                break
            names += [str(p.name) for p in leaves]
        end = c.interval.end if c.interval.end is not None else 10**9
        for name in names:
            windows.setdefault(name, []).append((c.interval.start, end))
    return windows


def trapped(task: Task, x0: np.ndarray, rows: np.ndarray) -> bool:
    """Whether, at some step the specification forbids an obstacle, every position the
    system can reach from ``x0`` (n_x,) lies inside it (objects ``rows`` (N_rows, W))."""
    layout, system = task.layout, task.system
    env, windows = task.environment(), layout.windows
    obstacles = [(n, s, env.rows(n)) for n, s in layout.samplers.items() if s.obstacle]
    if not obstacles or type(system).position_hulls is System.position_hulls:
        return False  # nothing to trap in, or no bound on the reachable positions
    steps = min(8, task.horizon)
    path = system.constant_control_positions(x0, steps)
    margin = _MARGIN * (1 + np.abs(x0).max()) * (1 + steps) ** 2
    # The obstacles forbidden at step k that hold the reachable path[k - 1] (with a
    # margin for rounding): only they can hold the whole hull, which costs far more.
    suspects = {
        k: [
            (sampler, obj)
            for name, sampler, rws in obstacles
            for i, obj in enumerate(rows[rws])
            if any(a <= k <= b for a, b in windows[f"{name}{i + 1}"])
            and inside(path[k - 1 : k], sampler.kind, obj, sampler.dim, margin)
        ]
        for k in range(1, steps + 1)
    }
    if not any(suspects.values()):
        return False
    for k, points in enumerate(system.position_hulls(x0, steps), 1):
        if any(inside(points, s.kind, obj, s.dim) for s, obj in suspects[k]):
            return True
    return False


def proven_infeasible(task: Task, x0: np.ndarray, params: np.ndarray) -> np.ndarray | None:
    """Which instances (initial states (B, n_x), objects (B, N_rows, W)) are proven
    infeasible by :func:`trapped`, (B,) bool; ``None`` without obstacle sets, or for a
    system that bounds no reachable positions: nothing to prove."""
    if not any(s.obstacle for s in task.layout.samplers.values()):
        return None
    x0, params = np.asarray(x0, float), np.asarray(params, float)
    if len(x0) and not task.system.position_hulls(x0[0], 1):
        return None  # the system bounds no reachable positions: nothing to prove
    return np.array([trapped(task, x, p) for x, p in zip(x0, params)], dtype=bool)
