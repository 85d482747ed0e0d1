"""The paper's vehicle (eq. (20)), a double integrator and a unicycle."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.errors import ConfigError
from stlsynth.systems.base import System

__all__ = ["DoubleIntegrator", "Unicycle", "Vehicle"]


def _check_bounds(u_min: tuple[float, ...], u_max: tuple[float, ...], n_u: int, who: str) -> None:
    if len(u_min) != n_u or len(u_max) != n_u:
        raise ConfigError(f"{who}: u_min and u_max need {n_u} entries, got {u_min}, {u_max}")
    if any(lo >= hi for lo, hi in zip(u_min, u_max)):
        raise ConfigError(f"{who}: u_min {u_min} must be below u_max {u_max}")


@dataclass(frozen=True)
class Vehicle(System):
    """``x = [p1, p2, theta, v, omega]``, ``u = [F, tau]``, one step per unit time:
    ``x+ = x + [v cos theta, v sin theta, omega, F/m, tau/I]``.

    Parameters
    ----------
    mass, inertia
        ``m`` and ``I`` of the paper's Table I (10 and 100).
    u_min, u_max
        Control bounds ``[F, tau]`` (docs/scenario.md: ``[-2, 2]`` and ``[-10, 10]``).
    """

    mass: float = 10.0
    inertia: float = 100.0
    u_min: tuple[float, ...] = (-2.0, -10.0)
    u_max: tuple[float, ...] = (2.0, 10.0)

    n_x = 5
    n_u = 2
    state_names = ("p1", "p2", "theta", "v", "omega")
    position_dims = (0, 1)
    angle_dims = (2,)
    heading_dim = 2

    def __post_init__(self) -> None:
        if not (self.mass > 0 and self.inertia > 0):
            raise ConfigError(
                f"Vehicle: mass and inertia must be > 0, got {self.mass}, {self.inertia}"
            )
        object.__setattr__(self, "u_min", tuple(float(v) for v in self.u_min))
        object.__setattr__(self, "u_max", tuple(float(v) for v in self.u_max))
        _check_bounds(self.u_min, self.u_max, 2, "Vehicle")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, 5), ``u`` (B, 2) -> (B, 5)."""
        p1, p2, theta, v, omega = x.unbind(-1)
        force, torque = u.unbind(-1)
        return torch.stack(
            [
                p1 + v * torch.cos(theta),
                p2 + v * torch.sin(theta),
                theta + omega,
                v + force / self.mass,
                omega + torque / self.inertia,
            ],
            dim=-1,
        )

    def step_casadi(self, x: Any, u: Any) -> Any:
        """One step on CasADi columns (5, 1) and (2, 1)."""
        return x + casadi.vertcat(
            x[3] * casadi.cos(x[2]),
            x[3] * casadi.sin(x[2]),
            x[4],
            u[0] / self.mass,
            u[1] / self.inertia,
        )

    def constant_control_positions(self, x0: np.ndarray, steps: int) -> np.ndarray:
        """The positions at steps 1 to ``steps`` under the constant control nearest zero
        within the bounds (see :class:`~stlsynth.systems.System`), by :meth:`step`'s
        arithmetic on floats: a torch step per instance would cost more than the proof it
        spares."""
        p1, p2, theta, v, omega = (float(c) for c in x0)
        force, torque = np.clip(0.0, self.u_min, self.u_max).tolist()
        out = np.empty((steps, 2))
        for k in range(steps):
            p1, p2 = p1 + v * math.cos(theta), p2 + v * math.sin(theta)
            theta, v, omega = theta + omega, v + force / self.mass, omega + torque / self.inertia
            out[k] = p1, p2
        return out

    def position_hulls(self, x0: np.ndarray, steps: int) -> list[np.ndarray]:
        """Points whose convex hull contains every position reachable at steps 1, 2, ...

        An outer approximation, from the closed form ``p_k = p_0 + sum_{j<k} v_j d(theta_j)``:
        ``v_j`` lies in ``v_0 + j [F_min, F_max] / m`` and ``theta_j`` in ``theta_0 +
        j omega_0 + j (j - 1) / 2 [tau_min, tau_max] / I``; each term ``v_j d(theta_j)`` lies
        in the hull of the speed bounds times a triangle around the arc of headings (its two
        ends and the crossing of their tangents), and the sum of those hulls (their
        correlations dropped) contains ``p_k``. Written by hand: no library computes reachable
        sets of this system in closed form.

        Parameters
        ----------
        x0
            One initial state (5,).
        steps
            The last step wanted; fewer are returned once the arc of headings reaches pi,
            where the triangle no longer exists.

        Returns
        -------
        list of numpy.ndarray
            Entry ``k - 1`` holds (V, 2) points whose hull contains every ``p_k``.
        """
        from scipy.spatial import ConvexHull, QhullError

        p, theta, v, omega = np.asarray(x0[:2], float), x0[2], x0[3], x0[4]
        (f_lo, t_lo), (f_hi, t_hi) = self.u_min, self.u_max
        points, hulls = p[None, :], []
        for j in range(steps):
            lo = theta + j * omega + j * (j - 1) / 2 * t_lo / self.inertia
            hi = theta + j * omega + j * (j - 1) / 2 * t_hi / self.inertia
            half = (hi - lo) / 2
            if half >= math.pi / 2:
                break
            mid = (hi + lo) / 2
            arc = [(math.cos(a), math.sin(a)) for a in (lo, hi)]
            arc.append((math.cos(mid) / math.cos(half), math.sin(mid) / math.cos(half)))
            speeds = (v + j * f_lo / self.mass, v + j * f_hi / self.mass)
            term = np.array([s * np.array(d) for s in speeds for d in arc])  # (6, 2)
            points = (points[:, None, :] + term[None, :, :]).reshape(-1, 2)
            if len(points) > 3:
                try:
                    points = points[ConvexHull(points).vertices]
                except QhullError:  # degenerate (a segment, a point): keep every point
                    points = np.unique(points.round(12), axis=0)
            hulls.append(points)
        return hulls


@dataclass(frozen=True)
class DoubleIntegrator(System):
    """A point mass in ``dim`` dimensions: ``x = [p, v]``, ``p+ = p + v``, ``v+ = v + u``.

    Parameters
    ----------
    dim
        Number of position components.
    bound
        Bound on each acceleration component, ``|u_i| <= bound``.
    """

    dim: int = 2
    bound: float = 1.0

    def __post_init__(self) -> None:
        if self.dim < 1 or self.bound <= 0:
            raise ConfigError(f"DoubleIntegrator: need dim >= 1 and bound > 0, got {self}")

    @property
    def n_x(self) -> int:  # type: ignore[override]
        return 2 * self.dim

    @property
    def n_u(self) -> int:  # type: ignore[override]
        return self.dim

    @property
    def u_min(self) -> tuple[float, ...]:  # type: ignore[override]
        return (-float(self.bound),) * self.dim

    @property
    def u_max(self) -> tuple[float, ...]:  # type: ignore[override]
        return (float(self.bound),) * self.dim

    @property
    def state_names(self) -> tuple[str, ...]:  # type: ignore[override]
        return tuple(f"p{i + 1}" for i in range(self.dim)) + tuple(
            f"v{i + 1}" for i in range(self.dim)
        )

    @property
    def position_dims(self) -> tuple[int, ...]:  # type: ignore[override]
        """The first ``dim`` components: ``p``."""
        return tuple(range(self.dim))

    def position_hulls(self, x0: np.ndarray, steps: int) -> list[np.ndarray]:
        """The corners of the box of positions reachable at steps 1, 2, ... (exact).

        ``p_k = p_0 + k v_0 + sum_{j<k} (k - 1 - j) u_j`` with ``|u_j| <= bound``: the box
        of centre ``p_0 + k v_0`` and half side ``bound k (k - 1) / 2``.
        """
        x0 = np.asarray(x0, float)
        p, v = x0[: self.dim], x0[self.dim :]
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * self.dim)).reshape(self.dim, -1).T
        return [p + k * v + signs * (self.bound * k * (k - 1) / 2) for k in range(1, steps + 1)]

    def constant_control_positions(self, x0: np.ndarray, steps: int) -> np.ndarray:
        """``p + k v`` at steps ``k`` = 1 to ``steps``: zero control, within the bounds."""
        x0 = np.asarray(x0, float)
        k = np.arange(1, steps + 1)[:, None]
        return x0[: self.dim] + k * x0[self.dim :]

    def track(self, x0: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Aim each step at the position planned two steps ahead: ``u = q_{k+2} - p - 2 v``
        (reached exactly when within the bound), clipped to the bound."""
        d, T = self.dim, positions.shape[1] - 1
        p, v = np.array(x0[:, :d], float), np.array(x0[:, d:], float)
        controls = np.empty((len(x0), T, d))
        for k in range(T):
            target = positions[:, min(k + 2, T)]
            u = np.clip(target - p - 2 * v, -self.bound, self.bound)
            controls[:, k] = u
            p, v = p + v, v + u
        return controls

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, 2 dim), ``u`` (B, dim) -> (B, 2 dim)."""
        p, v = x[..., : self.dim], x[..., self.dim :]
        return torch.cat([p + v, v + u], dim=-1)

    def step_casadi(self, x: Any, u: Any) -> Any:
        """One step on CasADi columns."""
        p, v = x[: self.dim], x[self.dim :]
        return casadi.vertcat(p + v, v + u)


@dataclass(frozen=True)
class Unicycle(System):
    """``x = [p1, p2, theta]``, ``u = [v, omega]``, forward Euler with step ``dt``:
    ``x+ = x + dt [v cos theta, v sin theta, omega]`` (stlpy's ``Unicycle``).

    Parameters
    ----------
    dt
        Time step (> 0).
    u_min, u_max
        Bounds on ``[v, omega]``.
    """

    dt: float = 0.1
    u_min: tuple[float, ...] = (0.0, -5.0)
    u_max: tuple[float, ...] = (10.0, 5.0)

    n_x = 3
    n_u = 2
    state_names = ("p1", "p2", "theta")
    position_dims = (0, 1)
    angle_dims = (2,)
    heading_dim = 2

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ConfigError(f"Unicycle: dt must be > 0, got {self.dt}")
        object.__setattr__(self, "u_min", tuple(float(v) for v in self.u_min))
        object.__setattr__(self, "u_max", tuple(float(v) for v in self.u_max))
        _check_bounds(self.u_min, self.u_max, 2, "Unicycle")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, 3), ``u`` (B, 2) -> (B, 3)."""
        p1, p2, theta = x.unbind(-1)
        v, omega = u.unbind(-1)
        dt = self.dt
        return torch.stack(
            [p1 + dt * v * torch.cos(theta), p2 + dt * v * torch.sin(theta), theta + dt * omega],
            dim=-1,
        )

    def track(self, x0: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Turn towards the next planned position and drive the speed that reaches it in
        one step (creeping while it lies behind), clipped to the bounds."""
        T = positions.shape[1] - 1
        x = np.array(x0, float)
        lo, hi = np.asarray(self.u_min), np.asarray(self.u_max)
        controls = np.empty((len(x0), T, 2))
        for k in range(T):
            d = positions[:, k + 1] - x[:, :2]
            err = np.arctan2(d[:, 1], d[:, 0]) - x[:, 2]
            err = np.arctan2(np.sin(err), np.cos(err))
            speed = np.linalg.norm(d, axis=1) / self.dt * np.maximum(np.cos(err), 0.1)
            u = np.clip(np.stack([speed, err / self.dt], 1), lo, hi)
            controls[:, k] = u
            x = x + self.dt * np.stack(
                [u[:, 0] * np.cos(x[:, 2]), u[:, 0] * np.sin(x[:, 2]), u[:, 1]], 1
            )
        return controls

    def step_casadi(self, x: Any, u: Any) -> Any:
        """One step on CasADi columns (3, 1) and (2, 1)."""
        return x + self.dt * casadi.vertcat(u[0] * casadi.cos(x[2]), u[0] * casadi.sin(x[2]), u[1])
