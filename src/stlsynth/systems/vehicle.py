"""The paper's vehicle (eq. (20)) and a double integrator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi
import torch

from stlsynth.errors import ConfigError
from stlsynth.systems.base import System

__all__ = ["DoubleIntegrator", "Vehicle"]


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
        Control bounds ``[F, tau]`` (SCENARIO.md: ``[-2, 2]`` and ``[-10, 10]``).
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

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, 2 dim), ``u`` (B, dim) -> (B, 2 dim)."""
        p, v = x[..., : self.dim], x[..., self.dim :]
        return torch.cat([p + v, v + u], dim=-1)

    def step_casadi(self, x: Any, u: Any) -> Any:
        """One step on CasADi columns."""
        p, v = x[: self.dim], x[self.dim :]
        return casadi.vertcat(p + v, v + u)
