"""The rest of the horizon solved from the current step, the steps so far kept as flown.

A runtime's last resort when no controller is predicted to satisfy the specification: the
optimal-control problem of :mod:`stlsynth.trajopt.ipopt` (smooth formulation, paper eq.
(12)) over the whole horizon, with the controls applied so far fixed by their bounds,
warm-started from a predicted trajectory and stopped at a wall time. A disturbed plant
need not have followed the model, so the dynamics carry a parameter ``D`` (T, n_x):
``X[k+1] = f(X[k], U[k]) + D[k]``, the measured deviation on the steps flown (so the
states there are those measured) and zero on the steps to come. The NLP is built once per
scenario.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.options import IpoptOptions
from stlsynth.scenarios import Scenario
from stlsynth.stl import Smooth, to_casadi
from stlsynth.trajopt.ipopt import ipopt_settings

__all__ = ["ShrinkingHorizon", "ShrinkingSolution"]


@dataclass(frozen=True)
class ShrinkingSolution:
    """A solve from step ``k``: the controls (T - k, n_u) from there on, the whole
    trajectory (T+1, n_x) of the NLP's solution (the states measured up to ``k``, then
    those of the model), IPOPT's status and the wall seconds."""

    controls: np.ndarray
    states: np.ndarray
    status: str
    seconds: float


class ShrinkingHorizon:
    """IPOPT on the steps left of a scenario's horizon.

    Parameters
    ----------
    scenario
        Gives the system, horizon, specification and control cost.
    seconds
        IPOPT's wall-time limit per solve; it returns its last iterate when the time is up.
    options
        The objective's temperature and control ``eps``, and IPOPT's iteration limit and
        tolerances (default :class:`~stlsynth.options.IpoptOptions`).
    """

    def __init__(self, scenario: Scenario, seconds: float, options: IpoptOptions | None = None):
        self.scenario, self.seconds = scenario, float(seconds)
        self.options = options if options is not None else IpoptOptions()
        self._solver, self._bounds = self._build()

    def _build(self) -> tuple[Any, tuple[np.ndarray, np.ndarray]]:
        sc, opt = self.scenario, self.options
        T, nx, nu = sc.horizon, sc.system.n_x, sc.system.n_u
        n_obs, n_param = sc.params_shape()
        X, U = casadi.SX.sym("X", T + 1, nx), casadi.SX.sym("U", T, nu)
        x0, D = casadi.SX.sym("x0", nx), casadi.SX.sym("D", T, nx)
        P = casadi.SX.sym("P", max(n_obs, 1), n_param)
        g = [X[0, :].T - x0]
        for k in range(T):
            g.append(X[k + 1, :].T - sc.system.step_casadi(X[k, :].T, U[k, :].T) - D[k, :].T)
        f = -to_casadi(sc.spec(P[:n_obs, :]), X, Smooth(opt.temperature))
        f = f + sc.gamma * sc.control_cost_casadi(U, opt.control_eps)
        nlp = {"x": casadi.vertcat(casadi.vec(X), casadi.vec(U)), "f": f}
        nlp["p"] = casadi.vertcat(x0, casadi.vec(P), casadi.vec(D))
        nlp["g"] = casadi.vertcat(*g)
        ipopt = {**ipopt_settings(opt), "max_wall_time": self.seconds}
        options = {"expand": True, "print_time": False, "ipopt": ipopt}
        solver = casadi.nlpsol("shrinking_horizon", "ipopt", nlp, options)
        lo, hi = np.asarray(sc.system.u_min, float), np.asarray(sc.system.u_max, float)
        return solver, (lo, hi)

    def solve(self, states: Any, controls: Any, params: Any, guess: Any) -> ShrinkingSolution:
        """The controls from step ``k`` on.

        Parameters
        ----------
        states
            The states measured so far (k+1, n_x), the current one last.
        controls
            The controls applied so far (k, n_u).
        params
            The environment (N_rows, width), taken as it is now for the whole horizon.
        guess
            Controls (T - k, n_u) to start from (a predicted trajectory's).
        """
        start = time.perf_counter()
        sc = self.scenario
        T, nx, nu = sc.horizon, sc.system.n_x, sc.system.n_u
        states, controls = np.asarray(states, float), np.asarray(controls, float)
        guess = np.asarray(guess, float)
        k = len(controls)
        with torch.no_grad():
            xs, us = torch.as_tensor(states), torch.as_tensor(controls)
            model = sc.system.step(xs[:k], us).numpy() if k else np.zeros((0, nx))
            rest = [xs[k : k + 1]]
            for u in torch.as_tensor(guess):
                rest.append(sc.system.step(rest[-1], u[None]))
        D = np.zeros((T, nx))
        D[:k] = states[1:] - model
        X0 = np.concatenate([states, torch.cat(rest[1:]).numpy()]) if k < T else states
        U0 = np.concatenate([controls, guess])
        lbx, ubx = self._variable_bounds(states, controls)
        n_obs, n_param = sc.params_shape()
        P = np.asarray(params, float).reshape(-1, n_param) if n_obs else np.zeros((1, n_param))
        p = np.concatenate([states[0], P.T.reshape(-1), D.T.reshape(-1)])
        w0 = np.concatenate([X0.reshape(-1, order="F"), U0.reshape(-1, order="F")])
        n_g = (T + 1) * nx
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=np.zeros(n_g), ubg=np.zeros(n_g))
        w = np.asarray(sol["x"]).ravel()
        X = w[: (T + 1) * nx].reshape(T + 1, nx, order="F")
        U = w[(T + 1) * nx :].reshape(T, nu, order="F")
        U = np.clip(U, *self._bounds)  # IPOPT may end a hair outside its bounds
        status = str(self._solver.stats().get("return_status", "unknown"))
        return ShrinkingSolution(U[k:], X, status, time.perf_counter() - start)

    def _variable_bounds(
        self, states: np.ndarray, controls: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The controls applied fixed (the dynamics then give the states flown), the rest
        free within the control bounds; column-major, as the variables are."""
        T, nx = self.scenario.horizon, self.scenario.system.n_x
        k = len(controls)
        xlo, xhi = np.full((T + 1, nx), -np.inf), np.full((T + 1, nx), np.inf)
        ulo, uhi = np.tile(self._bounds[0], (T, 1)), np.tile(self._bounds[1], (T, 1))
        ulo[:k] = uhi[:k] = controls
        flat = [a.reshape(-1, order="F") for a in (xlo, ulo, xhi, uhi)]
        return np.concatenate(flat[:2]), np.concatenate(flat[2:])
