"""The scenario interface: a system, a horizon, an instance sampler, a specification template
and a stage cost. Solvers and trainers see a problem only through this interface."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import casadi
import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.environment import Environment
from stlsynth.errors import ConfigError
from stlsynth.seeding import instance_rng
from stlsynth.stl import Formula
from stlsynth.systems import System

__all__ = ["SAMPLING_CHECK", "Scenario", "check_sampling"]

SAMPLING_CHECK = 200
"""How many instances :func:`check_sampling` draws by default."""


class Scenario(ABC):
    """A family of optimal-control problems (abstract).

    For parameters ``params`` and initial state ``x0`` the problem is paper eq. (12):
    minimise ``-rho(spec(params), X) + gamma * sum_k g(x_k, u_k)`` subject to the dynamics
    and the control bounds.

    Subclasses define ``name``, ``system``, ``horizon``, ``gamma`` and the abstract methods.
    A subclass that is a dataclass declares the range of each field
    (:func:`stlsynth.validation.option`) and calls
    :func:`stlsynth.validation.check_fields` in ``__post_init__``, so that a configuration
    names a bad option as ``scenario.key`` (see :class:`~stlsynth.scenarios.ReachViaTransit`).
    """

    name: ClassVar[str]
    system: System
    horizon: int
    gamma: float

    @abstractmethod
    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        """Draw ``n`` instances (x0 (n, n_x), params (n, N_rows, width)) from ``rng``."""

    @abstractmethod
    def spec(self, params: Any) -> Formula:
        """The specification for environment parameters.

        Parameters
        ----------
        params
            Torch tensor or array of shape (B, N_rows, width) (batched predicates), an array of
            shape (N_rows, width), or a CasADi matrix (N_rows, width) of symbols for an NLP.
        """

    def spec_text(self) -> str:
        """The specification as text in stlsynth's syntax (for reports and exported
        models). The default prints the formula of one sampled instance; scenarios whose
        predicates have names return the text over those names."""
        return str(self.spec(self.sample(1, np.random.default_rng(0)).params[0]))

    @abstractmethod
    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``g(x_k, u_k)`` for controls (..., n_u) -> (...); ``eps`` smooths it at 0."""

    @abstractmethod
    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        """``g`` of one CasADi control column (n_u, 1) -> scalar."""

    def initial_guesses(self, x0: np.ndarray, params: np.ndarray) -> dict[str, np.ndarray]:
        """Named control sequences (T, n_u) to start a local solver from, for one instance.

        The default is zero control only; scenarios with several homotopy classes should
        return one guess per class they can anticipate.
        """
        return {"zero": np.zeros((self.horizon, self.system.n_u))}

    def batch_guesses(
        self, x0: np.ndarray, params: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Heuristic control guesses for a batch, one per homotopy class the scenario can
        name (for the batched solver; default: none).

        Parameters
        ----------
        x0, params
            Instances (B, n_x), (B, N_rows, width).

        Returns
        -------
        tuple
            ``G`` names, controls (B, G, T, n_u), and which guesses to keep (B, G) bools.
        """
        b, T, nu = len(x0), self.horizon, self.system.n_u
        return [], np.zeros((b, 0, T, nu)), np.zeros((b, 0), dtype=bool)

    def params_shape(self) -> tuple[int, int]:
        """``(N_rows, width)``: the shape of one instance's parameters (default: that of
        one sampled instance)."""
        n_obs, n_param = self.sample(1, np.random.default_rng(0)).params.shape[1:]
        return int(n_obs), int(n_param)

    def environment(self) -> Environment:
        """The schema of the environment parameters: which rows are which objects.

        The default reads the shape of one sampled instance: one set ``"obstacles"`` of
        discs where a row has one more number than the position has dimensions, of plain
        vectors otherwise. Scenarios with several kinds of objects return their sets.
        """
        n_rows, width = self.params_shape()
        return Environment.of_width(width, len(self.system.position_dims), n_rows)

    def distance_cost(self, X: torch.Tensor) -> torch.Tensor:
        """An extra cost of trajectories ``X`` (N, T+1, n_x) -> (N,), reported beside the
        paper's metrics (the paper's distance cost, eq. (24), for its scenario); the default
        is NaN: no such cost."""
        return torch.full((X.shape[0],), float("nan"), dtype=X.dtype)

    def plot(self, ax: Any, params: np.ndarray | None = None) -> Any:
        """Draw the environment (for ``params`` (N_rows, width) if given) on a matplotlib Axes."""
        return ax

    # ------------------------------------------------------------------ shared helpers

    def proven_infeasible(self, x0: np.ndarray, params: np.ndarray) -> np.ndarray | None:
        """Which instances no controls can satisfy, where the scenario can prove it.

        Parameters
        ----------
        x0, params
            Instances (N, n_x), (N, N_rows, width).

        Returns
        -------
        numpy.ndarray or None
            (N,) bools (``True``: proven infeasible; ``False``: not proven either way), or
            ``None`` where the scenario has no such proof (this default).
        """
        return None

    def instances(self, seed: int, stage: str, indices: Any) -> Instances:
        """Instances numbered ``indices``, instance ``i`` drawn from ``instance_rng(seed,
        stage, i)``: the same instance whatever else is drawn, in any order or process."""
        parts = [self.sample(1, instance_rng(seed, stage, int(i))) for i in indices]
        idx = np.asarray(list(indices), dtype=np.int64)
        inst = Instances.concatenate(parts)
        return Instances(inst.x0, inst.params, idx)

    def control_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``sum_k g(x_k, u_k)``: controls (B, T, n_u) -> (B,)."""
        return self.stage_cost(u, eps).sum(-1)

    def control_cost_casadi(self, u: Any, eps: float) -> Any:
        """``sum_k g`` of a CasADi control matrix (T, n_u)."""
        return casadi.sum1(
            casadi.vertcat(*[self.stage_cost_casadi(u[k, :].T, eps) for k in range(u.shape[0])])
        )

    def objective(self, robustness: Any, control_cost: Any) -> Any:
        """``-robustness + gamma * control_cost`` (paper eq. (12))."""
        return -robustness + self.gamma * control_cost


def check_sampling(scenario: Scenario, seed: int, n: int = SAMPLING_CHECK) -> None:
    """Draw ``n`` instances of a stream of their own (stage ``"sampling-check"``) and refuse
    a sampler that cannot always draw one, before a stage spends work on the instances
    that it can draw.

    Raises
    ------
    ConfigError
        One line: how many of the ``n`` draws failed, the first failure's message (which
        names the object set and ``scenario.max_tries`` for a task) and what to change.
    """
    failures, first = 0, None
    for i in range(n):
        try:
            scenario.instances(seed, "sampling-check", [i])
        except ConfigError as exc:
            failures, first = failures + 1, first or exc
    if first is not None:
        raise ConfigError(
            f"{first} (in {failures} of {n} sampled instances, {100 * failures / n:.1f}%): "
            f"raise scenario.max_tries, loosen the object sets, or let a set's objects "
            f"overlap (scenario.objects.<set>.overlap = true)"
        )
