"""Drawing a task's instances: an initial state and each object set in order, by rejection
sampling, each object until it keeps its gaps."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from stlsynth.data import Instances
from stlsynth.errors import ConfigError
from stlsynth.scenarios.feasibility import trapped
from stlsynth.scenarios.object_sampler import ObjectSampler
from stlsynth.scenarios.shapes import signed_distance, touches

if TYPE_CHECKING:
    from stlsynth.scenarios.task import Task
    from stlsynth.scenarios.task_schema import TaskLayout

__all__ = ["sample"]

_PLURAL = {"box": "boxes", "disc": "discs", "point": "points"}


def sample(task: Task, n: int, rng: np.random.Generator) -> Instances:
    """Draw ``n`` instances of ``task`` by rejection sampling.

    Per instance: the initial state, then each object set in order, each object until
    it keeps its gaps (from its own set, from what ``clear_of`` names, from the initial
    position), a set of ``order = "nearest"`` sorted by the signed distance from the
    initial position to each object's shape (the nearest first, a stable sort); then, with
    ``reject_infeasible``, a proven-infeasible draw starts over.

    Returns
    -------
    Instances
        ``x0`` (n, n_x), ``params`` (n, N_rows, W) and indices ``0..n-1``.

    Raises
    ------
    ConfigError
        When ``n <= 0`` or the objects cannot be placed within ``max_tries`` draws
        (naming the set).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ConfigError(f"n must be an integer > 0, got {n!r}")
    x0 = np.empty((n, task.system.n_x))
    params = np.zeros((n, *task.params_shape()))
    for i in range(n):
        x0[i], params[i] = _sample_one(task, rng)
    return Instances(x0, params, np.arange(n, dtype=np.int64))


def _sample_one(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One instance: the initial state (n_x,) and the objects (N_rows, W)."""
    layout = task.layout
    low, high = layout.low, layout.high
    drawn = [j for j in range(len(low)) if low[j] < high[j]]
    budget = [task.max_tries]  # object draws, over every attempt of this instance
    for _ in range(task.max_tries):
        x = low.copy()
        for j in drawn:
            x[j] = rng.uniform(low[j], high[j])
        placed: dict[str, list[np.ndarray]] = {}
        for name, sampler in layout.samplers.items():
            placed[name] = _place(task, name, sampler, x, placed, rng, budget)
        rows = _pack(task.params_shape(), placed)
        if task.reject_infeasible and trapped(task, x, rows):
            continue
        return x, rows
    raise ConfigError(
        f"scenario: could not draw an instance within max_tries={task.max_tries} "
        "initial states (every draw proven infeasible)"
    )


def _place(
    task: Task,
    name: str,
    sampler: ObjectSampler,
    x: np.ndarray,
    placed: dict[str, list[np.ndarray]],
    rng: np.random.Generator,
    budget: list[int],
) -> list[np.ndarray]:
    """The objects of one set for the initial state ``x``, drawn from the budget."""
    d = sampler.dim
    start = x[list(task.system.position_dims)]
    members: list[np.ndarray] = []
    wanted = sampler.number(rng)
    while len(members) < wanted and budget[0] > 0:
        budget[0] -= 1
        obj = sampler.draw(rng)
        if sampler.kind == "box":
            too_close = signed_distance(start, "box", obj, d) < sampler.start_clearance
        else:
            r = obj[d] if sampler.kind == "disc" else 0.0
            too_close = np.linalg.norm(start - obj[:d]) < r + sampler.start_clearance
        if too_close or _blocked(task.layout, sampler, obj, members, placed):
            continue
        members.append(obj)
    if len(members) < wanted:
        raise ConfigError(
            f"scenario.objects.{name}: could not place {wanted} {_PLURAL[sampler.kind]} "
            f"within max_tries={task.max_tries} draws (keeping their gaps from each other, "
            f"{', '.join(sampler.clear_of) or 'nothing else'} and the initial position)"
        )
    if sampler.order == "nearest":
        members.sort(key=lambda m: signed_distance(start, sampler.kind, m, d))
    return members + members[:1] * (sampler.rows - wanted)


def _blocked(
    layout: TaskLayout,
    sampler: ObjectSampler,
    obj: np.ndarray,
    members: list[np.ndarray],
    placed: dict[str, list[np.ndarray]],
) -> bool:
    """Whether ``obj`` comes within the gap of its set or of what ``clear_of`` names."""
    d, gap, kind = sampler.dim, sampler.gap, sampler.kind
    for other in sampler.clear_of:
        if other in layout.regions:
            rkind, arr = layout.regions[other]
            if touches(kind, obj, rkind, arr, d, gap):
                return True
        else:
            okind = layout.samplers[other].kind
            if any(touches(kind, obj, okind, m, d, gap) for m in placed[other]):
                return True
    if sampler.overlap:
        return False
    return any(touches(kind, obj, kind, m, d, gap) for m in members)


def _pack(shape: tuple[int, int], placed: dict[str, list[np.ndarray]]) -> np.ndarray:
    """The parameter rows ``shape`` (N_rows, W) of every set's objects, in order."""
    rows = np.zeros(shape)
    r = 0
    for members in placed.values():
        for m in members:
            rows[r, : len(m)] = m
            r += 1
    return rows
