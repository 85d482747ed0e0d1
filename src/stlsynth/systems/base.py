"""The discrete-time dynamical system interface: ``x_{k+1} = f(x_k, u_k)``."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.errors import SignalError

__all__ = ["System", "trajectory", "trajectory_casadi"]


class System(ABC):
    """A batched discrete-time system with box-bounded controls (abstract).

    Subclasses set ``n_x``, ``n_u``, ``u_min`` and ``u_max`` (tuples of floats) and implement
    :meth:`step` (torch, batched, differentiable) and :meth:`step_casadi` (one state).
    """

    n_x: int
    n_u: int
    u_min: tuple[float, ...]
    u_max: tuple[float, ...]
    #: Names of the state components, for plots and messages.
    state_names: tuple[str, ...] = ()
    #: Indices of the position in the state (the robot's place among the environment's
    #: objects: controller encodings, plots, distance costs).
    position_dims: tuple[int, ...] = (0, 1)
    #: Indices of angles in the state (controllers see their sine and cosine).
    angle_dims: tuple[int, ...] = ()
    #: Index of the heading angle of a planar vehicle, or ``None`` (controllers then also
    #: see the obstacles in the body frame).
    heading_dim: int | None = None

    @abstractmethod
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, n_x), ``u`` (B, n_u) -> next state (B, n_x)."""

    @abstractmethod
    def step_casadi(self, x: Any, u: Any) -> Any:
        """One step on CasADi columns: ``x`` (n_x, 1), ``u`` (n_u, 1) -> (n_x, 1)."""

    def position_hulls(self, x0: np.ndarray, steps: int) -> list[np.ndarray]:
        """Points whose convex hull contains every position reachable at steps 1, 2, ...

        An outer approximation of the reachable positions from ``x0`` (n_x,) under any
        admissible controls, which proves an instance infeasible when an obstacle covers
        it. Entry ``k - 1`` holds (V, len(position_dims)) points for step ``k``; the list
        may stop before ``steps``. The default is an empty list: nothing known.
        """
        return []

    def constant_control_positions(self, x0: np.ndarray, steps: int) -> np.ndarray:
        """The positions at steps 1 to ``steps`` of one admissible trajectory from ``x0``
        (n_x,): the constant control nearest zero within the bounds.

        Each lies in the hull of :meth:`position_hulls` for its step (it is reachable), so
        a position outside an obstacle shows at once that the hull is not inside it.

        Returns
        -------
        numpy.ndarray
            (steps, len(position_dims)), float64.
        """
        u = torch.tensor(np.clip(0.0, self.u_min, self.u_max), dtype=torch.float64)[None]
        x = torch.as_tensor(np.asarray(x0, float), dtype=torch.float64)[None]
        out = np.empty((steps, len(self.position_dims)))
        with torch.no_grad():
            for k in range(steps):
                x = self.step(x, u)
                out[k] = x[0, list(self.position_dims)].numpy()
        return out

    def track(self, x0: np.ndarray, positions: np.ndarray) -> np.ndarray | None:
        """Controls of a simple tracking law that follows planned positions (an initial
        guess for a local solver; obstacles are ignored).

        Parameters
        ----------
        x0
            Initial states (M, n_x).
        positions
            Planned positions (M, T+1, len(position_dims)).

        Returns
        -------
        numpy.ndarray or None
            Controls (M, T, n_u) inside the bounds, or ``None`` where the system has no
            such law (this default).
        """
        return None

    def u_bounds(self, like: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u_min, u_max)`` as tensors of shape (n_u,), on ``like``'s dtype and device."""
        dtype = like.dtype if like is not None else torch.float64
        device = like.device if like is not None else None
        lo = torch.tensor(self.u_min, dtype=dtype, device=device)
        hi = torch.tensor(self.u_max, dtype=dtype, device=device)
        return lo, hi

    def clip(self, u: torch.Tensor) -> torch.Tensor:
        """Controls projected onto the bounds, shape preserved."""
        lo, hi = self.u_bounds(u)
        return torch.maximum(torch.minimum(u, hi), lo)


def trajectory(system: System, x0: Any, controls: Any) -> torch.Tensor:
    """The states that open-loop controls drive the system through.

    Parameters
    ----------
    system
        The system.
    x0
        Initial states, shape (B, n_x).
    controls
        Shape (B, T, n_u).

    Returns
    -------
    torch.Tensor
        States, shape (B, T+1, n_x), ``X[:, 0] = x0``; differentiable in both inputs.
    """
    x = torch.as_tensor(x0)
    u = torch.as_tensor(controls, dtype=x.dtype, device=x.device)
    if x.ndim != 2 or x.shape[1] != system.n_x:
        raise SignalError(f"x0 must have shape (B, {system.n_x}), got {tuple(x.shape)}")
    if u.ndim != 3 or u.shape[0] != x.shape[0] or u.shape[2] != system.n_u:
        raise SignalError(
            f"controls must have shape ({x.shape[0]}, T, {system.n_u}), got {tuple(u.shape)}"
        )
    states = [x]
    for k in range(u.shape[1]):
        x = system.step(x, u[:, k])
        states.append(x)
    return torch.stack(states, dim=1)


def trajectory_casadi(system: System, x0: Any, controls: Any) -> Any:
    """The states (T+1, n_x) that a CasADi control matrix (T, n_u) drives the system through
    from ``x0`` (n_x,)."""
    if not isinstance(x0, (casadi.SX, casadi.MX, casadi.DM)):
        x0 = casadi.DM(np.asarray(x0, dtype=float))
    x = casadi.reshape(x0, system.n_x, 1)
    rows = [x.T]
    for k in range(controls.shape[0]):
        x = system.step_casadi(x, controls[k, :].T)
        rows.append(x.T)
    return casadi.vertcat(*rows)
