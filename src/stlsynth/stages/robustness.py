"""The robustness matrix: every controller of a set on every instance, for the refine
stage's labels (which controller serves an instance best)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from stlsynth.models import Controller, rollout
from stlsynth.scenarios import Scenario
from stlsynth.stl import robustness

__all__ = ["robustness_matrix"]

_BATCH = 4096  # instances rolled out at a time


def robustness_matrix(
    scenario: Scenario, controllers: Sequence[Controller], x0: np.ndarray, params: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact robustness and control cost of every controller on every instance.

    Parameters
    ----------
    scenario
        The task: system, horizon, specification and control cost.
    controllers
        The controllers, C of them.
    x0, params
        The instances, (N, n_x) and (N, N_rows, width).

    Returns
    -------
    tuple of numpy.ndarray
        Robustness and control cost, each (N, C), float64.
    """
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    rho = np.empty((len(x0), len(controllers)), dtype=np.float64)
    cost = np.empty_like(rho)
    with torch.no_grad():
        for lo in range(0, len(x0), _BATCH):
            x, p = X0[lo : lo + _BATCH], P[lo : lo + _BATCH]
            spec = scenario.spec(p)
            for c, controller in enumerate(controllers):
                X, U = rollout(controller, scenario.system, x, p, scenario.horizon)
                rho[lo : lo + len(x), c] = robustness(spec, X).numpy()
                cost[lo : lo + len(x), c] = scenario.control_cost(U).numpy()
    return rho, cost
