"""A policy in a control loop: one control per call, a live STL monitor, and a backup.

::

    ctl = Runtime(policy, scenario, environment, x0, backup=Backup())
    for k in range(scenario.horizon):
        u = ctl.step(x)              # the state measured now -> the control to apply
        x = plant(x, u)
        ctl.monitor.verdict()        # "satisfied" / "violated" / "undecided" so far
    ctl.finish(x)                    # the last state, for the monitor

Without a backup the controls are those of the batched closed-loop rollout
(:func:`stlsynth.models.rollout`) fed the same states. With one, before each control the
runtime simulates, on the scenario's model, the active controller from the current state
to the end of the horizon; when the predicted trajectory's robustness (the states so far,
then the prediction) is at most ``Backup.margin``, it switches at this step to the
policy's controller whose prediction is the most robust, if that one is more robust. Every
controller of the policy steps in the background on the measured states, so a controller
switched to continues from a recurrent state of the trajectory actually flown.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stlsynth.data import Instances, instance_rng
from stlsynth.errors import SignalError
from stlsynth.models import ClassifierSwitch, Controller, Policy, SimulateSelect, SinglePolicy
from stlsynth.scenarios import Scenario
from stlsynth.stl import OnlineMonitor, robustness
from stlsynth.validation import at_least, at_most, between, check_fields, each, option, seed_option

__all__ = ["Backup", "Flights", "OnnxRuntime", "ProcessNoise", "Runtime", "Switch", "fly"]


@dataclass(frozen=True)
class Backup:
    """When and how the runtime switches controllers.

    Parameters
    ----------
    margin
        Switch when the active controller's predicted robustness is at most this.
    """

    margin: float = option(0.0, between(-1e6, 1e6))

    def __post_init__(self) -> None:
        check_fields(self, "backup")


@dataclass(frozen=True)
class Switch:
    """A switch of controller: at ``step``, from controller ``old`` to ``new``, whose
    predicted robustnesses were ``old_prediction`` and ``new_prediction``."""

    step: int
    old: int
    new: int
    old_prediction: float
    new_prediction: float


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

    Attributes
    ----------
    monitor
        The :class:`~stlsynth.stl.OnlineMonitor` of the specification over the states given
        to :meth:`step` so far.
    active
        The index of the controller in use.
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
            self._states = [c.initial_state(x0, self._params) for c in self.controllers]
        self._visited: list[Tensor] = []
        self.switches: list[Switch] = []
        self.step_seconds: list[float] = []

    @property
    def steps(self) -> int:
        """Controls given so far."""
        return len(self._visited)

    @torch.no_grad()
    def step(self, x: Any) -> np.ndarray:
        """The control (n_u,) for the measured state ``x`` (n_x,) at the next step."""
        start = time.perf_counter()
        if self.steps >= self.scenario.horizon:
            raise SignalError(f"the horizon of {self.scenario.horizon} steps is over")
        state = torch.as_tensor(np.asarray(x), dtype=self._params.dtype)[None]
        self._visited.append(state)
        self.monitor.update(state.numpy())
        if self.backup is not None and len(self.controllers) > 1:
            self._consider_switch(state)
        for i, controller in enumerate(self.controllers):
            if i == self.active or self.backup is not None:
                control, self._states[i] = controller.step(state, self._params, self._states[i])
                if i == self.active:
                    u = control
        self.step_seconds.append(time.perf_counter() - start)
        return u[0].numpy()

    def finish(self, x: Any) -> None:
        """Give the monitor the last state (n_x,), the one after the last control."""
        if self.steps != self.scenario.horizon:
            raise SignalError(
                f"the last state comes after {self.scenario.horizon} controls, not {self.steps}"
            )
        state = torch.as_tensor(np.asarray(x), dtype=self._params.dtype)[None]
        self.monitor.update(state.numpy())

    def _consider_switch(self, state: Tensor) -> None:
        """Switch at this step if the active controller's prediction fails the margin."""
        predicted = self._prediction(self.active, state)
        if predicted > self.backup.margin:
            return
        every = [
            (predicted if i == self.active else self._prediction(i, state), i)
            for i in range(len(self.controllers))
        ]
        best, index = max(every)
        if best > predicted:
            self.switches.append(Switch(self.steps - 1, self.active, index, predicted, best))
            self.active = index

    def _prediction(self, index: int, state: Tensor) -> float:
        """The robustness of the states so far followed by controller ``index`` from
        ``state`` on the model to the end of the horizon."""
        controller, recurrent = self.controllers[index], self._states[index]
        states, x = list(self._visited), state
        system = self.scenario.system
        for _ in range(self.scenario.horizon - self.steps + 1):
            u, recurrent = controller.step(x, self._params, recurrent)
            x = system.step(x, u)
            states.append(x)
        return float(robustness(self.spec, torch.stack(states, 1))[0])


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
        self._session = onnxruntime.InferenceSession(str(path))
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
        state = np.asarray(x, dtype=np.float32)[None]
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
        self.monitor.update(np.asarray(x, dtype=np.float64)[None])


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
) -> Flights:
    """Fly ``policy`` through a :class:`Runtime` on every instance, the plant being the
    scenario's system (plus ``noise``, if given), one control step at a time."""
    if noise is not None and len(noise.std) not in (0, scenario.system.n_x):
        raise SignalError(
            f"noise.std must have {scenario.system.n_x} entries (one per state component), "
            f"got {len(noise.std)}"
        )
    episodes = [
        _episode(policy, scenario, instances, i, backup, noise) for i in range(len(instances.x0))
    ]
    return Flights(*(np.stack([e[j] for e in episodes]) for j in range(6)))


def _episode(policy, scenario, instances, i, backup, noise) -> tuple:
    """One instance: states, controls, switches, step seconds, intervals, switch steps."""
    runtime = Runtime(policy, scenario, instances.params[i], instances.x0[i], backup=backup)
    horizon, system = scenario.horizon, scenario.system
    w = None if noise is None or not noise.std else noise.draw(instances.index[i], horizon)
    x = torch.as_tensor(instances.x0[i], dtype=torch.float32)[None]
    xs, us, bounds = [x], [], []
    for k in range(horizon):
        u = torch.as_tensor(runtime.step(x[0].numpy()))[None]
        bounds.append(_interval(runtime.monitor))
        with torch.no_grad():
            x = system.step(x, u)
        if w is not None:
            x = x + torch.as_tensor(w[k], dtype=x.dtype)[None]
        xs.append(x)
        us.append(u)
    runtime.finish(x[0].numpy())
    bounds.append(_interval(runtime.monitor))
    X, U = torch.cat(xs).numpy(), torch.cat(us).numpy()
    switched = np.zeros(horizon, dtype=bool)
    switched[[s.step for s in runtime.switches]] = True
    seconds = np.asarray(runtime.step_seconds)
    return X, U, len(runtime.switches), seconds, np.array(bounds), switched


def _interval(monitor: OnlineMonitor) -> tuple[float, float]:
    lo, hi = monitor.interval()
    return float(lo[0]), float(hi[0])
