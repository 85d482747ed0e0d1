"""Receding-horizon IPOPT: the optimal-control problem solved again at every step.

A baseline for the learned controllers. At step 0 the instance is solved as the solve
stage solves it (:class:`~stlsynth.trajopt.IpoptSolver`, every start of its options, the
best exact objective kept): the open-loop plan (:func:`plan_open_loop`). From step 1 on,
the rest of the horizon is solved again from the measured state
(:class:`~stlsynth.trajopt.shrinking.ShrinkingHorizon`: the steps flown stay as flown),
warm-started from the previous plan shifted by one step, within a wall-time limit per step.
Of the new plan and the shifted one, the one whose predicted trajectory (the states
measured so far, then the model's) has the better exact objective is flown, so on an
undisturbed plant the closed loop's exact objective is never worse than the open-loop
plan's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.errors import SignalError
from stlsynth.options import IpoptOptions
from stlsynth.scenarios import Scenario
from stlsynth.seeding import instance_rng
from stlsynth.stl import Formula, robustness
from stlsynth.systems import trajectory
from stlsynth.trajopt.ipopt import IpoptSolver
from stlsynth.trajopt.result import evaluate_controls
from stlsynth.trajopt.shrinking import ShrinkingHorizon
from stlsynth.validation import at_most, check_fields, option, positive

__all__ = [
    "OpenLoopResult",
    "RecedingOptions",
    "RecedingResult",
    "Scored",
    "plan_open_loop",
    "receding_horizon",
]

START_STREAM = "solve-starts"
"""The random stream of the random starts: instance ``i``'s come from
``instance_rng(seed, START_STREAM, i)``, as in the solve stage."""


@dataclass(frozen=True)
class RecedingOptions:
    """Options of :func:`receding_horizon`.

    Parameters
    ----------
    step_seconds
        IPOPT's wall-time limit of each solve from step 1 on (it returns its last iterate
        when the time is up), > 0.
    ipopt
        The starts of the multi-start solve at step 0 (at most ``max_starts``: heuristic,
        zero, random) and, for every solve, the objective's temperature and control
        ``eps``, the iteration limit and the tolerances. The solves from step 1 on use
        the smooth formulation whatever ``formulation`` says.

    Raises
    ------
    FieldError
        For ``step_seconds <= 0`` (``receding.step_seconds must be > 0, ...``) or an
        ``ipopt`` that is not :class:`~stlsynth.options.IpoptOptions`.
    """

    step_seconds: float = option(0.05, positive(), at_most(1e6))
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)

    def __post_init__(self) -> None:
        check_fields(self, "receding")


@dataclass(frozen=True)
class Scored:
    """Trajectories of a batch of instances with their exact scores; the base of
    :class:`OpenLoopResult` and :class:`RecedingResult`.

    Attributes
    ----------
    states, controls
        States (B, T+1, n_x) and controls (B, T, n_u).
    robustness, objective
        Exact robustness and objective ``-rho + gamma * control cost`` (B,).
    """

    states: np.ndarray
    controls: np.ndarray
    robustness: np.ndarray
    objective: np.ndarray

    @property
    def satisfied(self) -> np.ndarray:
        """Exact robustness > 0, (B,)."""
        return self.robustness > 0


@dataclass(frozen=True)
class OpenLoopResult(Scored):
    """The open-loop plans of a batch of instances: the states (B, T+1, n_x) rolled out
    from ``x0`` on the model, the controls (B, T, n_u), their exact ``robustness`` and
    ``objective`` (B,) (:class:`Scored`), and:

    Attributes
    ----------
    seconds
        Wall time of each plan (B,): every start of the multi-start solve.
    status
        IPOPT's status of the kept start (B,); an instance no start solved flies zero
        controls, its status that of its first start.
    """

    seconds: np.ndarray
    status: np.ndarray


@dataclass(frozen=True)
class RecedingResult(Scored):
    """Episodes of the receding-horizon controller: the states flown (B, T+1, n_x),
    measured on the plant, the controls applied (B, T, n_u), their exact ``robustness``
    and ``objective`` (B,) (:class:`Scored`), and:

    Attributes
    ----------
    step_seconds
        Wall time of each control step (B, T): at step 0 the open-loop plan's (every
        start), after that the re-solve and the choice between the plans.
    replanned
        Whether each step flew the plan solved at that step (B, T) (always at step 0);
        ``False``: the previous plan, shifted, predicted an exact objective at least as
        good, or the solve failed.
    """

    step_seconds: np.ndarray
    replanned: np.ndarray

    @property
    def first_seconds(self) -> np.ndarray:
        """Wall time of step 0, the multi-start plan (B,)."""
        return self.step_seconds[:, 0]


def plan_open_loop(
    scenario: Scenario,
    instances: Instances,
    options: IpoptOptions | None = None,
    seed: int = 0,
) -> OpenLoopResult:
    """The multi-start IPOPT plan of every instance, as the solve stage makes it.

    Parameters
    ----------
    scenario
        The problem family.
    instances
        ``x0`` (B, n_x), ``params`` (B, N_rows, width) and their numbers ``index`` (B,).
    options
        The solver's options (default :class:`~stlsynth.options.IpoptOptions`).
    seed
        Instance ``i``'s random starts come from ``instance_rng(seed, "solve-starts",
        index[i])``.
    """
    solver = IpoptSolver(scenario, options if options is not None else IpoptOptions())
    controls, seconds, status = [], [], []
    for x0, params, i in zip(instances.x0, instances.params, instances.index, strict=True):
        result = solver.solve(x0, params, instance_rng(seed, START_STREAM, int(i)))
        controls.append(result.U)
        seconds.append(result.solve_time)
        status.append(result.status)
    U, X, rho, _, objective = evaluate_controls(
        scenario, instances.x0, instances.params, np.stack(controls)
    )
    return OpenLoopResult(X, U, rho, objective, np.array(seconds), np.array(status))


def receding_horizon(
    scenario: Scenario,
    instances: Instances,
    options: RecedingOptions | None = None,
    *,
    seed: int = 0,
    plans: OpenLoopResult | None = None,
    disturbances: np.ndarray | None = None,
) -> RecedingResult:
    """Fly every instance with IPOPT re-solved at every step.

    Parameters
    ----------
    scenario
        The problem family; its system is the model and, plus ``disturbances``, the plant.
    instances
        ``x0`` (B, n_x), ``params`` (B, N_rows, width), ``index`` (B,).
    options
        The per-step time limit and the solver's options (default
        :class:`RecedingOptions`).
    seed
        The random starts of step 0, as in :func:`plan_open_loop`.
    plans
        The open-loop plans of the same instances made with ``options.ipopt``
        (:func:`plan_open_loop`): step 0 flies them and counts their seconds instead of
        solving again. Default: made here.
    disturbances
        Added to the plant's state after each step (B, T, n_x); default none.

    Returns
    -------
    RecedingResult
        The flown episodes, scored exactly.

    Raises
    ------
    SignalError
        When ``plans`` or ``disturbances`` do not fit the instances.
    """
    T, n = scenario.horizon, len(instances)
    options = options if options is not None else RecedingOptions()
    if plans is None:
        plans = plan_open_loop(scenario, instances, options.ipopt, seed)
    if plans.controls.shape[:2] != (n, T):
        raise SignalError(f"plans must hold {n} plans of {T} steps, got {plans.controls.shape}")
    w = np.zeros((n, T, scenario.system.n_x)) if disturbances is None else disturbances
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (n, T, scenario.system.n_x):
        raise SignalError(f"disturbances must be {(n, T, scenario.system.n_x)}, got {w.shape}")
    shrinking = ShrinkingHorizon(scenario, options.step_seconds, options.ipopt)
    episodes = [
        _episode(scenario, shrinking, instances.x0[i], instances.params[i], plans, i, w[i])
        for i in range(n)
    ]
    X, U, seconds, replanned = (np.stack([e[j] for e in episodes]) for j in range(4))
    with torch.no_grad():
        rho = robustness(scenario.spec(torch.as_tensor(instances.params)), torch.as_tensor(X))
        objective = scenario.objective(rho, scenario.control_cost(torch.as_tensor(U)))
    return RecedingResult(X, U, rho.numpy(), objective.numpy(), seconds, replanned)


def _episode(
    scenario: Scenario,
    shrinking: ShrinkingHorizon,
    x0: np.ndarray,
    params: np.ndarray,
    plans: OpenLoopResult,
    i: int,
    w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One instance flown: states (T+1, n_x), controls (T, n_u), step seconds (T,) and
    whether each step flew its own plan (T,)."""
    T, system = scenario.horizon, scenario.system
    spec = scenario.spec(torch.as_tensor(np.repeat(params[None], 2, 0)))
    states, applied = [np.asarray(x0, dtype=np.float64)], []
    plan = plans.controls[i]
    seconds, replanned = [float(plans.seconds[i])], [True]
    for k in range(T):
        if k > 0:
            start = time.perf_counter()
            plan, fresh = _replan(scenario, shrinking, spec, states, applied, params, plan[1:])
            seconds.append(time.perf_counter() - start)
            replanned.append(fresh)
        with torch.no_grad():
            x = system.step(torch.as_tensor(states[-1])[None], torch.as_tensor(plan[:1]))
        states.append(x[0].numpy() + w[k])
        applied.append(plan[0])
    return np.stack(states), np.stack(applied), np.array(seconds), np.array(replanned)


def _replan(
    scenario: Scenario,
    shrinking: ShrinkingHorizon,
    spec: Formula,
    states: list[np.ndarray],
    applied: list[np.ndarray],
    params: np.ndarray,
    shifted: np.ndarray,
) -> tuple[np.ndarray, bool]:
    """The plan (T - k, n_u) to fly from step ``k = len(applied)``: the shrinking-horizon
    solve from the measured ``states`` (k+1, n_x) warm-started from ``shifted``, or
    ``shifted`` itself when it predicts an exact objective at least as good (or the solve
    failed); and whether it is the new solve."""
    try:
        solved = shrinking.solve(np.stack(states), np.stack(applied), params, shifted).controls
    except Exception:  # a failed solve leaves the previous plan in force
        return shifted, False
    if not np.all(np.isfinite(solved)):
        return shifted, False
    candidates = torch.as_tensor(np.stack([solved, shifted]))
    past = torch.as_tensor(np.stack(states))
    with torch.no_grad():
        ahead = trajectory(scenario.system, past[-1:].expand(2, -1), candidates)[:, 1:]
        X = torch.cat([past[None].expand(2, -1, -1), ahead], dim=1)
        U = torch.cat([torch.as_tensor(np.stack(applied))[None].expand(2, -1, -1), candidates], 1)
        objective = scenario.objective(robustness(spec, X), scenario.control_cost(U))
    if objective[0] <= objective[1]:
        return solved, True
    return shifted, False
