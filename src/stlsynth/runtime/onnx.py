"""An exported policy run step by step with onnxruntime, with the live monitor of
:class:`~stlsynth.runtime.Runtime`."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from stlsynth.errors import SignalError
from stlsynth.runtime.loop import measured_state
from stlsynth.scenarios import Scenario
from stlsynth.stl import OnlineMonitor

__all__ = ["OnnxRuntime"]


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
        state = measured_state(x, n_x, self.steps, torch.float32).numpy()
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
        state = measured_state(x, self.scenario.system.n_x, self.steps, torch.float64)
        self.monitor.update(state.numpy())
