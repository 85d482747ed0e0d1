"""Policies built from controllers, and the one differentiable rollout they share.

``SinglePolicy`` wraps one controller (the paper's baseline). ``SwitchingPolicy`` is eq. (18):
the classifier picks a cluster once from ``(x0, obstacles)`` and that cluster's controller
drives the system; with ``select="simulate"`` (beyond the paper) every controller is rolled
out on the model and the one that serves the instance best is kept (:func:`best_controllers`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from stlsynth.errors import ConfigError
from stlsynth.models.controller import RNNController
from stlsynth.models.deepsets import DeepSetsClassifier
from stlsynth.systems import System

__all__ = ["Policy", "SinglePolicy", "SwitchingPolicy", "best_controllers", "rollout"]


def best_controllers(
    rho: np.ndarray, control_cost: np.ndarray | None, gamma: float, rule: str = "objective"
) -> np.ndarray:
    """The controller that serves each instance best.

    Parameters
    ----------
    rho, control_cost
        Exact robustness and control cost of every controller on every instance,
        (N, n_controllers); ``control_cost`` is not read with ``rule="robustness"``.
    gamma
        The objective's control weight (paper eq. (12)).
    rule
        ``"objective"``: among the controllers with ``rho > 0``, the lowest
        ``-rho + gamma * control_cost`` (the paper's objective (12)); the highest ``rho``
        where none satisfies. ``"robustness"``: the highest ``rho``.

    Returns
    -------
    numpy.ndarray
        (N,) controller indices.
    """
    rho = np.asarray(rho)
    most_robust = rho.argmax(1)
    if rule == "robustness":
        return most_robust
    if rule != "objective":
        raise ConfigError(f"unknown selection rule {rule!r} (known: objective, robustness)")
    if control_cost is None:
        raise ConfigError("rule='objective' needs the control cost")
    objective = np.where(rho > 0, -rho + gamma * np.asarray(control_cost), np.inf)
    return np.where((rho > 0).any(1), objective.argmin(1), most_robust)


class Policy(nn.Module, ABC):
    """Maps an instance and its state history to controls (abstract)."""

    def forward(
        self, system: System, x0: torch.Tensor, params: torch.Tensor, horizon: int, spec: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as :meth:`rollout`."""
        return self.rollout(system, x0, params, horizon, spec)

    @abstractmethod
    def rollout(
        self, system: System, x0: torch.Tensor, params: torch.Tensor, horizon: int, spec: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u) from ``x0`` (B, n_x)."""


def _rollout_controller(
    controller: RNNController, system: System, x0: torch.Tensor, params: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    x = x0
    state = controller.initial_state(len(x0), x0)
    xs, us = [x0], []
    for _ in range(horizon):
        u, state = controller.step(x, params, state)
        x = system.step(x, u)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


class SinglePolicy(Policy):
    """One controller for every instance."""

    def __init__(self, controller: RNNController):
        super().__init__()
        self.controller = controller

    def rollout(
        self, system: System, x0: torch.Tensor, params: torch.Tensor, horizon: int, spec: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u); differentiable in the weights."""
        return _rollout_controller(self.controller, system, x0, params, horizon)


class SwitchingPolicy(Policy):
    """Eq. (18): the classifier's cluster picks the controller, once per instance.

    Parameters
    ----------
    classifier
        Maps ``(x0, params)`` to cluster logits. ``None`` is allowed with
        ``select="simulate"``, which does not read it: ``controllers`` is then any library
        of controllers (every refine round's, say), not one per cluster.
    controllers
        One controller per cluster, in cluster order.
    select
        ``"classifier"`` (the paper) or ``"simulate"``: roll every controller out on the model
        and keep, per instance, the best one by ``rule`` (needs ``spec`` at rollout).
    rule
        With ``select="simulate"``: ``"robustness"`` keeps the highest exact robustness;
        ``"objective"`` keeps, among the controllers that satisfy the instance, the lowest
        ``-rho + gamma * control_cost(U)`` (see :func:`best_controllers`).
    control_cost, gamma
        The control cost ``(B, T, n_u) -> (B,)`` and its weight, read by ``rule="objective"``.
    """

    def __init__(
        self,
        classifier: DeepSetsClassifier | None,
        controllers: Sequence[RNNController],
        select: str = "classifier",
        rule: str = "robustness",
        control_cost: Callable[[torch.Tensor], torch.Tensor] | None = None,
        gamma: float = 0.0,
    ):
        super().__init__()
        if select not in ("classifier", "simulate"):
            raise ConfigError(f"select must be 'classifier' or 'simulate', got {select!r}")
        if rule not in ("objective", "robustness"):
            raise ConfigError(f"rule must be 'objective' or 'robustness', got {rule!r}")
        if rule == "objective" and control_cost is None:
            raise ConfigError("rule='objective' needs control_cost=...")
        if classifier is None and select != "simulate":
            raise ConfigError("select='classifier' needs a classifier (got None)")
        if len(controllers) == 0:
            raise ConfigError("SwitchingPolicy needs at least one controller")
        if classifier is not None and len(controllers) != classifier.n_classes:
            raise ConfigError(
                f"{len(controllers)} controllers for a classifier of "
                f"{classifier.n_classes} clusters"
            )
        self.classifier = classifier
        self.controllers = nn.ModuleList(controllers)
        self.select = select
        self.rule = rule
        self.control_cost = control_cost
        self.gamma = gamma

    def choose(self, x0: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """The classifier's cluster of each instance (B,)."""
        if self.classifier is None:
            raise ConfigError("this SwitchingPolicy has no classifier (select='simulate' only)")
        return self.classifier.predict(x0, params)

    def rollout(
        self, system: System, x0: torch.Tensor, params: torch.Tensor, horizon: int, spec: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """States (B, T+1, n_x) and controls (B, T, n_u) of the selected controllers.

        ``spec`` (a batched formula for ``params``) is needed with ``select="simulate"``.
        """
        if self.select == "simulate":
            from stlsynth.stl import robustness

            if spec is None:
                raise ConfigError("select='simulate' needs the specification (spec=...)")
            runs = [_rollout_controller(c, system, x0, params, horizon) for c in self.controllers]
            with torch.no_grad():
                rho = torch.stack([robustness(spec, X) for X, _ in runs], -1)  # (B, n_c)
                cost = None
                if self.rule == "objective":
                    cost = torch.stack([self.control_cost(U) for _, U in runs], -1).cpu().numpy()
                best = best_controllers(rho.cpu().numpy(), cost, self.gamma, self.rule)
                pick = torch.as_tensor(best, device=x0.device)
            X = torch.stack([r[0] for r in runs], 0)[pick, torch.arange(len(x0))]
            U = torch.stack([r[1] for r in runs], 0)[pick, torch.arange(len(x0))]
            return X, U
        labels = self.choose(x0, params)
        X = x0.new_zeros(len(x0), horizon + 1, system.n_x)
        U = x0.new_zeros(len(x0), horizon, system.n_u)
        for c, controller in enumerate(self.controllers):
            idx = torch.nonzero(labels == c).flatten()
            if len(idx):
                Xc, Uc = _rollout_controller(controller, system, x0[idx], params[idx], horizon)
                X = X.index_copy(0, idx, Xc)
                U = U.index_copy(0, idx, Uc)
        return X, U


def rollout(
    system: System, policy: Policy, x0: Any, params: Any, horizon: int, spec: Any = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll ``policy`` out on ``system``: ``x0`` (B, n_x), ``params`` (B, N_obs, 3).

    Returns states (B, T+1, n_x) and controls (B, T, n_u), differentiable with respect to the
    policy's weights (backpropagation through time through the dynamics).
    """
    dtype = next(policy.parameters()).dtype
    x0 = torch.as_tensor(x0, dtype=dtype)
    params = torch.as_tensor(params, dtype=dtype)
    return policy.rollout(system, x0, params, horizon, spec)
