"""The world a policy is flown in beyond the scenario's model: process noise, an imprecise
actuator, and obstacles that move."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from stlsynth.errors import SignalError
from stlsynth.scenarios import Scenario
from stlsynth.seeding import instance_rng
from stlsynth.validation import at_least, at_most, check_fields, each, option, seed_option

__all__ = ["ControlNoise", "MovingObstacles", "ProcessNoise"]


@dataclass(frozen=True)
class ProcessNoise:
    """A disturbed plant: ``x_{k+1} = f(x_k, u_k) + w_k``, ``w_k ~ N(0, diag(std**2))``.

    The noise of instance ``i`` is drawn from ``instance_rng(seed, "noise", i)``, so two
    policies flown on the same instances meet the same disturbances.

    Parameters
    ----------
    std
        Standard deviation per state component (n_x,).
    seed
        Seed of the noise.
    """

    std: tuple[float, ...] = option((), each(at_least(0), at_most(1e6)))
    seed: int = seed_option()

    def __post_init__(self) -> None:
        check_fields(self, "noise")

    def draw(self, instance: int, horizon: int) -> np.ndarray:
        """The disturbances (horizon, n_x) of instance number ``instance``."""
        rng = instance_rng(self.seed, "noise", int(instance))
        return rng.normal(0.0, 1.0, (horizon, len(self.std))) * np.asarray(self.std)


@dataclass(frozen=True)
class ControlNoise:
    """An imprecise actuator: the plant receives ``u_k + w_k``, kept inside the control
    bounds, with ``w_k ~ N(0, (fraction * (u_max - u_min))**2)`` per control component.

    The noise of instance ``i`` is drawn from ``instance_rng(seed, "control-noise", i)``.

    Parameters
    ----------
    fraction
        Standard deviation as a fraction of each control's range.
    seed
        Seed of the noise.
    """

    fraction: float = option(0.0, at_least(0), at_most(1e6))
    seed: int = seed_option()

    def __post_init__(self) -> None:
        check_fields(self, "control_noise")

    def draw(self, system: Any, instance: int, horizon: int) -> np.ndarray:
        """The disturbances (horizon, n_u) of instance number ``instance`` of ``system``."""
        lo, hi = np.asarray(system.u_min, float), np.asarray(system.u_max, float)
        rng = instance_rng(self.seed, "control-noise", int(instance))
        return rng.normal(0.0, 1.0, (horizon, len(lo))) * self.fraction * (hi - lo)


@dataclass(frozen=True)
class MovingObstacles:
    """A world that changes: from step ``start`` on, every object of the disc and box sets
    of the scenario's environment (or of the sets named in ``sets``) drifts in a straight
    line, ``speed`` per step, in a direction drawn per instance from
    ``instance_rng(seed, "moving", i)``.

    Parameters
    ----------
    speed
        Distance per step.
    start
        The first step at which the objects have moved.
    sets
        The object sets that move; empty: every disc and box set.
    seed
        Seed of the directions.
    """

    speed: float = option(0.0, at_least(0), at_most(1e6))
    start: int = option(1, at_least(1))
    sets: tuple[str, ...] = ()
    seed: int = seed_option()

    def __post_init__(self) -> None:
        check_fields(self, "moving")

    def environments(self, scenario: Scenario, params: Any, instance: int) -> np.ndarray:
        """The environment (T+1, N_rows, width) at every step of instance number
        ``instance`` whose environment at the start is ``params`` (N_rows, width)."""
        params = np.asarray(params, dtype=np.float64)
        schema, T = scenario.environment(), scenario.horizon
        moving = [
            s
            for s in schema.sets
            if s.name in self.sets or (not self.sets and s.kind in ("disc", "box"))
        ]
        unknown = set(self.sets) - {s.name for s in schema.sets}
        if unknown:
            raise SignalError(f"moving.sets names no object set of the scenario: {sorted(unknown)}")
        rng = instance_rng(self.seed, "moving", int(instance))
        steps = np.maximum(np.arange(T + 1) - self.start + 1, 0)[:, None, None]
        velocity = np.zeros(params.shape)
        for objects in moving:
            rows, d = schema.rows(objects.name), objects.dim
            direction = rng.normal(size=(objects.count, d))
            direction *= self.speed / np.maximum(
                np.linalg.norm(direction, axis=1, keepdims=True), 1e-12
            )
            columns = [slice(0, d)] + ([slice(d, 2 * d)] if objects.kind == "box" else [])
            for cols in columns:
                velocity[rows, cols] = direction
        return params[None] + steps * velocity[None]
