"""The paper's experiment (section V, fixed where the paper is silent by docs/scenario.md):
a vehicle reaches a goal box within T steps, passing one of two transit boxes, never touching
two random disc obstacles.

Every constant of docs/scenario.md is a field of :class:`ReachViaTransit`, so a configuration
can change any of them; each field declares its range (see :mod:`stlsynth.validation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import casadi
import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.errors import ConfigError
from stlsynth.scenarios.base import Scenario
from stlsynth.stl import Box, Circle, Formula, parse
from stlsynth.systems import Vehicle
from stlsynth.validation import (
    FieldError,
    at_least,
    at_most,
    between,
    box,
    check_fields,
    each,
    non_empty,
    option,
    ordered,
    positive,
    show,
)

__all__ = ["ReachViaTransit"]

# A box [[x_min, y_min], [x_max, y_max]]: a tuple, so immutable (fields of this type are
# safe dataclass defaults, which RUF009 cannot tell through the alias).
_Rect = tuple[tuple[float, float], tuple[float, float]]

#: Coordinates, speeds and distances stay within +-10**6 (squares of them stay finite).
_PLACE = between(-1e6, 1e6)
_MARGIN = 1e-9  # relative rounding between a reachable position and the hull that holds it


def _box_distance(points: np.ndarray, rect: _Rect) -> np.ndarray:
    """Euclidean distance from points (..., 2) to a box (0 inside)."""
    lo, hi = np.asarray(rect[0]), np.asarray(rect[1])
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.linalg.norm(gap, axis=-1)


@dataclass(frozen=True)
class ReachViaTransit(Scenario):
    """Reach the goal via a transit region while avoiding disc obstacles (docs/scenario.md).

    Every number is finite; lists are read as tuples.

    Parameters
    ----------
    horizon
        ``T``, the number of control steps (25; >= 1).
    gamma
        Weight of the control cost in the objective (0.01, >= 0; see docs/scenario.md for
        why not 0.3).
    R
        Diagonal of the control weight, ``g(u) = sqrt(u^T diag(R) u)``; both entries > 0.
    init_position, init_theta, init_speed
        The initial set: position box ``[[2, 1], [12, 2]]``, heading and speed ranges
        ``[min, max]`` (``min <= max``).
    goal, transits
        Goal box and transit boxes (at least one), each ``[[x_min, y_min], [x_max, y_max]]``
        with each min below its max.
    n_obstacles, obstacle_region, obstacle_radius
        Number of discs (>= 0), the box their centres are drawn from, the range of their
        radii (``0 < min <= max``, a disc fits in the workspace).
    clearance
        Minimum distance from the initial position to every disc (0.25; >= 0).
    reject_infeasible
        Beyond the paper's sampler (default ``True``): also reject the draws that
        :meth:`unavoidable_collision` proves infeasible (about 3% of them: a disc covers
        every position the vehicle can reach within the first steps), for the reason
        docs/scenario.md rejects a disc on the goal. ``False`` is the paper's sampler as
        docs/scenario.md fixes it; the other draws are the same either way.
    max_tries
        Rejection-sampling draws allowed per instance (>= 1): initial states, and discs
        over all of them together, before giving up with a ConfigError.
    workspace
        The box the plots show and the obstacle radius must fit in.
    mass, inertia, u_min, u_max
        The vehicle (paper eq. (20), Table I, both > 0; bounds from docs/scenario.md, each
        ``u_min`` entry below its ``u_max`` entry).
    """

    horizon: int = option(25, at_least(1), at_most(10_000))
    gamma: float = option(0.01, at_least(0), at_most(1e3))
    R: tuple[float, float] = option((10.0, 1.0), each(positive(), at_most(1e6)))
    init_position: _Rect = option(((2.0, 1.0), (12.0, 2.0)), box(), each(each(_PLACE)))  # noqa: RUF009
    init_theta: tuple[float, float] = option(
        (-math.pi, math.pi), each(between(-10 * math.pi, 10 * math.pi)), ordered()
    )
    init_speed: tuple[float, float] = option((0.5, 1.0), ordered(), each(_PLACE))
    goal: _Rect = option(((6.0, 14.0), (10.0, 16.0)), box(), each(each(_PLACE)))  # noqa: RUF009
    transits: tuple[_Rect, ...] = option(
        (((0.0, 7.0), (3.0, 10.0)), ((13.0, 7.0), (16.0, 10.0))),
        non_empty(),
        each(box(), each(each(_PLACE))),
    )
    n_obstacles: int = option(2, at_least(0), at_most(1000))
    obstacle_region: _Rect = option(((2.0, 3.0), (14.0, 14.0)), box(), each(each(_PLACE)))  # noqa: RUF009
    obstacle_radius: tuple[float, float] = option(
        (1.5, 2.0), each(positive(), at_most(1e6)), ordered()
    )
    clearance: float = option(0.25, at_least(0), at_most(1e6))
    reject_infeasible: bool = True
    max_tries: int = option(10_000, at_least(1), at_most(1_000_000))
    workspace: _Rect = option(((0.0, 0.0), (16.0, 16.0)), box(), each(each(_PLACE)))  # noqa: RUF009
    mass: float = option(10.0, positive(), at_least(1e-6), at_most(1e6))
    inertia: float = option(100.0, positive(), at_least(1e-6), at_most(1e6))
    u_min: tuple[float, float] = option((-2.0, -10.0), each(between(-1e6, 1e6)))
    u_max: tuple[float, float] = option((2.0, 10.0), each(between(-1e6, 1e6)))

    name: ClassVar[str] = "reach_via_transit"

    def __post_init__(self) -> None:
        check_fields(self, None)
        (x0, y0), (x1, y1) = self.workspace
        if 2 * self.obstacle_radius[0] > min(x1 - x0, y1 - y0):
            raise FieldError(
                "obstacle_radius",
                f"must fit in the workspace {show(self.workspace)}, "
                f"got {show(self.obstacle_radius)}",
            )
        if any(lo >= hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            problem = f"must be below u_max {show(self.u_max)}, got {show(self.u_min)}"
            raise FieldError("u_min", problem)
        object.__setattr__(
            self, "_vehicle", Vehicle(self.mass, self.inertia, self.u_min, self.u_max)
        )

    @property
    def system(self) -> Vehicle:  # type: ignore[override]
        """The vehicle of paper eq. (20)."""
        return self._vehicle  # type: ignore[attr-defined]

    @property
    def goal_center(self) -> np.ndarray:
        """Centre of the goal box, ``p_goal`` of the distance cost (paper eq. (24))."""
        return (np.asarray(self.goal[0]) + np.asarray(self.goal[1])) / 2

    def params_shape(self) -> tuple[int, int]:
        """``(n_obstacles, 3)``: a disc ``[cx, cy, r]`` per obstacle."""
        return self.n_obstacles, 3

    def distance_cost(self, X: torch.Tensor) -> torch.Tensor:
        """``C_dist = sum_{k=0}^{T-1} ||p_{k+1} - p_goal||`` (paper eq. (24)), (N,)."""
        goal = torch.as_tensor(self.goal_center, dtype=X.dtype)
        i0, i1 = self.system.position_dims
        return (X[:, 1:, [i0, i1]] - goal).norm(dim=-1).sum(-1)

    # ---------------------------------------------------------------------- sampling

    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        """Draw ``n`` instances by rejection sampling (docs/scenario.md).

        Discs do not overlap each other, a transit region or the goal, and the initial
        position is at least ``clearance`` outside every disc.

        Raises
        ------
        ConfigError
            When ``n <= 0`` or the constraints cannot be met within ``max_tries`` draws.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            raise ConfigError(f"n must be an integer > 0, got {n!r}")
        x0 = np.empty((n, 5))
        params = np.empty((n, self.n_obstacles, 3))
        for i in range(n):
            x0[i], params[i] = self._sample_one(rng)
        return Instances(x0, params, np.arange(n, dtype=np.int64))

    def _sample_one(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        (px0, py0), (px1, py1) = self.init_position
        (cx0, cy0), (cx1, cy1) = self.obstacle_region
        rmin, rmax = self.obstacle_radius
        regions = (*self.transits, self.goal)
        budget = self.max_tries  # disc draws, over every attempt of this instance
        for _ in range(self.max_tries):
            p = np.array([rng.uniform(px0, px1), rng.uniform(py0, py1)])
            theta = rng.uniform(*self.init_theta)
            speed = rng.uniform(*self.init_speed)
            discs: list[np.ndarray] = []
            while len(discs) < self.n_obstacles and budget > 0:
                budget -= 1
                c = np.array([rng.uniform(cx0, cx1), rng.uniform(cy0, cy1)])
                r = rng.uniform(rmin, rmax)
                if np.linalg.norm(p - c) < r + self.clearance:
                    continue
                if any(_box_distance(c, reg) <= r for reg in regions):
                    continue
                if any(np.linalg.norm(c - d[:2]) <= r + d[2] for d in discs):
                    continue
                discs.append(np.array([c[0], c[1], r]))
            if len(discs) < self.n_obstacles:
                break
            if len(discs) == self.n_obstacles:
                x0 = np.array([p[0], p[1], theta, speed, 0.0])
                params = np.array(discs).reshape(self.n_obstacles, 3)
                if self.reject_infeasible and self.unavoidable_collision(x0[None], params[None])[0]:
                    continue
                return x0, params
        collision = " (and no unavoidable collision)" if self.reject_infeasible else ""
        raise ConfigError(
            f"scenario.n_obstacles: could not place {self.n_obstacles} obstacles (radius "
            f"{self.obstacle_radius}) in scenario.obstacle_region {self.obstacle_region} clear "
            f"of the transits, the goal and the initial position{collision} within "
            f"scenario.max_tries = {self.max_tries} draws: lower scenario.n_obstacles or "
            "scenario.obstacle_radius, or raise scenario.max_tries"
        )

    # ------------------------------------------------------------------ specification

    def spec_text(self) -> str:
        """The specification (paper eq. (21)) in stlsynth's text syntax."""
        T = self.horizon
        transit = " | ".join(f"F[0,{T}] transit{i + 1}" for i in range(len(self.transits)))
        if len(self.transits) > 1:
            transit = f"({transit})"
        parts = [transit, f"F[0,{T}] goal"]
        parts += [f"G[0,{T}] !obs{i + 1}" for i in range(self.n_obstacles)]
        return " & ".join(parts)

    def predicates(self, params: Any) -> dict[str, Any]:
        """The named predicates of :meth:`spec_text` for obstacle parameters ``params``."""
        preds: dict[str, Any] = {"goal": Box(*self.goal)}
        for i, t in enumerate(self.transits):
            preds[f"transit{i + 1}"] = Box(*t)
        for i in range(self.n_obstacles):
            if isinstance(params, (casadi.SX, casadi.MX, casadi.DM)):
                center, radius = params[i, 0:2].T, params[i, 2]
            else:
                p = params if isinstance(params, torch.Tensor) else np.asarray(params, float)
                if p.ndim == 3:
                    center, radius = p[:, i, :2], p[:, i, 2]
                elif p.ndim == 2:
                    center, radius = p[i, :2], p[i, 2]
                else:
                    raise ConfigError(
                        f"params must have shape (B, {self.n_obstacles}, 3) or "
                        f"({self.n_obstacles}, 3), got {tuple(p.shape)}"
                    )
            preds[f"obs{i + 1}"] = Circle(center, radius)
        return preds

    def spec(self, params: Any) -> Formula:
        """Paper eq. (21) for obstacles ``params`` ((B, N_obs, 3), (N_obs, 3) or CasADi)."""
        return parse(self.spec_text(), predicates=self.predicates(params))

    def unavoidable_collision(self, x0: Any, params: Any, steps: int = 8) -> np.ndarray:
        """The first step at which every control sequence puts the vehicle inside an obstacle.

        Proves an instance infeasible (no controller and no solver can satisfy it): at that
        step every reachable position (an outer approximation,
        :meth:`~stlsynth.systems.Vehicle.position_hulls`) lies strictly inside one disc, so
        ``G !obs`` has negative robustness whatever the controls.

        Parameters
        ----------
        x0, params
            Instances (N, 5) and (N, N_obs, 3).
        steps
            How many steps to examine (at most the horizon); later ones rarely prove anything,
            as the reachable set outgrows the discs.

        Returns
        -------
        numpy.ndarray
            (N,) ints: the step, or 0 where no collision is proven.
        """
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        if x0.ndim != 2 or params.ndim != 3 or len(x0) != len(params):
            raise ConfigError(
                f"need x0 (N, 5) and params (N, N_obs, 3), got {x0.shape} and {params.shape}"
            )
        found = np.zeros(len(x0), dtype=int)
        steps = max(0, min(steps, self.horizon))
        for i in range(len(x0)):
            # A reachable position outside every disc at every step: no hull is inside one.
            path = self.system.constant_control_positions(x0[i], steps)
            dist = np.linalg.norm(path[:, None, :] - params[i, None, :, :2], axis=-1)
            margin = _MARGIN * (1 + np.abs(x0[i]).max()) * (1 + steps) ** 2
            if not (dist < params[i, :, 2] + margin).any():
                continue
            for k, points in enumerate(self.system.position_hulls(x0[i], steps)):
                dist = np.linalg.norm(points[None, :, :] - params[i, :, None, :2], axis=-1)
                if (dist.max(1) < params[i, :, 2]).any():
                    found[i] = k + 1
                    break
        return found

    def proven_infeasible(self, x0: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Instances with an unavoidable collision (:meth:`unavoidable_collision`), (N,)."""
        return self.unavoidable_collision(x0, params) > 0

    # --------------------------------------------------------------------------- costs

    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``||u||_R = sqrt(u^T R u + eps)``: controls (..., 2) -> (...)."""
        r = torch.tensor(self.R, dtype=u.dtype, device=u.device)
        return torch.sqrt((u * u * r).sum(-1) + eps)

    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        """``||u||_R`` of a CasADi column (2, 1), smoothed by ``eps``."""
        return casadi.sqrt(self.R[0] * u[0] ** 2 + self.R[1] * u[1] ** 2 + eps)

    # ------------------------------------------------------------------ initial guesses

    def guess_waypoints(
        self, x0: np.ndarray, params: np.ndarray, detour_margin: float = 1.0
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Waypoint paths, one per homotopy class the heuristic can name, for a batch.

        For every transit region: straight through its centre to the goal's centre, and for
        every obstacle and side, the same path with a detour waypoint beside that obstacle
        (``radius + detour_margin`` from its centre, left or right of the leg it is closest to).

        Returns
        -------
        names
            ``G`` guess names such as ``"transit1"`` or ``"transit2+obs1L"``.
        waypoints
            Shape (B, G, 3, 2), each path padded to 3 waypoints by repeating its last.
        blocking
            Bool (B, G): whether the guess's detour obstacle lies within ``radius +
            detour_margin`` of the undetoured path (always True for undetoured guesses).
        """
        x0 = np.asarray(x0, float).reshape(-1, 5)
        params = np.asarray(params, float).reshape(len(x0), self.n_obstacles, 3)
        b = len(x0)
        goal = np.broadcast_to(self.goal_center, (b, 2))
        names: list[str] = []
        paths: list[np.ndarray] = []
        blocking: list[np.ndarray] = []
        for ti, t in enumerate(self.transits):
            tc = np.broadcast_to((np.asarray(t[0]) + np.asarray(t[1])) / 2, (b, 2))
            names.append(f"transit{ti + 1}")
            paths.append(np.stack([tc, goal, goal], 1))
            blocking.append(np.ones(b, bool))
            legs = [(x0[:, :2], tc), (tc, goal)]
            for oi in range(self.n_obstacles):
                c, r = params[:, oi, :2], params[:, oi, 2]
                dists, feet, normals = [], [], []
                for a, e in legs:
                    d = e - a
                    length = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
                    s = np.clip(((c - a) * d).sum(1, keepdims=True) / length**2, 0, 1)
                    foot = a + s * d
                    dists.append(np.linalg.norm(c - foot, axis=1))
                    normals.append(np.stack([-d[:, 1], d[:, 0]], 1) / length)
                    feet.append(foot)
                leg = np.argmin(np.stack(dists, 1), axis=1)  # which leg passes closest
                normal = np.where(leg[:, None] == 0, normals[0], normals[1])
                near = np.min(np.stack(dists, 1), axis=1) < r + detour_margin
                for side, sign in (("L", 1.0), ("R", -1.0)):
                    w = c + sign * (r + detour_margin)[:, None] * normal
                    path = np.where(
                        (leg == 0)[:, None, None],
                        np.stack([w, tc, goal], 1),
                        np.stack([tc, w, goal], 1),
                    )
                    names.append(f"transit{ti + 1}+obs{oi + 1}{side}")
                    paths.append(path)
                    blocking.append(near)
        return names, np.stack(paths, 1), np.stack(blocking, 1)

    def batch_guesses(
        self, x0: np.ndarray, params: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """The waypoint paths of :meth:`guess_waypoints`, followed by
        :meth:`follow_waypoints`: names, controls (B, G, T, 2), which to keep (B, G)."""
        names, waypoints, keep = self.guess_waypoints(x0, params)
        xs = torch.as_tensor(x0)[:, None].expand(-1, len(names), -1)
        with torch.no_grad():
            guesses = self.follow_waypoints(xs, torch.as_tensor(waypoints)).numpy()
        return names, guesses, keep

    def follow_waypoints(self, x0: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        """Controls of a simple waypoint-following feedback law, rolled out on the vehicle.

        Steers towards the current waypoint (switching within 1.0 of it), at the speed that
        covers the remaining path in the remaining steps. Obstacles are ignored: the result
        is an initial guess for a local solver.

        Parameters
        ----------
        x0
            Shape (..., 5).
        waypoints
            Shape (..., W, 2).

        Returns
        -------
        torch.Tensor
            Controls (..., T, 2), inside the bounds.
        """
        veh = self.system
        lo, hi = veh.u_bounds(x0)
        x = x0.clone()
        n_wp = waypoints.shape[-2]
        idx = torch.zeros(x0.shape[:-1], dtype=torch.long, device=x0.device)
        seg = (waypoints[..., 1:, :] - waypoints[..., :-1, :]).norm(dim=-1)  # (..., W-1)
        tail = torch.flip(torch.cumsum(torch.flip(seg, [-1]), -1), [-1])
        tail = torch.cat([tail, torch.zeros_like(seg[..., :1])], -1)  # path left after wp i
        controls = []
        for k in range(self.horizon):
            for _ in range(2):
                target = torch.gather(waypoints, -2, idx[..., None, None].expand(*idx.shape, 1, 2))
                dist = (target[..., 0, :] - x[..., :2]).norm(dim=-1)
                idx = torch.where((dist < 1.0) & (idx < n_wp - 1), idx + 1, idx)
            target = torch.gather(waypoints, -2, idx[..., None, None].expand(*idx.shape, 1, 2))
            d = target[..., 0, :] - x[..., :2]
            dist = d.norm(dim=-1)
            remaining = dist + torch.gather(tail, -1, idx[..., None])[..., 0]
            steps_left = self.horizon - k
            v_des = (1.1 * remaining / steps_left).clamp(0.2, 2.0)
            err = torch.atan2(d[..., 1], d[..., 0]) - x[..., 2]
            err = torch.atan2(torch.sin(err), torch.cos(err))
            v_des = torch.where(err.abs() > math.pi / 2, torch.full_like(v_des, 0.3), v_des)
            arrived = (idx == n_wp - 1) & (dist < 0.5)
            v_des = torch.where(arrived, torch.zeros_like(v_des), v_des)
            force = veh.mass * (v_des - x[..., 3])
            # Turn at the rate from which the largest torque can still stop at the heading.
            alpha = 0.7 * float(hi[1]) / veh.inertia
            om_des = torch.sign(err) * torch.sqrt(2 * alpha * err.abs()).clamp(max=0.6)
            torque = veh.inertia * (om_des - x[..., 4])
            u = torch.stack([force, torque], -1)
            u = torch.maximum(torch.minimum(u, hi), lo)
            controls.append(u)
            x = veh.step(x.reshape(-1, 5), u.reshape(-1, 2)).reshape(x.shape)
        return torch.stack(controls, -2)

    def initial_guesses(self, x0: np.ndarray, params: np.ndarray) -> dict[str, np.ndarray]:
        """Homotopy-aware starts for one instance: zero control, one waypoint path per transit
        region, and a detour on each side of every obstacle that lies near such a path."""
        names, wps, blocking = self.guess_waypoints(x0[None], params[None])
        u = self.follow_waypoints(
            torch.as_tensor(np.broadcast_to(x0, (len(names), 5)).copy()),
            torch.as_tensor(wps[0]),
        ).numpy()
        guesses = {"zero": np.zeros((self.horizon, 2))}
        for name, keep, ui in zip(names, blocking[0], u):
            if keep:
                guesses[name] = ui
        return guesses

    # ---------------------------------------------------------------------------- plot

    def plot(self, ax: Any, params: np.ndarray | None = None) -> Any:
        """Draw the workspace, initial set, transits, goal and (if given) obstacles."""
        from matplotlib.patches import Circle as DiscPatch
        from matplotlib.patches import Rectangle

        def rect(r: _Rect, **kw: Any) -> Rectangle:
            (x0, y0), (x1, y1) = r
            return Rectangle((x0, y0), x1 - x0, y1 - y0, **kw)

        ax.add_patch(rect(self.init_position, color="tab:blue", alpha=0.35, label="initial set"))
        for i, t in enumerate(self.transits):
            label = "transit" if i == 0 else None
            ax.add_patch(rect(t, color="yellowgreen", alpha=0.5, label=label))
        ax.add_patch(rect(self.goal, color="tab:green", alpha=0.5, label="goal"))
        ax.add_patch(
            rect(
                self.obstacle_region,
                fill=False,
                linestyle=":",
                color="gray",
                label="obstacle region",
            )
        )
        if params is not None:
            for i, (cx, cy, r) in enumerate(np.asarray(params).reshape(-1, 3)):
                label = "obstacle" if i == 0 else None
                ax.add_patch(DiscPatch((cx, cy), r, color="gray", alpha=0.6, label=label))
        (x0, y0), (x1, y1) = self.workspace
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xlabel("$p_1$")
        ax.set_ylabel("$p_2$")
        return ax
