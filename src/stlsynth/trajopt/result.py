"""Results of trajectory optimisation, per instance and per start."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from stlsynth.data import OptimalSet
from stlsynth.scenarios import Scenario
from stlsynth.stl import robustness
from stlsynth.systems import trajectory

__all__ = [
    "SolveResult",
    "StartResult",
    "best_result",
    "error_status",
    "evaluate_controls",
    "failed_result",
    "to_optimal_set",
]


@dataclass(frozen=True)
class StartResult:
    """One local solve from one initial guess.

    Attributes
    ----------
    start
        Name of the initial guess (``"zero"``, ``"transit1+obs2L"``, ``"random0"``, ...).
    status
        The solver's status string, or ``"error: ..."`` if it raised.
    iterations
        Iterations used.
    solve_time
        Wall time of this solve in seconds.
    objective
        Exact objective of the rolled-out solution (``inf`` when it failed).
    """

    start: str
    status: str
    iterations: int
    solve_time: float
    objective: float


@dataclass(frozen=True)
class SolveResult:
    """The best solution found for one instance, with what every start gave.

    Attributes
    ----------
    X, U
        States (T+1, n_x), recomputed by rolling ``U`` out from ``x0``; controls (T, n_u).
    robustness, control_cost, objective
        Exact values on the rollout (no smoothing anywhere).
    status, iterations
        Of the kept start.
    failed
        True when no start gave a usable solution.
    solve_time
        Wall time of all starts, in seconds.
    method
        ``"ipopt"``, ``"batched"`` or ``"hybrid"``.
    start
        Name of the kept start.
    starts
        Every start's :class:`StartResult`.
    """

    X: np.ndarray
    U: np.ndarray
    robustness: float
    control_cost: float
    objective: float
    status: str
    failed: bool
    iterations: int
    solve_time: float
    method: str
    start: str
    starts: tuple[StartResult, ...]


def failed_result(
    scenario: Scenario,
    method: str,
    status: str,
    elapsed: float,
    starts: tuple[StartResult, ...] = (),
) -> SolveResult:
    """The record of an instance no start solved: zero placeholders, ``failed=True``."""
    T, nx, nu = scenario.horizon, scenario.system.n_x, scenario.system.n_u
    return SolveResult(
        X=np.zeros((T + 1, nx)),
        U=np.zeros((T, nu)),
        robustness=float("-inf"),
        control_cost=float("inf"),
        objective=float("inf"),
        status=status,
        failed=True,
        iterations=0,
        solve_time=elapsed,
        method=method,
        start="",
        starts=starts,
    )


def error_status(exc: BaseException) -> str:
    """The status recorded for a start or instance whose solve raised ``exc``."""
    return f"error: {type(exc).__name__}: {exc}"


def best_result(
    scenario: Scenario,
    x0: np.ndarray,
    params: np.ndarray,
    controls: Mapping[str, np.ndarray],
    starts: Sequence[StartResult],
    elapsed: float,
    method: str,
) -> SolveResult:
    """Score the controls of every usable start exactly and keep the best objective.

    Parameters
    ----------
    scenario, x0, params
        The problem family and the instance: initial state (n_x,), obstacles (N_rows, width).
    controls
        The controls (T, n_u) each usable start ended at, by start name.
    starts
        Every start tried; the exact objective of its controls replaces its ``objective``.
    elapsed, method
        Wall time of all starts in seconds, and the solver's name.

    Returns
    -------
    SolveResult
        The best start (the first of equal objectives), or :func:`failed_result` with the
        first start's status when no start is usable.
    """
    names = list(controls)
    if not names:
        status = starts[0].status if starts else "error: no starts"
        unscored = tuple(dataclasses.replace(s, objective=math.inf) for s in starts)
        return failed_result(scenario, method, status, elapsed, unscored)
    U, X, rho, cost, obj = evaluate_controls(
        scenario,
        np.repeat(x0[None], len(names), 0),
        np.repeat(params[None], len(names), 0),
        np.stack([controls[n] for n in names]),
    )
    objectives = {n: float(o) for n, o in zip(names, obj)}
    scored = tuple(
        dataclasses.replace(s, objective=objectives.get(s.start, math.inf)) for s in starts
    )
    i = int(np.argmin(obj))
    kept = next(s for s in scored if s.start == names[i])
    return SolveResult(
        X=X[i],
        U=U[i],
        robustness=float(rho[i]),
        control_cost=float(cost[i]),
        objective=float(obj[i]),
        status=kept.status,
        failed=False,
        iterations=kept.iterations,
        solve_time=elapsed,
        method=method,
        start=kept.start,
        starts=scored,
    )


def evaluate_controls(
    scenario: Scenario, x0: np.ndarray, params: np.ndarray, controls: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Clip controls to the bounds, roll them out in float64, and score them exactly.

    Parameters
    ----------
    x0, params, controls
        Shapes (B, n_x), (B, N_rows, width), (B, T, n_u).

    Returns
    -------
    tuple
        ``(U, X, robustness, control_cost, objective)`` with shapes (B, T, n_u),
        (B, T+1, n_x), (B,), (B,), (B,).
    """
    x0_t = torch.as_tensor(np.asarray(x0, dtype=np.float64))
    u = scenario.system.clip(torch.as_tensor(np.asarray(controls, dtype=np.float64)))
    with torch.no_grad():
        X = trajectory(scenario.system, x0_t, u)
        rho = robustness(scenario.spec(torch.as_tensor(np.asarray(params, float))), X)
        cost = scenario.control_cost(u)
        obj = scenario.objective(rho, cost)
    return u.numpy(), X.numpy(), rho.numpy(), cost.numpy(), obj.numpy()


def to_optimal_set(
    results: Sequence[SolveResult], x0: np.ndarray, params: np.ndarray, index: np.ndarray
) -> OptimalSet:
    """Stack per-instance results into an :class:`~stlsynth.data.OptimalSet`."""
    return OptimalSet(
        index=np.asarray(index, dtype=np.int64),
        x0=np.asarray(x0, dtype=np.float64),
        params=np.asarray(params, dtype=np.float64),
        X=np.stack([r.X for r in results]),
        U=np.stack([r.U for r in results]),
        robustness=np.array([r.robustness for r in results]),
        control_cost=np.array([r.control_cost for r in results]),
        objective=np.array([r.objective for r in results]),
        status=np.array([r.status for r in results]),
        failed=np.array([r.failed for r in results]),
        iterations=np.array([r.iterations for r in results], dtype=np.int64),
        solve_time=np.array([r.solve_time for r in results]),
        method=np.array([r.method for r in results]),
        start=np.array([r.start for r in results]),
    )
