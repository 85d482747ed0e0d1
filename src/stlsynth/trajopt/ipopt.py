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

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.options import IpoptOptions
from stlsynth.scenarios import Scenario
from stlsynth.stl import Smooth, to_casadi
from stlsynth.stl.casadi import robustness_tree
from stlsynth.systems import System, trajectory
from stlsynth.trajopt.common import Solver, random_controls
from stlsynth.trajopt.epigraph import build_epigraph
from stlsynth.trajopt.result import SolveResult, StartResult, best_result, error_status

__all__ = ["IpoptSolver", "Nlp", "ipopt_settings"]


@dataclass(frozen=True)
class Nlp:
    """The NLP of one scenario, built once and solved for every instance and start.

    Its variables are ``vec(X)`` (T+1, n_x), ``vec(U)`` (T, n_u) and, for the epigraph
    formulation, the epigraph variables; its parameters are ``x0`` (n_x,) and ``vec(P)`` of
    the obstacles ``P`` (max(N_rows, 1), width), both column-major.

    Attributes
    ----------
    ipopt
        IPOPT on the NLP: a CasADi function of the initial point ``x0``, the parameters
        ``p`` and the bounds.
    lbx, ubx
        Bounds of the variables, shape (n_w,).
    lbg, ubg
        Bounds of the constraints, shape (n_g,).
    epigraph_guess
        For the epigraph formulation, a CasADi function of ``X`` and ``P`` giving consistent
        initial values of the epigraph variables; ``None`` otherwise.
    """

    ipopt: Any
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    epigraph_guess: Any


def ipopt_settings(options: IpoptOptions) -> dict[str, Any]:
    """IPOPT's own options for ``options``: silent, its iteration limit and tolerances."""
    return {
        "print_level": 0,
        "sb": "yes",
        "max_iter": options.max_iter,
        "tol": options.tol,
        "acceptable_tol": options.acceptable_tol,
    }


def _dynamics(system: System, X: Any, U: Any, x0: Any) -> list:
    """The shooting constraints ``X[0] = x0`` and ``X[k+1] = f(X[k], U[k])``, as columns."""
    g = [X[0, :].T - x0]
    for k in range(U.shape[0]):
        g.append(X[k + 1, :].T - system.step_casadi(X[k, :].T, U[k, :].T))
    return g


def _obstacle_matrix(params: np.ndarray, n_param: int) -> np.ndarray:
    """The NLP parameter ``P`` for obstacles ``params``: (N_rows, width), or one zero row."""
    return params.reshape(-1, n_param) if params.size else np.zeros((1, n_param))


class IpoptSolver(Solver):
    """Multi-start IPOPT for one scenario.

    Constructed as :class:`~stlsynth.trajopt.common.Solver`, with :class:`IpoptOptions`.
    """

    method = "ipopt"

    def __init__(self, scenario: Scenario, options: IpoptOptions = IpoptOptions()):
        super().__init__(scenario, options)
        self._nlp: Nlp | None = None

    def _build(self) -> Nlp:
        sc, opt = self.scenario, self.options
        T, nx, nu = sc.horizon, sc.system.n_x, sc.system.n_u
        n_obs, n_param = sc.params_shape()
        X = casadi.SX.sym("X", T + 1, nx)
        U = casadi.SX.sym("U", T, nu)
        x0 = casadi.SX.sym("x0", nx)
        P = casadi.SX.sym("P", max(n_obs, 1), n_param)
        spec = sc.spec(P[:n_obs, :])
        cost = sc.control_cost_casadi(U, opt.control_eps)
        g = _dynamics(sc.system, X, U, x0)
        n_dyn = (T + 1) * nx
        lbg, ubg = [0.0] * n_dyn, [0.0] * n_dyn
        lo, hi = np.asarray(sc.system.u_min), np.asarray(sc.system.u_max)
        lbx = [np.full(n_dyn, -np.inf), np.repeat(lo, T)]
        ubx = [np.full(n_dyn, np.inf), np.repeat(hi, T)]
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
        nlp = {"x": casadi.vertcat(*w), "p": casadi.vertcat(x0, casadi.vec(P)), "f": f}
        nlp["g"] = casadi.vertcat(*g)
        bounds = (np.concatenate(lbx), np.concatenate(ubx), np.asarray(lbg), np.asarray(ubg))
        return Nlp(self._ipopt(nlp), *bounds, guess)

    def _ipopt(self, nlp: dict) -> Any:
        """IPOPT on ``nlp``, silent, with the options' iteration limit and tolerances."""
        options = {"expand": True, "print_time": False, "ipopt": ipopt_settings(self.options)}
        return casadi.nlpsol("stl_ocp", "ipopt", nlp, options)

    @property
    def nlp(self) -> Nlp:
        """The scenario's NLP (built on first use)."""
        if self._nlp is None:
            self._nlp = self._build()
        return self._nlp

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
            Obstacles, shape (N_rows, width).
        rng
            Random generator for the random starts (default: seeded with 0).
        guesses
            Initial control sequences (T, n_u) by name, instead of :meth:`starts`.

        Returns
        -------
        SolveResult
            ``failed`` is True, with zero controls, when no start gave a finite solution.
        """
        rng = rng if rng is not None else np.random.default_rng(0)
        x0 = np.asarray(x0, dtype=np.float64)
        params = np.asarray(params, dtype=np.float64)
        guesses = guesses if guesses is not None else self.starts(x0, params, rng)
        t_start = time.perf_counter()
        nlp = self.nlp
        controls: dict[str, np.ndarray] = {}
        starts: list[StartResult] = []
        for name, u_guess in guesses.items():
            u, start = self._solve_from(nlp, name, x0, params, u_guess)
            starts.append(start)
            if u is not None:
                controls[name] = u
        elapsed = time.perf_counter() - t_start
        return best_result(self.scenario, x0, params, controls, starts, elapsed, self.method)

    def _solve_from(
        self, nlp: Nlp, name: str, x0: np.ndarray, params: np.ndarray, u_guess: np.ndarray
    ) -> tuple[np.ndarray | None, StartResult]:
        """One local solve from controls ``u_guess``: the controls (T, n_u) it ended at
        (``None`` when it raised or ended non-finite) and its record."""
        t0 = time.perf_counter()
        try:
            u, status, iters = self._local_solve(nlp, x0, params, u_guess)
        except Exception as exc:  # a failed start is recorded, never fatal
            return None, StartResult(name, error_status(exc), 0, time.perf_counter() - t0, math.inf)
        finite = bool(np.all(np.isfinite(u)))
        if not finite:
            status = f"{status} (non-finite solution)"
        start = StartResult(name, status, iters, time.perf_counter() - t0, math.inf)
        return (u if finite else None), start

    def _local_solve(
        self, nlp: Nlp, x0: np.ndarray, params: np.ndarray, u_guess: np.ndarray
    ) -> tuple[np.ndarray, str, int]:
        """IPOPT from the rollout of ``u_guess``: the controls (T, n_u), status, iterations."""
        sc = self.scenario
        T, nx, nu = sc.horizon, sc.system.n_x, sc.system.n_u
        pmat = _obstacle_matrix(params, self.scenario.params_shape()[1])
        with torch.no_grad():
            xg = trajectory(sc.system, torch.as_tensor(x0[None]), torch.as_tensor(u_guess[None]))
        xg = xg[0].numpy()
        parts = [xg.reshape(-1, order="F"), u_guess.reshape(-1, order="F")]
        if nlp.epigraph_guess is not None:
            parts.append(np.asarray(nlp.epigraph_guess(xg, pmat)).ravel())
        # vec(P) of the NLP is column-major, i.e. the obstacles transposed and flattened.
        p = np.concatenate([x0, pmat.T.reshape(-1)])
        sol = nlp.ipopt(
            x0=np.concatenate(parts), p=p, lbx=nlp.lbx, ubx=nlp.ubx, lbg=nlp.lbg, ubg=nlp.ubg
        )
        stats = nlp.ipopt.stats()
        w = np.asarray(sol["x"]).ravel()
        u = w[(T + 1) * nx : (T + 1) * nx + T * nu].reshape(T, nu, order="F")
        return u, str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))
