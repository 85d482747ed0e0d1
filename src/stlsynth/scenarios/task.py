"""A scenario defined by data alone: a system, fixed regions, random objects, an initial-state
sampler and a specification over their names (``[scenario] name = "task"``).

.. code-block:: toml

    [scenario]
    name = "task"
    horizon = 15
    spec = "F[0,15] goal & G[0,15] !obstacles"
    system = {kind = "double_integrator", dim = 2, bound = 0.5}
    initial = {low = [0.5, 1.5, 0, 0], high = [1.5, 2.5, 0, 0]}
    regions.goal = {box = [[7, 8], [8, 9]]}

    [scenario.objects.obstacles]
    kind = "box"
    count = 1
    center = [[3.5, 4.5], [4.5, 5.5]]
    size = [[2, 2], [2, 2]]
    clear_of = ["goal"]
    obstacle = true

A predicate name in ``spec`` is a region, one object (``obstacles1``: the set's name and
the object's number) or a whole set (``obstacles``: inside any of its objects). Each object
set is one set of the environment schema
(:class:`~stlsynth.environment.Environment`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import casadi
import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.environment import Environment
from stlsynth.scenarios import feasibility, guesses, plotting, sampling
from stlsynth.scenarios.base import Scenario
from stlsynth.scenarios.object_sampler import PLACE
from stlsynth.scenarios.shapes import centre
from stlsynth.scenarios.task_schema import TaskLayout, build_system, lay_out
from stlsynth.stl import Formula, parse
from stlsynth.validation import Table, at_least, at_most, box, check_fields, each, option

__all__ = ["Task"]


@dataclass(frozen=True)
class Task(Scenario):
    """A task defined by data (see the module docstring for a whole example).

    Parameters
    ----------
    specification
        The specification in stlsynth's STL syntax over the names of the regions, the
        objects (``NAME1``, ``NAME2``, ...) and the object sets (``NAME``: inside any of
        its objects); its horizon must not exceed ``horizon``.
    system
        ``{kind = ..., ...}``: ``"double_integrator"`` (``dim``, ``bound``), ``"unicycle"``
        (``dt``, ``u_min``, ``u_max``), ``"vehicle"`` (``mass``, ``inertia``, ``u_min``,
        ``u_max``) or ``"package.module:Class"`` (a :class:`~stlsynth.systems.System`
        dataclass); the other keys are its options. The name alone (``system =
        "package.module:Class"``) is the system with its default options.
    horizon
        ``T``, control steps (1 to 10 000).
    gamma
        Weight of the control cost (>= 0).
    control_weights
        ``R`` of ``g(u) = sqrt(u^T diag(R) u)``, one entry > 0 per control; empty: all 1.
    initial
        ``{low = [...], high = [...]}``: the initial state is uniform in this box, one
        entry per state component (components with equal bounds are set, not drawn).
    regions
        Fixed regions by name: ``{box = [lower, upper]}`` or ``{disc = [centre..., r]}``.
    objects
        Random object sets by name, in drawing order: tables of
        :class:`ObjectSampler` options.
    reject_infeasible
        Redraw the instances that an obstacle set proves infeasible (every reachable
        position at some step inside one obstacle; only for systems that bound their
        reachable positions).
    max_tries
        Rejection-sampling draws allowed per instance: initial states, and objects over
        all of them together.
    workspace
        The box the plots show, ``[[x_min, y_min], [x_max, y_max]]``.
    distance_to
        A region whose centre gives an extra reported metric, the summed distance of the
        positions to it (as the paper's distance cost); empty: none.
    guide
        Waypoint choices for the solvers' initial guesses: a list of stages, each a list of
        region or set names (a set stands for each of its objects); one guess per
        combination visits one centre per stage, in order. Empty: zero control only.
    """

    specification: str = ""
    system: Any = Table({"kind": "double_integrator"})
    horizon: int = option(25, at_least(1), at_most(10_000))
    gamma: float = option(0.01, at_least(0), at_most(1e3))
    control_weights: tuple[float, ...] = option((), each(at_least(1e-12), at_most(1e6)))
    initial: Table = Table()
    regions: Table = Table()
    objects: Table = Table()
    reject_infeasible: bool = True
    max_tries: int = option(10_000, at_least(1), at_most(1_000_000))
    workspace: tuple[tuple[float, float], tuple[float, float]] = option(
        ((0.0, 0.0), (10.0, 10.0)), box(), each(each(PLACE))
    )
    distance_to: str = ""
    guide: tuple[tuple[str, ...], ...] = ()

    name: ClassVar[str] = "task"

    def __post_init__(self) -> None:
        check_fields(self, None)
        object.__setattr__(self, "system", build_system(self.system))
        object.__setattr__(self, "_layout", lay_out(self))

    @property
    def layout(self) -> TaskLayout:
        """The options as checked, read into arrays."""
        return self._layout  # type: ignore[attr-defined]

    # --------------------------------------------------------------------- interface

    def environment(self) -> Environment:
        """One set per entry of ``objects``, in order."""
        return self.layout.environment()

    def params_shape(self) -> tuple[int, int]:
        """``(objects, widest kind)`` (width at least 1)."""
        return self.layout.params_shape()

    def spec_text(self) -> str:
        """The specification as written."""
        return self.specification

    def predicates(self, params: Any) -> dict[str, Any]:
        """Every named predicate for parameters ``params`` ((B, N, W), (N, W) or CasADi)
        (:meth:`TaskLayout.predicates <stlsynth.scenarios.task_schema.TaskLayout.predicates>`)."""
        return self.layout.predicates(params)

    def spec(self, params: Any) -> Formula:
        """The specification for environment parameters ``params``."""
        return parse(self.specification, predicates=self.predicates(params))

    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        """Draw ``n`` instances by rejection sampling
        (:func:`~stlsynth.scenarios.sampling.sample`).

        Raises
        ------
        ConfigError
            When ``n <= 0`` or the objects cannot be placed within ``max_tries`` draws.
        """
        return sampling.sample(self, n, rng)

    def proven_infeasible(self, x0: np.ndarray, params: np.ndarray) -> np.ndarray | None:
        """Instances (B,) where an obstacle set covers every reachable position at some step
        (:func:`~stlsynth.scenarios.feasibility.proven_infeasible`)."""
        return feasibility.proven_infeasible(self, x0, params)

    def batch_guesses(
        self, x0: np.ndarray, params: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """One guess per combination of the ``guide`` stages
        (:func:`~stlsynth.scenarios.guesses.batch_guesses`)."""
        return guesses.batch_guesses(self, x0, params)

    def initial_guesses(self, x0: np.ndarray, params: np.ndarray) -> dict[str, np.ndarray]:
        """Zero control and the :meth:`batch_guesses` of one instance."""
        return guesses.initial_guesses(self, x0, params)

    def plot(self, ax: Any, params: np.ndarray | None = None) -> Any:
        """Draw the regions and an instance's objects (N_rows, W) in the workspace
        (:func:`~stlsynth.scenarios.plotting.plot`)."""
        return plotting.plot(self, ax, params)

    # --------------------------------------------------------------------------- costs

    def _weights(self) -> tuple[float, ...]:
        return self.control_weights or (1.0,) * self.system.n_u

    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``sqrt(u^T diag(R) u + eps)``: controls (..., n_u) -> (...)."""
        r = torch.tensor(self._weights(), dtype=u.dtype, device=u.device)
        return torch.sqrt((u * u * r).sum(-1) + eps)

    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        """``sqrt(u^T diag(R) u + eps)`` of a CasADi column (n_u, 1)."""
        return casadi.sqrt(sum(w * u[i] ** 2 for i, w in enumerate(self._weights())) + eps)

    def distance_cost(self, X: torch.Tensor) -> torch.Tensor:
        """``sum_k ||p_{k+1} - centre(distance_to)||`` (N,), or NaN without ``distance_to``."""
        if not self.distance_to:
            return super().distance_cost(X)
        kind, arr = self.layout.regions[self.distance_to]
        dims = list(self.system.position_dims)
        goal = torch.as_tensor(centre(kind, arr, len(dims)), dtype=X.dtype)
        return (X[:, 1:, dims] - goal).norm(dim=-1).sum(-1)
