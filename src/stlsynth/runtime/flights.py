"""Episodes flown step by step: a policy through :class:`~stlsynth.runtime.Runtime`, or a
plan fixed in advance, in the world that noise and moving obstacles make."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.errors import SignalError
from stlsynth.models import Policy
from stlsynth.runtime.loop import Backup, Runtime, Switch
from stlsynth.runtime.world import ControlNoise, MovingObstacles, ProcessNoise
from stlsynth.scenarios import Scenario
from stlsynth.stl import OnlineMonitor
from stlsynth.trajopt.shrinking import ShrinkingHorizon

__all__ = ["Flights", "fly", "fly_open_loop"]


@dataclass(frozen=True)
class Flights:
    """Episodes flown step by step.

    Attributes
    ----------
    X, U
        States (N, T+1, n_x) and controls (N, T, n_u).
    switches
        Backup switches per episode (N,).
    step_seconds
        The wall time of each control (N, T).
    intervals
        The monitor's robustness interval ``(lo, hi)`` once each state is seen
        (N, T+1, 2); at ``T`` both are the robustness of the whole trajectory.
    switched
        Whether the backup switched controller at each step (N, T).
    """

    X: np.ndarray
    U: np.ndarray
    switches: np.ndarray
    step_seconds: np.ndarray
    intervals: np.ndarray
    switched: np.ndarray


def fly(
    policy: Policy,
    scenario: Scenario,
    instances: Instances,
    *,
    backup: Backup | None = None,
    noise: ProcessNoise | None = None,
    moving: MovingObstacles | None = None,
    control_noise: ControlNoise | None = None,
    solver: ShrinkingHorizon | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Flights:
    """Fly ``policy`` through a :class:`Runtime` on every instance, the plant being the
    scenario's system (plus ``noise`` on the state and ``control_noise`` on the controls,
    if given), one control step at a time, in a world whose obstacles move as ``moving``
    says (if given). ``solver``: the backup's
    shrinking-horizon solver, shared by every instance (built here when needed);
    ``progress(done, total)`` is called after each episode."""
    if noise is not None and len(noise.std) not in (0, scenario.system.n_x):
        raise SignalError(
            f"noise.std must have {scenario.system.n_x} entries (one per state component), "
            f"got {len(noise.std)}"
        )
    if solver is None and backup is not None and backup.solve_seconds > 0:
        solver = ShrinkingHorizon(scenario, backup.solve_seconds)
    world = _World(scenario, instances, noise, moving, control_noise)

    def runtime(i: int) -> Runtime:
        x0, params = instances.x0[i], instances.params[i]
        return Runtime(policy, scenario, params, x0, backup=backup, solver=solver)

    return _flights(runtime, world, progress)


def fly_open_loop(
    controls: Any,
    scenario: Scenario,
    instances: Instances,
    *,
    noise: ProcessNoise | None = None,
    moving: MovingObstacles | None = None,
    control_noise: ControlNoise | None = None,
) -> Flights:
    """Apply ``controls`` (N, T, n_u), fixed in advance (a plan made for the undisturbed
    world), to every instance of the world that ``noise``, ``moving`` and
    ``control_noise`` make, with the monitor of :class:`Runtime` judging each step."""
    controls = np.asarray(controls)
    world = _World(scenario, instances, noise, moving, control_noise)
    return _flights(lambda i: _OpenLoop(scenario, instances.params[i], controls[i]), world)


def _flights(
    runtime: Callable[[int], Runtime | _OpenLoop],
    world: _World,
    progress: Callable[[int, int], None] | None = None,
) -> Flights:
    """Every instance of ``world`` flown by ``runtime(i)``, ``progress`` told after each."""
    n, episodes = len(world.instances.x0), []
    for i in range(n):
        episodes.append(_episode(runtime(i), world, i))
        if progress is not None:
            progress(i + 1, n)
    return Flights(*(np.stack([e[j] for e in episodes]) for j in range(6)))


class _OpenLoop:
    """Controls fixed in advance, run as :func:`_episode` runs a :class:`Runtime`."""

    def __init__(self, scenario: Scenario, environment: Any, controls: np.ndarray):
        self.scenario, self._controls = scenario, controls
        self.monitor = OnlineMonitor(
            scenario.spec(np.asarray(environment)[None]), len(controls) + 1
        )
        self.switches: list[Switch] = []
        self.step_seconds: list[float] = []

    def step(self, x: Any, environment: Any = None) -> np.ndarray:
        start, k = time.perf_counter(), len(self.step_seconds)
        self._see(x, environment)
        self.step_seconds.append(time.perf_counter() - start)
        return self._controls[k]

    def finish(self, x: Any, environment: Any = None) -> None:
        self._see(x, environment)

    def _see(self, x: Any, environment: Any) -> None:
        spec = None if environment is None else self.scenario.spec(np.asarray(environment)[None])
        self.monitor.update(np.asarray(x, dtype=np.float64)[None], spec)


@dataclass(frozen=True)
class _World:
    """The plant and its environment: the scenario's model, process noise and moving
    obstacles."""

    scenario: Scenario
    instances: Instances
    noise: ProcessNoise | None
    moving: MovingObstacles | None
    control_noise: ControlNoise | None = None

    def control_disturbances(self, i: int) -> np.ndarray | None:
        noise, T = self.control_noise, self.scenario.horizon
        if noise is None or not noise.fraction:
            return None
        return noise.draw(self.scenario.system, self.instances.index[i], T)

    def disturbances(self, i: int) -> np.ndarray | None:
        noise, T = self.noise, self.scenario.horizon
        return None if noise is None or not noise.std else noise.draw(self.instances.index[i], T)

    def environments(self, i: int) -> np.ndarray | None:
        if self.moving is None or self.moving.speed == 0:
            return None
        return self.moving.environments(
            self.scenario, self.instances.params[i], self.instances.index[i]
        )


def _episode(runtime: Runtime | _OpenLoop, world: _World, i: int) -> tuple:
    """One instance: states, controls, switches, step seconds, intervals, switch steps."""
    horizon, system = world.scenario.horizon, world.scenario.system
    w, envs = world.disturbances(i), world.environments(i)
    wu = world.control_disturbances(i)
    lo, hi = (torch.as_tensor(system.u_min), torch.as_tensor(system.u_max))
    x = torch.as_tensor(world.instances.x0[i], dtype=torch.float32)[None]
    xs, us, bounds = [x], [], []
    for k in range(horizon):
        moved = envs is not None and k >= 1 and not np.array_equal(envs[k], envs[k - 1])
        u = torch.as_tensor(runtime.step(x[0].numpy(), envs[k] if moved else None))[None]
        bounds.append(_interval(runtime.monitor))
        applied = u if wu is None else u + torch.as_tensor(wu[k], dtype=u.dtype)[None]
        applied = torch.maximum(torch.minimum(applied, hi.to(u)), lo.to(u))
        with torch.no_grad():
            x = system.step(x, applied)
        if w is not None:
            x = x + torch.as_tensor(w[k], dtype=x.dtype)[None]
        xs.append(x)
        us.append(u)
    runtime.finish(x[0].numpy(), None if envs is None else envs[horizon])
    bounds.append(_interval(runtime.monitor))
    X, U = torch.cat(xs).numpy(), torch.cat(us).numpy()
    switched = np.zeros(horizon, dtype=bool)
    switched[[s.step for s in runtime.switches]] = True
    seconds = np.asarray(runtime.step_seconds)
    return X, U, len(runtime.switches), seconds, np.array(bounds), switched


def _interval(monitor: OnlineMonitor) -> tuple[float, float]:
    lo, hi = monitor.interval()
    return float(lo[0]), float(hi[0])
