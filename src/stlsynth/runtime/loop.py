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
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stlsynth.errors import SignalError
from stlsynth.models import ClassifierSwitch, Controller, Policy, SimulateSelect, SinglePolicy
from stlsynth.scenarios import Scenario
from stlsynth.stl import OnlineMonitor
from stlsynth.trajopt.shrinking import ShrinkingHorizon
from stlsynth.validation import at_least, at_most, between, check_fields, option

__all__ = ["SOLVER", "Backup", "Runtime", "Switch"]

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
        state = measured_state(x, self.scenario.system.n_x, self.steps, self._params.dtype)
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
        state = measured_state(x, self.scenario.system.n_x, self.steps, self._params.dtype)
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


def measured_state(x: Any, n_x: int, step: int, dtype: torch.dtype) -> Tensor:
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
