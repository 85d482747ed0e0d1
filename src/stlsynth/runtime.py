"""A policy in a control loop: one control per call, a live STL monitor, and a backup.

::

    ctl = Runtime(policy, scenario, environment, x0, backup=Backup())
    for k in range(scenario.horizon):
        u = ctl.step(x)              # the state measured now -> the control to apply
        x = plant(x, u)
        ctl.monitor.verdict()        # "satisfied" / "violated" / "undecided" so far
    ctl.finish(x)                    # the last state, for the monitor

Without a backup the controls are those of the batched closed-loop rollout
(:func:`stlsynth.models.rollout`) fed the same states. With one, the runtime predicts, on
the scenario's model, the active controller from the current state to the end of the
horizon, and judges the prediction by the monitor (the states so far, then the
prediction). While the measured states follow the prediction it is not made again. When
the prediction's robustness is at most ``Backup.margin`` the runtime predicts every
controller of the policy and switches at this step to the most robust, if that one is more
robust. If none passes the margin and ``Backup.solve_seconds`` is positive, it solves the
rest of the horizon with IPOPT (:class:`~stlsynth.trajopt.shrinking.ShrinkingHorizon`)
from the next step on, until a plan passes, warm-started from the best prediction, and
flies that plan if it predicts better. A controller switched to is first run over the
states measured so far, so it continues from the recurrent state of the trajectory
actually flown.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stlsynth.data import Instances, instance_rng
from stlsynth.errors import SignalError
from stlsynth.models import ClassifierSwitch, Controller, Policy, SimulateSelect, SinglePolicy
from stlsynth.scenarios import Scenario
from stlsynth.stl import OnlineMonitor
from stlsynth.trajopt.shrinking import ShrinkingHorizon
from stlsynth.validation import at_least, at_most, between, check_fields, each, option, seed_option

__all__ = [
    "SOLVER",
    "Backup",
    "ControlNoise",
    "Flights",
    "MovingObstacles",
    "OnnxRuntime",
    "ProcessNoise",
    "Runtime",
    "Switch",
    "fly",
    "fly_open_loop",
]

SOLVER = -1
"""The index that :class:`Switch` gives the shrinking-horizon solver's plan."""


@dataclass(frozen=True)
class Backup:
    """When and how the runtime switches controllers.

    Parameters
    ----------
    margin
        Switch when the active controller's predicted robustness is at most this.
    tolerance
        Predict again when a measured state leaves the prediction by more than this
        (the largest component difference, relative to ``1 + |predicted|``).
    solve_seconds
        The wall-time limit of the shrinking-horizon solve at a step where no controller
        passes the margin; 0: no solve.
    """

    margin: float = option(0.0, between(-1e6, 1e6))
    tolerance: float = option(1e-5, at_least(0), at_most(1e6))
    solve_seconds: float = option(0.0, at_least(0), at_most(1e6))

    def __post_init__(self) -> None:
        check_fields(self, "backup")


@dataclass(frozen=True)
class Switch:
    """A switch at ``step`` from ``old`` to ``new`` (controller indices, or :data:`SOLVER`
    for the shrinking-horizon plan), whose predicted robustnesses were ``old_prediction``
    and ``new_prediction``."""

    step: int
    old: int
    new: int
    old_prediction: float
    new_prediction: float


@dataclass(frozen=True)
class _Prediction:
    """What ``source`` flies from step ``start`` on the model: the controls from the
    current state (T - start, n_u), the states after them (T - start, n_x), and the
    robustness of the states so far followed by these."""

    source: int
    start: int
    controls: Tensor
    states: Tensor
    robustness: float

    def follows(self, state: Tensor, step: int, tolerance: float) -> bool:
        """Whether ``state`` (1, n_x), measured at ``step``, is the predicted one."""
        j = step - self.start - 1
        if not 0 <= j < len(self.states):
            return False
        expected = self.states[j]
        return bool(((state[0] - expected).abs() <= tolerance * (1 + expected.abs())).all())


class Runtime:
    """One instance of a policy, run step by step.

    Parameters
    ----------
    policy
        A :class:`~stlsynth.models.SinglePolicy`, :class:`~stlsynth.models.ClassifierSwitch`
        or :class:`~stlsynth.models.SimulateSelect` (which simulates from ``x0`` to choose).
    scenario
        Gives the system (the model the backup simulates), the horizon and the
        specification of ``environment``.
    environment
        The instance's parameters (N_rows, width).
    x0
        The initial state (n_x,).
    backup
        ``None``: never switch; else when to (:class:`Backup`).
    solver
        The shrinking-horizon solver of a backup with ``solve_seconds``; built here when not
        given (share one between the runtimes of a scenario: building it takes seconds).

    Attributes
    ----------
    monitor
        The :class:`~stlsynth.stl.OnlineMonitor` of the specification over the states given
        to :meth:`step` so far.
    active
        The index of the controller in use, or :data:`SOLVER`.
    switches
        Every :class:`Switch` so far.
    step_seconds
        The wall time of each call of :meth:`step`.
    """

    def __init__(
        self,
        policy: Policy,
        scenario: Scenario,
        environment: Any,
        x0: Any,
        *,
        backup: Backup | None = None,
        solver: ShrinkingHorizon | None = None,
    ):
        self.controllers = _controllers(policy)
        like = next(self.controllers[0].parameters())
        self._params = torch.as_tensor(np.asarray(environment), dtype=like.dtype)[None]
        x0 = torch.as_tensor(np.asarray(x0), dtype=like.dtype)[None]
        if self._params.ndim != 3 or x0.shape[1] != scenario.system.n_x:
            raise SignalError(
                f"environment must be (N_rows, width) and x0 ({scenario.system.n_x},), got "
                f"{tuple(self._params.shape[1:])} and {tuple(x0.shape[1:])}"
            )
        self.scenario, self.backup = scenario, backup
        self.spec = scenario.spec(self._params)
        self.monitor = OnlineMonitor(self.spec, scenario.horizon + 1)
        with torch.no_grad():
            self.active = _initial_choice(policy, scenario, x0, self._params, self.spec)
        self._x0 = x0
        self._recurrent: dict[int, tuple[int, tuple[Tensor, ...]]] = {}  # steps seen, state
        self._visited: list[Tensor] = []
        self._applied: list[Tensor] = []
        self._prediction: _Prediction | None = None  # the active source's, judged
        self._plan: _Prediction | None = None  # the solver's plan flown (active == SOLVER)
        if solver is None and backup is not None and backup.solve_seconds > 0:
            solver = ShrinkingHorizon(scenario, backup.solve_seconds)
        self._solver = solver if backup is not None and backup.solve_seconds > 0 else None
        self.switches: list[Switch] = []
        self.step_seconds: list[float] = []

    @property
    def steps(self) -> int:
        """Controls given so far."""
        return len(self._visited)

    @torch.inference_mode()  # no autograd: faster than no_grad for one-row steps
    def step(self, x: Any, environment: Any = None) -> np.ndarray:
        """The control (n_u,) for the measured state ``x`` (n_x,) at the next step.

        ``environment`` (N_rows, width), if given, is the world as it is from this step on
        (obstacles that moved or appeared): the controllers see it, and the monitor judges
        this step and the next ones by it.
        """
        start = time.perf_counter()
        if self.steps >= self.scenario.horizon:
            raise SignalError(f"the horizon of {self.scenario.horizon} steps is over")
        state = _measured(x, self.scenario.system.n_x, self.steps, self._params.dtype)
        if environment is not None:
            self._move_to(environment)
        self._visited.append(state)
        self.monitor.update(state.numpy(), self.spec if environment is not None else None)
        if self.backup is not None:
            self._guard(state)
        if self.active == SOLVER:
            u = self._plan.controls[self.steps - 1 - self._plan.start][None]
        else:
            u = self._control(self.active, state)
        self._applied.append(u)
        self.step_seconds.append(time.perf_counter() - start)
        return u[0].numpy()

    def finish(self, x: Any, environment: Any = None) -> None:
        """Give the monitor the last state (n_x,), the one after the last control, and the
        world then (``environment``, as in :meth:`step`)."""
        if self.steps != self.scenario.horizon:
            raise SignalError(
                f"the last state comes after {self.scenario.horizon} controls, not {self.steps}"
            )
        state = _measured(x, self.scenario.system.n_x, self.steps, self._params.dtype)
        if environment is not None:
            self._move_to(environment)
        self.monitor.update(state.numpy(), self.spec if environment is not None else None)

    def _move_to(self, environment: Any) -> None:
        params = torch.as_tensor(np.asarray(environment), dtype=self._params.dtype)[None]
        if params.shape != self._params.shape:
            raise SignalError(
                f"environment must be {tuple(self._params.shape[1:])} as at the start, "
                f"got {tuple(params.shape[1:])}"
            )
        self._params, self.spec = params, self.scenario.spec(params)
        self._prediction = None  # made for the old world

    def _guard(self, state: Tensor) -> None:
        """Judge the active source's prediction and switch if it fails the margin."""
        backup, k, plan = self.backup, self.steps - 1, self._prediction
        if plan is not None and plan.follows(state, k, backup.tolerance):
            if plan.robustness > backup.margin or self._solver is None:
                return
            candidates = [self._predict(plan.source, state)]
        else:
            candidates = [self._predict(self.active, state)]
            if candidates[0].robustness <= backup.margin:
                others = [i for i in range(len(self.controllers)) if i != self.active]
                candidates += [self._predict(i, state) for i in others]
        best = max(candidates, key=lambda c: c.robustness)
        # After predicting every controller the solve waits for the next step (the best
        # controller flies this one), so that no step pays for both.
        searched = len(candidates) > 1
        if best.robustness <= backup.margin and self._solver is not None and not searched:
            solved = self._solve(best, state)
            best = solved if solved.robustness > best.robustness else best
        if best.source != self.active and best.robustness > candidates[0].robustness:
            switch = Switch(k, self.active, best.source, candidates[0].robustness, best.robustness)
            self.switches.append(switch)
            self.active = best.source
        self._prediction = best if best.source == self.active else candidates[0]
        if self._prediction.source == SOLVER:
            self._plan = self._prediction

    def _predict(self, source: int, state: Tensor) -> _Prediction:
        """``source`` flown on the model from ``state``, the current one, to the horizon."""
        k, system = self.steps - 1, self.scenario.system
        if source == SOLVER:
            return self._replay(self._plan.controls[k - self._plan.start :], state)
        controller = self.controllers[source]
        recurrent = self._caught_up(source, k)
        x, us, xs = state, [], []
        for _ in range(self.scenario.horizon - k):
            u, recurrent = controller.step(x, self._params, recurrent)
            x = system.step(x, u)
            us.append(u)
            xs.append(x)
        states = torch.cat(xs)
        rho = float(self.monitor.completed(states.numpy()[None])[0])
        return _Prediction(source, k, torch.cat(us), states, rho)

    def _replay(self, controls: Tensor, state: Tensor) -> _Prediction:
        """Open-loop ``controls`` (T - k, n_u) from ``state`` on the model."""
        x, xs = state, []
        for u in controls:
            x = self.scenario.system.step(x, u[None])
            xs.append(x)
        states = torch.cat(xs)
        rho = float(self.monitor.completed(states.numpy()[None])[0])
        return _Prediction(SOLVER, self.steps - 1, controls, states, rho)

    def _solve(self, best: _Prediction, state: Tensor) -> _Prediction:
        """The shrinking-horizon plan from ``state``, warm-started from ``best``."""
        visited = torch.cat(self._visited).double().numpy()
        n_u = self.scenario.system.n_u
        applied = torch.cat(self._applied or [torch.zeros(0, n_u)]).double().numpy()
        solution = self._solver.solve(
            visited, applied, self._params[0].double().numpy(), best.controls.double().numpy()
        )
        controls = torch.as_tensor(solution.controls, dtype=state.dtype)
        return self._replay(controls, state)

    def _caught_up(self, index: int, steps: int) -> tuple[Tensor, ...]:
        """Controller ``index``'s recurrent state after the first ``steps`` measured states."""
        seen, recurrent = self._recurrent.get(index, (0, None))
        controller = self.controllers[index]
        if recurrent is None:
            recurrent = controller.initial_state(self._x0, self._params)
        for x in self._visited[seen:steps]:
            _, recurrent = controller.step(x, self._params, recurrent)
        self._recurrent[index] = (steps, recurrent)
        return recurrent

    def _control(self, index: int, state: Tensor) -> Tensor:
        """Controller ``index``'s control (1, n_u) at ``state``, the current one."""
        k = self.steps - 1
        recurrent = self._caught_up(index, k)
        u, recurrent = self.controllers[index].step(state, self._params, recurrent)
        self._recurrent[index] = (k + 1, recurrent)
        return u


def _measured(x: Any, n_x: int, step: int, dtype: torch.dtype) -> Tensor:
    """The measured state ``x`` (n_x,) as a (1, n_x) tensor, refused unless finite."""
    try:
        state = torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise SignalError(f"the state x at step {step} is not numeric: {x!r}") from exc
    if tuple(state.shape) != (n_x,):
        raise SignalError(f"the state x must have shape ({n_x},), got {tuple(state.shape)}")
    if not bool(torch.isfinite(state).all()):
        raise SignalError(f"the state x at step {step} has a non-finite entry: {x!r}")
    return state[None]


def _controllers(policy: Policy) -> list[Controller]:
    if isinstance(policy, SinglePolicy):
        return [policy.controller]
    if isinstance(policy, ClassifierSwitch | SimulateSelect):
        return list(policy.controllers)
    raise TypeError(
        f"a Runtime runs a SinglePolicy, ClassifierSwitch or SimulateSelect, got {policy!r}"
    )


def _initial_choice(
    policy: Policy, scenario: Scenario, x0: Tensor, params: Tensor, spec: Any
) -> int:
    if isinstance(policy, ClassifierSwitch):
        return int(policy.choose(x0, params)[0])
    if isinstance(policy, SimulateSelect):
        return int(policy.pick(scenario.system, x0, params, scenario.horizon, spec)[0])
    return 0


class OnnxRuntime:
    """An exported policy (:func:`stlsynth.export.to_onnx`) run step by step with
    onnxruntime, with the same monitor as :class:`Runtime` (no backup: the file holds the
    policy, not its controllers one by one). A file changed since its export, or exported
    for another scenario, is refused (:class:`~stlsynth.errors.StlsynthError`).

    Parameters
    ----------
    path
        The ``.onnx`` file.
    scenario
        Gives the horizon and the specification of ``environment``.
    environment
        The instance's parameters (N_rows, width).
    """

    def __init__(self, path: Any, scenario: Scenario, environment: Any):
        import onnxruntime

        from stlsynth.export import check_scenario, read_metadata

        metadata = read_metadata(path)
        check_scenario(metadata, scenario, path)
        size = int(metadata["state_size"])
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1  # one step is too small to share between threads
        self._session = onnxruntime.InferenceSession(str(path), options)
        self._environment = np.asarray(environment, dtype=np.float32)[None]
        self._state = np.zeros((1, size), np.float32)
        self.scenario = scenario
        self.monitor = OnlineMonitor(scenario.spec(self._environment), scenario.horizon + 1)
        self.steps = 0
        self.step_seconds: list[float] = []

    def step(self, x: Any) -> np.ndarray:
        """The control (n_u,) for the measured state ``x`` (n_x,) at the next step."""
        start = time.perf_counter()
        if self.steps >= self.scenario.horizon:
            raise SignalError(f"the horizon of {self.scenario.horizon} steps is over")
        n_x = self.scenario.system.n_x
        state = _measured(x, n_x, self.steps, torch.float32).numpy()
        self.monitor.update(state)
        feed = {"x": state, "environment": self._environment, "state": self._state}
        u, self._state = self._session.run(None, feed)
        self.steps += 1
        self.step_seconds.append(time.perf_counter() - start)
        return u[0]

    def finish(self, x: Any) -> None:
        """Give the monitor the last state (n_x,), the one after the last control."""
        if self.steps != self.scenario.horizon:
            raise SignalError(
                f"the last state comes after {self.scenario.horizon} controls, not {self.steps}"
            )
        state = _measured(x, self.scenario.system.n_x, self.steps, torch.float64)
        self.monitor.update(state.numpy())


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
