"""The controllers teach the solver: the instances the solve stage left unsatisfied are
solved again from the trained controllers' closed-loop rollouts.

The solve stage starts IPOPT (or the batched solvers) from guesses that know nothing of
the instance but its geometry; a trained controller has seen thousands of solutions and
its rollout from an instance's ``(x0, params)`` is often in a better basin.
:func:`resolve_unsatisfied` rolls every controller out on every unsatisfied row of an
:class:`~stlsynth.data.OptimalSet`, scores each rollout exactly (float64), solves the
instance again with IPOPT from the rollouts' controls, and keeps, among these candidates
whose exact robustness is higher than the stored one, the one of lowest exact objective.

Rows are only ever replaced by a solution of higher exact robustness: a satisfied row is
never touched, and no stored robustness decreases.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from stlsynth.data import OptimalSet
from stlsynth.errors import ConfigError
from stlsynth.models import Controller, rollout
from stlsynth.options import IpoptOptions
from stlsynth.scenarios import Scenario
from stlsynth.trajopt import IpoptSolver, SolveResult, evaluate_controls
from stlsynth.validation import at_least, check_fields, option

__all__ = [
    "ResolveOptions",
    "Resolved",
    "named_controllers",
    "policy_controls",
    "replace_rows",
    "resolve_unsatisfied",
]

ROLLOUT = "rollout"
"""The ``method`` (and ``status``) of a row whose kept solution is a controller's rollout."""


@dataclass(frozen=True)
class ResolveOptions:
    """Options of :func:`resolve_unsatisfied`.

    Parameters
    ----------
    ipopt
        IPOPT's options for the solves from the rollouts, or ``None``: no solve, the
        rollouts alone are the candidates (then ``rollouts`` must be on).
    rows
        Which rows are solved again: ``"unsatisfied"`` (exact robustness <= 0, or failed)
        or ``"failed"`` (only those no start solved).
    limit
        At most this many of them, the first in row order; ``None``: all.
    rollouts
        Whether the rollouts themselves are candidates too (a rollout that satisfies the
        specification is a solution already).
    batch_size
        Instances rolled out at once.

    Raises
    ------
    ConfigError
        For a field of the wrong type or out of range (a ``FieldError``), or when there is
        nothing to try.
    """

    ipopt: IpoptOptions | None = field(default_factory=IpoptOptions)
    rows: Literal["unsatisfied", "failed"] = "unsatisfied"
    limit: int | None = option(None, at_least(1))
    rollouts: bool = True
    batch_size: int = option(1024, at_least(1))

    def __post_init__(self) -> None:
        check_fields(self, "resolve")
        if self.ipopt is None and not self.rollouts:
            raise ConfigError("resolve: no candidates (ipopt is None and rollouts is off)")


@dataclass(frozen=True)
class Resolved:
    """What :func:`resolve_unsatisfied` did.

    Attributes
    ----------
    optimal
        The new optimal set: the input's rows, the replaced ones exchanged, same dtypes.
    rows
        The row numbers solved again, shape (R,), int64.
    replaced
        The row numbers whose solution was replaced (a subset of ``rows``), shape (K,).
    satisfied_before, satisfied_after
        The satisfied fraction of the input and of ``optimal``.
    seconds
        Wall time of the whole call.
    """

    optimal: OptimalSet
    rows: np.ndarray
    replaced: np.ndarray
    satisfied_before: float
    satisfied_after: float
    seconds: float

    @property
    def improved(self) -> int:
        """How many rows were replaced (each by a solution of higher robustness)."""
        return len(self.replaced)

    def summary(self) -> dict[str, Any]:
        """The numbers as a JSON-serialisable dict (not the optimal set)."""
        return {
            "rows": len(self.optimal),
            "resolved": len(self.rows),
            "improved": self.improved,
            "satisfied_before": self.satisfied_before,
            "satisfied_after": self.satisfied_after,
            "seconds": self.seconds,
        }


def named_controllers(
    controllers: Sequence[Controller] | Mapping[str, Controller],
) -> dict[str, Controller]:
    """The controllers by name: a mapping's keys, or a sequence's positions ``"0"``, ...

    Raises
    ------
    ValueError
        When there is none.
    TypeError
        For something that is not a :class:`~stlsynth.models.Controller`.
    """
    if isinstance(controllers, Mapping):
        named = {str(k): c for k, c in controllers.items()}
    else:
        named = {str(i): c for i, c in enumerate(controllers)}
    if not named:
        raise ValueError("resolve_unsatisfied needs at least one controller, got none")
    for name, c in named.items():
        if not isinstance(c, Controller):
            raise TypeError(f"controller {name!r} is a {type(c).__name__}, not a Controller")
    return named


def _check_fits(scenario: Scenario, name: str, controller: Controller) -> None:
    """Refuse a controller whose architecture declares another ``n_x`` or ``n_u``."""
    system = scenario.system
    arch = controller.architecture()
    for key, want in (("n_x", system.n_x), ("n_u", system.n_u)):
        if key in arch and arch[key] != want:
            raise ValueError(
                f"controller {name!r} is for a system of {key} = {arch[key]}, but the "
                f"scenario's system has {key} = {want}"
            )


def policy_controls(
    scenario: Scenario,
    controller: Controller,
    x0: np.ndarray,
    params: np.ndarray,
    batch_size: int = 1024,
    name: str = "",
) -> np.ndarray:
    """The controls of ``controller``'s closed-loop rollouts, without gradients.

    Parameters
    ----------
    scenario
        Gives the system and the horizon T.
    controller
        Rolled out in its own dtype and device (float32 as trained).
    x0, params
        The instances, shapes (B, n_x) and (B, N_rows, width).
    batch_size
        Instances rolled out at once.
    name
        The controller's name in errors.

    Returns
    -------
    np.ndarray
        Controls (B, T, n_u), float64.

    Raises
    ------
    ValueError
        Naming the controller, when it does not fit the scenario's system.
    """
    _check_fits(scenario, name, controller)
    system, T = scenario.system, scenario.horizon
    parts = []
    for lo in range(0, len(x0), batch_size):
        try:
            with torch.no_grad():
                _, U = rollout(
                    controller, system, x0[lo : lo + batch_size], params[lo : lo + batch_size], T
                )
        except (RuntimeError, IndexError, ValueError) as exc:
            raise ValueError(
                f"controller {name!r} cannot drive the scenario's system "
                f"(n_x = {system.n_x}, n_u = {system.n_u}): {' '.join(str(exc).split())}"
            ) from None
        parts.append(U.detach().cpu().to(torch.float64).numpy())
    U = np.concatenate(parts) if parts else np.zeros((0, T, system.n_u))
    if U.shape[1:] != (T, system.n_u):
        raise ValueError(
            f"controller {name!r} gives controls of shape {U.shape[1:]} per instance, "
            f"not ({T}, {system.n_u})"
        )
    return U


def resolve_unsatisfied(
    scenario: Scenario,
    optimal: OptimalSet,
    controllers: Sequence[Controller] | Mapping[str, Controller],
    options: ResolveOptions = ResolveOptions(),
) -> Resolved:
    """Solve the unsatisfied rows of ``optimal`` again from the controllers' rollouts.

    For every chosen row (``options.rows``, at most ``options.limit``), each controller is
    rolled out from the row's ``(x0, params)``; the candidates are the rollouts, scored
    exactly in float64 (with ``options.rollouts``), and IPOPT's best solution from the
    rollouts' controls as starts ``"policy:<name>"`` (with ``options.ipopt``). Among the
    candidates whose exact robustness is higher than the row's stored one, the one of
    lowest exact objective replaces the row: ``start`` ``"policy:<name>"``, ``method``
    ``"ipopt"`` or ``"rollout"``, ``solve_time`` the stored one plus the time spent on
    the row. Other rows are kept bit for bit.

    Parameters
    ----------
    scenario
        The problem family ``optimal`` was solved for.
    optimal
        The optimal set, N rows: ``x0`` (N, n_x), ``params`` (N, N_rows, width), ``U``
        (N, T, n_u).
    controllers
        Trained controllers of ``scenario``'s system: a sequence (named ``"0"``, ``"1"``,
        ...) or a mapping from name to controller.
    options
        What is solved again and how.

    Returns
    -------
    Resolved
        The new optimal set, the rows solved again and replaced, the satisfied fractions.

    Raises
    ------
    ValueError, TypeError
        Naming what is wrong: no controller, something not a Controller (``TypeError``),
        a controller or ``optimal`` that does not fit the scenario's system or horizon.
    """
    t0 = time.perf_counter()
    named = named_controllers(controllers)
    _check_set(scenario, optimal)
    rows = _chosen_rows(optimal, options)
    if len(rows):
        kept = _resolve_rows(scenario, optimal, rows, named, options)
    else:  # nothing to solve: the controllers are still checked, on one row
        for n, c in named.items():
            policy_controls(scenario, c, optimal.x0[:1], optimal.params[:1], name=n)
        kept = {}
    new = replace_rows(optimal, kept)
    return Resolved(
        optimal=new,
        rows=rows,
        replaced=np.array(sorted(kept), dtype=np.int64),
        satisfied_before=_fraction(optimal.satisfied),
        satisfied_after=_fraction(new.satisfied),
        seconds=time.perf_counter() - t0,
    )


def _resolve_rows(
    scenario: Scenario,
    optimal: OptimalSet,
    rows: np.ndarray,
    named: Mapping[str, Controller],
    options: ResolveOptions,
) -> dict[int, SolveResult]:
    """The replacement of each of ``rows`` (R,) that found one, by row number."""
    t0 = time.perf_counter()
    x0, params = optimal.x0[rows], optimal.params[rows]
    guesses = {
        f"policy:{n}": policy_controls(scenario, c, x0, params, options.batch_size, n)
        for n, c in named.items()
    }
    scored = {k: evaluate_controls(scenario, x0, params, U) for k, U in guesses.items()}
    share = (time.perf_counter() - t0) / len(rows)  # the rollouts' time, per row
    solver = IpoptSolver(scenario, options.ipopt) if options.ipopt is not None else None
    kept: dict[int, SolveResult] = {}
    for j, r in enumerate(rows):
        t_row = time.perf_counter()
        candidates = []
        if solver is not None:
            starts = {k: U[j] for k, U in guesses.items()}
            candidates.append(solver.solve(x0[j], params[j], guesses=starts))
        if options.rollouts:
            candidates += [_rollout_result(k, [a[j] for a in s]) for k, s in scored.items()]
        best = _better(candidates, float(optimal.robustness[r]))
        if best is not None:
            spent = float(optimal.solve_time[r]) + share + time.perf_counter() - t_row
            kept[int(r)] = dataclasses.replace(best, solve_time=spent)
    return kept


def _fraction(mask: np.ndarray) -> float:
    return float(np.mean(mask)) if len(mask) else 0.0


def _check_set(scenario: Scenario, optimal: OptimalSet) -> None:
    """Refuse an optimal set of another system's sizes or another horizon."""
    system, T = scenario.system, scenario.horizon
    if optimal.x0.shape[1:] != (system.n_x,) or optimal.U.shape[1:] != (T, system.n_u):
        raise ValueError(
            f"the optimal set has x0 {optimal.x0.shape} and U {optimal.U.shape}, but the "
            f"scenario needs (N, {system.n_x}) and (N, {T}, {system.n_u})"
        )


def _chosen_rows(optimal: OptimalSet, options: ResolveOptions) -> np.ndarray:
    """The rows to solve again, in order, at most ``options.limit``; shape (R,), int64."""
    mask = optimal.failed if options.rows == "failed" else ~optimal.satisfied
    rows = np.flatnonzero(np.asarray(mask, dtype=bool)).astype(np.int64)
    return rows if options.limit is None else rows[: options.limit]


def _rollout_result(start: str, scored: list[np.ndarray]) -> SolveResult:
    """A rollout's exact ``(U, X, robustness, cost, objective)`` as a candidate."""
    U, X, rho, cost, obj = scored
    return SolveResult(
        X=X,
        U=U,
        robustness=float(rho),
        control_cost=float(cost),
        objective=float(obj),
        status=ROLLOUT,
        failed=False,
        iterations=0,
        solve_time=0.0,
        method=ROLLOUT,
        start=start,
        starts=(),
    )


def _better(candidates: list[SolveResult], stored: float) -> SolveResult | None:
    """Of the usable candidates of robustness above ``stored``, the lowest objective."""
    better = [c for c in candidates if not c.failed and c.robustness > stored]
    return min(better, key=lambda c: c.objective) if better else None


def replace_rows(optimal: OptimalSet, results: Mapping[int, SolveResult]) -> OptimalSet:
    """``optimal`` with row ``r`` replaced by ``results[r]``; the arrays keep their dtypes
    (a string field's width grows to fit); every other row is kept bit for bit."""
    if not results:
        return optimal
    fields_ = {}
    for f in dataclasses.fields(SolveResult):
        if not hasattr(optimal, f.name):
            continue
        old = getattr(optimal, f.name)
        if old.dtype.kind == "U":
            values = old.tolist()
            for r, res in results.items():
                values[r] = getattr(res, f.name)
            fields_[f.name] = np.array(values, dtype=str)
        else:
            new = old.copy()
            for r, res in results.items():
                new[r] = getattr(res, f.name)
            fields_[f.name] = new
    return dataclasses.replace(optimal, **fields_)
