"""The per-instance optimal-control problem (paper eq. (12)) with CasADi and IPOPT.

Multiple shooting: the NLP's variables are the states ``X`` (T+1, n_x) and controls ``U``
(T, n_u), with the dynamics as equality constraints and the control bounds as variable
bounds. The initial state and the obstacle parameters are NLP parameters, so the solver is
built once and reused for every instance and start. The objective is

    -rho_smooth(spec(params), X) + gamma * sum_k sqrt(u_k^T R u_k + eps)

Because the problem has several local optima (which transit region, which side of each
obstacle), each instance is solved from several initial guesses and the solution with the
best *exact* objective, recomputed on the rolled-out controls, is kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import casadi
import numpy as np
import torch

from stlsynth.scenarios import Scenario
from stlsynth.stl import Smooth, to_casadi
from stlsynth.stl.casadi import robustness_tree
from stlsynth.systems import trajectory
from stlsynth.trajopt.common import random_controls
from stlsynth.trajopt.epigraph import build_epigraph
from stlsynth.trajopt.result import SolveResult, StartResult, evaluate_controls, failed_result
from stlsynth.validation import FieldError, at_least, between, check_fields, option, positive

__all__ = ["IpoptOptions", "IpoptSolver"]

_OK_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class IpoptOptions:
    """Options of :class:`IpoptSolver`.

    Parameters
    ----------
    formulation
        ``"smooth"`` (log-sum-exp robustness in the objective) or ``"epigraph"`` (maximise a
        variable ``r`` under an exact, smooth encoding of ``r <= rho``; see
        :mod:`stlsynth.trajopt.epigraph`).
    temperature
        Log-sum-exp temperature of the smooth robustness in the objective.
    control_eps
        ``eps`` under the square root of the control cost (its gradient at ``u = 0``).
    max_iter, tol, acceptable_tol
        IPOPT's iteration limit and tolerances.
    zero_start, heuristic_starts, random_starts
        Which initial guesses to solve from: zero control, the scenario's homotopy-aware
        guesses (one per transit region and obstacle side), and this many random controls.
    random_scale
        Random starts draw each control uniformly in ``random_scale`` times its range.
    max_starts
        At most this many starts per instance (heuristic ones first, then zero, then random).
    """

    formulation: Literal["smooth", "epigraph"] = "smooth"
    temperature: float = option(10.0, positive())
    control_eps: float = option(1e-4, positive())
    max_iter: int = option(500, at_least(1))
    tol: float = option(1e-6, positive())
    acceptable_tol: float = option(1e-4, positive())
    zero_start: bool = True
    heuristic_starts: bool = True
    random_starts: int = option(1, at_least(0))
    random_scale: float = option(0.3, between(0, 1, lo_open=True))
    max_starts: int = option(12, at_least(1))

    def __post_init__(self) -> None:
        check_fields(self, "ipopt")
        if not (self.zero_start or self.heuristic_starts or self.random_starts):
            raise FieldError(
                "",
                "no starts enabled (zero, heuristic and random are all off)",
                "ipopt",
                colon=True,
            )


class IpoptSolver:
    """Multi-start IPOPT for one scenario.

    Parameters
    ----------
    scenario
        The problem family.
    options
        Solver options.
    """

    method = "ipopt"

    def __init__(self, scenario: Scenario, options: IpoptOptions = IpoptOptions()):
        self.scenario = scenario
        self.options = options
        self._solver: Any = None

    def _build(self) -> Any:
        sc, opt = self.scenario, self.options
        T, nx, nu = sc.horizon, sc.system.n_x, sc.system.n_u
        n_obs = getattr(sc, "n_obstacles", 0)
        X = casadi.SX.sym("X", T + 1, nx)
        U = casadi.SX.sym("U", T, nu)
        x0 = casadi.SX.sym("x0", nx)
        P = casadi.SX.sym("P", max(n_obs, 1), 3)
        spec = sc.spec(P[:n_obs, :])
        cost = sc.control_cost_casadi(U, opt.control_eps)
        g = [X[0, :].T - x0]
        for k in range(T):
            g.append(X[k + 1, :].T - sc.system.step_casadi(X[k, :].T, U[k, :].T))
        n_dyn = (T + 1) * nx
        lbg, ubg = [0.0] * n_dyn, [0.0] * n_dyn
        lo, hi = np.asarray(sc.system.u_min), np.asarray(sc.system.u_max)
        lbx = [np.full((T + 1) * nx, -np.inf), np.repeat(lo, T)]
        ubx = [np.full((T + 1) * nx, np.inf), np.repeat(hi, T)]
        w = [casadi.vec(X), casadi.vec(U)]
        guess = None
        if opt.formulation == "epigraph":
            epi = build_epigraph(robustness_tree(spec, X))
            w.append(casadi.vertcat(*epi.variables))
            g.extend(epi.g)
            lbg += epi.g_lower
            ubg += epi.g_upper
            lbx.append(np.asarray(epi.lower))
            ubx.append(np.asarray(epi.upper))
            f = -epi.r + sc.gamma * cost
            guess = casadi.Function("epigraph_guess", [X, P], [casadi.vertcat(*epi.guesses)])
        else:
            f = -to_casadi(spec, X, Smooth(opt.temperature)) + sc.gamma * cost
        nlp = {
            "x": casadi.vertcat(*w),
            "p": casadi.vertcat(x0, casadi.vec(P)),
            "f": f,
            "g": casadi.vertcat(*g),
        }
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": opt.max_iter,
            "tol": opt.tol,
            "acceptable_tol": opt.acceptable_tol,
        }
        solver = casadi.nlpsol(
            "stl_ocp", "ipopt", nlp, {"expand": True, "print_time": False, "ipopt": ipopt}
        )
        bounds = (np.concatenate(lbx), np.concatenate(ubx), np.asarray(lbg), np.asarray(ubg))
        return solver, bounds, guess

    @property
    def solver(self) -> Any:
        """The CasADi NLP solver (built on first use)."""
        if self._solver is None:
            self._solver = self._build()
        return self._solver

    def starts(self, x0: np.ndarray, params: np.ndarray, rng: np.random.Generator) -> dict:
        """The initial control guesses for one instance, by name, at most ``max_starts``."""
        sc, opt = self.scenario, self.options
        guesses = sc.initial_guesses(x0, params)
        out: dict[str, np.ndarray] = {}
        if opt.heuristic_starts:
            out.update({k: v for k, v in guesses.items() if k != "zero"})
        if opt.zero_start:
            out["zero"] = np.zeros((sc.horizon, sc.system.n_u))
        rand = random_controls(sc.system, sc.horizon, rng, opt.random_starts, opt.random_scale)
        for i, u in enumerate(rand):
            out[f"random{i}"] = u
        names = list(out)[: opt.max_starts]
        return {k: out[k] for k in names}

    def solve(
        self,
        x0: np.ndarray,
        params: np.ndarray,
        rng: np.random.Generator | None = None,
        guesses: dict[str, np.ndarray] | None = None,
    ) -> SolveResult:
        """Solve one instance from every start and keep the best exact objective.

        Parameters
        ----------
        x0
            Initial state, shape (n_x,).
        params
            Obstacles, shape (N_obs, 3).
        rng
            Random generator for the random starts (default: seeded with 0).
        guesses
            Initial control sequences (T, n_u) by name, instead of :meth:`starts`.

        Returns
        -------
        SolveResult
            ``failed`` is True, with zero controls, when every start raised.
        """
        rng = rng if rng is not None else np.random.default_rng(0)
        x0 = np.asarray(x0, dtype=np.float64)
        params = np.asarray(params, dtype=np.float64)
        guesses = guesses if guesses is not None else self.starts(x0, params, rng)
        t_start = time.perf_counter()
        solver, (lbx, ubx, lbg, ubg), guess = self.solver
        sc = self.scenario
        T, nx = sc.horizon, sc.system.n_x
        # vec(P) of the NLP is column-major, i.e. params transposed and flattened.
        pvec = params.reshape(-1, 3).T.reshape(-1) if params.size else np.zeros(3)
        p = np.concatenate([x0, pvec])
        candidates, records = [], []
        for name, u_guess in guesses.items():
            t0 = time.perf_counter()
            try:
                with torch.no_grad():
                    xg = trajectory(
                        sc.system, torch.as_tensor(x0[None]), torch.as_tensor(u_guess[None])
                    )
                parts = [xg[0].numpy().reshape(-1, order="F"), u_guess.reshape(-1, order="F")]
                if guess is not None:
                    pmat = pvec.reshape(3, -1).T if params.size else np.zeros((1, 3))
                    parts.append(np.asarray(guess(xg[0].numpy(), pmat)).ravel())
                w0 = np.concatenate(parts)
                sol = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
                stats = solver.stats()
                w = np.asarray(sol["x"]).ravel()
                nu = sc.system.n_u
                u = w[(T + 1) * nx : (T + 1) * nx + T * nu].reshape(T, nu, order="F")
                status = str(stats.get("return_status", "unknown"))
                iters = int(stats.get("iter_count", -1))
                if np.all(np.isfinite(u)):
                    candidates.append((name, u, status, iters))
                else:
                    status = f"{status} (non-finite solution)"
                records.append([name, status, iters, time.perf_counter() - t0])
            except Exception as exc:  # a failed start is recorded, never fatal
                records.append(
                    [name, f"error: {type(exc).__name__}: {exc}", 0, time.perf_counter() - t0]
                )
        return _best(
            sc, x0, params, candidates, records, time.perf_counter() - t_start, self.method
        )


def _best(
    sc: Scenario,
    x0: np.ndarray,
    params: np.ndarray,
    candidates: list,
    records: list,
    elapsed: float,
    method: str,
) -> SolveResult:
    """Score every candidate exactly and keep the best objective."""
    objectives: dict[str, float] = {}
    if candidates:
        U, X, rho, cost, obj = evaluate_controls(
            sc,
            np.repeat(x0[None], len(candidates), 0),
            np.repeat(params[None], len(candidates), 0),
            np.stack([c[1] for c in candidates]),
        )
        objectives = {c[0]: float(o) for c, o in zip(candidates, obj)}
    starts = tuple(
        StartResult(name, status, iters, float(t), objectives.get(name, float("inf")))
        for name, status, iters, t in records
    )
    if not candidates:
        status = records[0][1] if records else "error: no starts"
        return failed_result(sc, method, status, elapsed, starts)
    i = int(np.argmin(obj))
    name, _, status, iters = candidates[i]
    return SolveResult(
        X=X[i],
        U=U[i],
        robustness=float(rho[i]),
        control_cost=float(cost[i]),
        objective=float(obj[i]),
        status=status,
        failed=False,
        iterations=iters,
        solve_time=elapsed,
        method=method,
        start=name,
        starts=starts,
    )
