"""Policies built from controllers, and the one closed-loop rollout they share.

:func:`rollout` runs a :class:`~stlsynth.models.Controller` or a :class:`Policy` on a
system. ``SinglePolicy`` wraps one controller (the paper's baseline). ``ClassifierSwitch``
is eq. (18): the classifier picks a cluster once from ``(x0, obstacles)`` and that cluster's
controller drives the system. ``SimulateSelect`` (beyond the paper) rolls every controller
out on the model and keeps, per instance, the one that serves it best by a selection rule
(:mod:`stlsynth.models.selection`).
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from stlsynth.errors import SignalError
from stlsynth.models.base import Controller
from stlsynth.models.deepsets import DeepSetsClassifier
from stlsynth.models.selection import Objective, Robustness, SelectionRule, best_controllers
from stlsynth.stl import Formula, robustness
from stlsynth.systems import System

__all__ = [
    "ClassifierSwitch",
    "Policy",
    "SimulateSelect",
    "SinglePolicy",
    "rollout",
]


class Policy(nn.Module, ABC):
    """Maps instances to closed-loop trajectories on a system (abstract)."""

    def forward(self, *args: Any, **kwargs: Any) -> tuple[Tensor, Tensor]:
        """Same as :meth:`rollout`."""
        return self.rollout(*args, **kwargs)

    @abstractmethod
    def rollout(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula | None = None
    ) -> tuple[Tensor, Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u) from ``x0`` (B, n_x) and
        ``params`` (B, N_rows, width); ``spec`` is the batched formula of ``params``."""


def _closed_loop(
    controller: Controller, system: System, x0: Tensor, params: Tensor, horizon: int
) -> tuple[Tensor, Tensor]:
    """States (B, T+1, n_x) and controls (B, T, n_u) of ``controller`` driving ``system``."""
    x = x0
    state = controller.initial_state(x0, params)
    xs, us = [x0], []
    for _ in range(horizon):
        u, state = controller.step(x, params, state)
        x = system.step(x, u)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


def _checked_controllers(controllers: Sequence[Controller], who: str) -> nn.ModuleList:
    """The controllers as a module list (TypeError or ValueError if they are not)."""
    controllers = list(controllers)
    if not controllers:
        raise ValueError(f"{who} needs at least one controller")
    for c in controllers:
        if not isinstance(c, Controller):
            raise TypeError(f"{who} takes Controllers, got a {type(c).__name__}")
    return nn.ModuleList(controllers)


class SinglePolicy(Policy):
    """One controller for every instance.

    Parameters
    ----------
    controller
        Any :class:`~stlsynth.models.Controller`.
    """

    def __init__(self, controller: Controller):
        super().__init__()
        self.controller = _checked_controllers([controller], "SinglePolicy")[0]

    def rollout(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula | None = None
    ) -> tuple[Tensor, Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u); differentiable in the weights."""
        return _closed_loop(self.controller, system, x0, params, horizon)


class ClassifierSwitch(Policy):
    """Eq. (18): the classifier's cluster picks the controller, once per instance.

    Parameters
    ----------
    classifier
        Has ``n_classes`` and ``predict(x0, params)``: the cluster (B,) of each instance
        (a :class:`~stlsynth.models.DeepSetsClassifier`).
    controllers
        One controller per cluster, in cluster order.
    """

    def __init__(self, classifier: DeepSetsClassifier, controllers: Sequence[Controller]):
        super().__init__()
        if not (hasattr(classifier, "n_classes") and hasattr(classifier, "predict")):
            raise TypeError(
                f"ClassifierSwitch needs a classifier (n_classes, predict), got {classifier!r}"
            )
        self.controllers = _checked_controllers(controllers, "ClassifierSwitch")
        if len(self.controllers) != classifier.n_classes:
            raise ValueError(
                f"{len(self.controllers)} controllers for a classifier of "
                f"{classifier.n_classes} clusters"
            )
        self.classifier = classifier

    def choose(self, x0: Tensor, params: Tensor) -> Tensor:
        """The classifier's cluster (B,) of each instance."""
        return self.classifier.predict(x0, params)

    def rollout(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula | None = None
    ) -> tuple[Tensor, Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u), each instance driven by the
        controller of its cluster; differentiable in the controllers' weights."""
        labels = self.choose(x0, params)
        X = x0.new_zeros(len(x0), horizon + 1, system.n_x)
        U = x0.new_zeros(len(x0), horizon, system.n_u)
        for c, controller in enumerate(self.controllers):
            idx = torch.nonzero(labels == c).flatten()
            if len(idx):
                Xc, Uc = _closed_loop(controller, system, x0[idx], params[idx], horizon)
                X = X.index_copy(0, idx, Xc)
                U = U.index_copy(0, idx, Uc)
        return X, U


class SimulateSelect(Policy):
    """Every controller rolled out on the model; per instance, the best one by ``rule``.

    Parameters
    ----------
    controllers
        Any library of controllers (one per cluster, every refine round's, ...).
    rule
        :class:`Robustness` (the highest exact robustness) or :class:`Objective`.
    """

    def __init__(
        self,
        controllers: Sequence[Controller],
        rule: SelectionRule = Robustness(),
    ):
        super().__init__()
        if not isinstance(rule, Robustness | Objective):
            raise TypeError(f"rule must be Robustness() or Objective(...), got {rule!r}")
        self.controllers = _checked_controllers(controllers, "SimulateSelect")
        self.rule = rule

    def pick(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula
    ) -> Tensor:
        """The controller (B,) each instance keeps, by simulating every one on ``system``.

        Parameters
        ----------
        system, x0, params, horizon
            As :meth:`rollout`.
        spec
            The batched formula of ``params``.
        """
        with torch.no_grad():
            return self._runs_and_pick(system, x0, params, horizon, spec)[1]

    def _runs_and_pick(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula | None
    ) -> tuple[list, Tensor]:
        if spec is None:
            raise ValueError("SimulateSelect needs the specification to select (spec=...)")
        runs = [_closed_loop(c, system, x0, params, horizon) for c in self.controllers]
        return runs, torch.as_tensor(self._pick(runs, spec), device=x0.device)

    def _pick(self, runs: list, spec: Formula) -> np.ndarray:
        """The index (B,) of the controller each instance keeps."""
        with torch.no_grad():
            rho = torch.stack([robustness(spec, X) for X, _ in runs], -1).cpu().numpy()
            if isinstance(self.rule, Objective):
                costs = [self.rule.control_cost(U) for _, U in runs]
                cost = torch.stack(costs, -1).cpu().numpy()
                return best_controllers(rho, cost, self.rule.gamma, self.rule.name)
            return best_controllers(rho, None, 0.0, self.rule.name)

    def rollout(
        self, system: System, x0: Tensor, params: Tensor, horizon: int, spec: Formula | None = None
    ) -> tuple[Tensor, Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u) of the selected controllers;
        ``spec`` (the batched formula of ``params``) is needed."""
        runs, pick = self._runs_and_pick(system, x0, params, horizon, spec)
        rows = torch.arange(len(x0), device=x0.device)
        X = torch.stack([r[0] for r in runs], 0)[pick, rows]
        U = torch.stack([r[1] for r in runs], 0)[pick, rows]
        return X, U


def _parameter_like(model: nn.Module) -> Tensor | None:
    """A parameter (or buffer) of ``model``, whose dtype and device inputs take."""
    return next(itertools.chain(model.parameters(), model.buffers()), None)


def _checked_inputs(
    model: nn.Module, system: System, x0: Any, params: Any, horizon: int
) -> tuple[Tensor, Tensor]:
    """``x0`` and ``params`` as tensors of the model's dtype and device, shapes checked."""
    like = _parameter_like(model)
    dtype = like.dtype if like is not None else torch.float32
    device = like.device if like is not None else None
    x0 = torch.as_tensor(x0, dtype=dtype, device=device)
    params = torch.as_tensor(params, dtype=dtype, device=device)
    if x0.ndim != 2 or x0.shape[1] != system.n_x:
        raise SignalError(f"x0 must have shape (B, {system.n_x}), got {tuple(x0.shape)}")
    if params.ndim != 3 or params.shape[0] != x0.shape[0]:
        raise SignalError(
            f"params must have shape ({x0.shape[0]}, N_rows, width), got {tuple(params.shape)}"
        )
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 0:
        raise ValueError(f"horizon must be an integer >= 0, got {horizon!r}")
    return x0, params


def rollout(
    model: Controller | Policy,
    system: System,
    x0: Any,
    params: Any,
    horizon: int,
    spec: Formula | None = None,
) -> tuple[Tensor, Tensor]:
    """Run a controller or a policy in closed loop on ``system`` for ``horizon`` steps.

    Parameters
    ----------
    model
        A :class:`~stlsynth.models.Controller` or a :class:`Policy`.
    system
        The dynamics.
    x0
        Initial states (B, n_x), array or tensor (converted to the model's dtype).
    params
        The instances' parameters (B, N_rows, width).
    horizon
        Steps T.
    spec
        The batched formula of ``params``; read by :class:`SimulateSelect`.

    Returns
    -------
    tuple of Tensor
        States (B, T+1, n_x) with ``X[:, 0] = x0``, and controls (B, T, n_u);
        differentiable with respect to the model's weights (backpropagation through time
        through the dynamics).
    """
    if not isinstance(model, Controller | Policy):
        raise TypeError(f"rollout runs a Controller or a Policy, got {type(model).__name__}")
    x0, params = _checked_inputs(model, system, x0, params, horizon)
    if isinstance(model, Controller):
        return _closed_loop(model, system, x0, params, horizon)
    return model.rollout(system, x0, params, horizon, spec)
