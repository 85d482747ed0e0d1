"""Dynamics: torch against CasADi, against a hand step, trajectory shapes and errors."""

from __future__ import annotations

import math

import casadi
import numpy as np
import pytest
import torch

from stlsynth.errors import ConfigError, SignalError
from stlsynth.systems import DoubleIntegrator, Vehicle, trajectory, trajectory_casadi


@pytest.mark.parametrize("system", [Vehicle(), Vehicle(mass=3.0, inertia=7.0), DoubleIntegrator(3)])
def test_torch_and_casadi_dynamics_agree(system):
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(4, system.n_x))
    u = rng.normal(size=(4, 12, system.n_u))
    X = trajectory(system, torch.from_numpy(x0), torch.from_numpy(u)).numpy()
    for i in range(4):
        Xc = np.array(trajectory_casadi(system, x0[i], casadi.DM(u[i])))
        np.testing.assert_allclose(Xc, X[i], atol=1e-12, rtol=0)
    assert X.shape == (4, 13, system.n_x)
    np.testing.assert_array_equal(X[:, 0], x0)


def test_vehicle_step_by_hand():
    v = Vehicle()
    x = torch.tensor([[1.0, 2.0, math.pi / 2, 0.5, 0.1]], dtype=torch.float64)
    u = torch.tensor([[2.0, -10.0]], dtype=torch.float64)
    want = [1.0 + 0.5 * math.cos(math.pi / 2), 2.5, math.pi / 2 + 0.1, 0.5 + 0.2, 0.1 - 0.1]
    assert v.step(x, u)[0].tolist() == pytest.approx(want)


def test_trajectory_is_differentiable():
    v = Vehicle()
    x0 = torch.tensor([[0.0, 0.0, 0.3, 0.7, 0.0]], dtype=torch.float64)
    u = torch.zeros(1, 4, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: trajectory(v, x0, c), (u,))


def test_clip_and_bad_input():
    v = Vehicle()
    clipped = v.clip(torch.tensor([[5.0, -50.0], [0.5, 3.0]]))
    assert clipped.tolist() == [[2.0, -10.0], [0.5, 3.0]]
    with pytest.raises(SignalError, match=r"x0 must have shape \(B, 5\)"):
        trajectory(v, torch.zeros(5), torch.zeros(1, 3, 2))
    with pytest.raises(SignalError, match="controls"):
        trajectory(v, torch.zeros(2, 5), torch.zeros(2, 3, 3))
    with pytest.raises(ConfigError, match="u_min"):
        Vehicle(u_min=(1.0, -1.0), u_max=(0.0, 1.0))
    with pytest.raises(ConfigError, match="mass"):
        Vehicle(mass=0.0)


def _inside_hull(points: np.ndarray, q: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether ``q`` (2,) lies in the convex hull of ``points`` (V, 2), by a small LP-free test."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(points).equations  # rows (a, b, c): a x + b y + c <= 0 inside
        return bool((eq[:, :2] @ q + eq[:, 2] <= tol).all())
    except QhullError:  # a point or a segment
        points = np.unique(points.round(12), axis=0)
        if len(points) == 1:
            return bool(np.linalg.norm(points[0] - q) <= tol)
        a, b = (
            points[np.argmin(points[:, 0] + points[:, 1])],
            points[np.argmax(points[:, 0] + points[:, 1])],
        )
        t = np.clip(np.dot(q - a, b - a) / np.dot(b - a, b - a), 0, 1)
        return bool(np.linalg.norm(a + t * (b - a) - q) <= tol)


@pytest.mark.parametrize("seed", range(4))
def test_position_hulls_contain_every_simulated_position(seed):
    rng = np.random.default_rng(seed)
    veh = Vehicle(mass=10.0, inertia=30.0 + 40 * seed)
    x0 = np.array(
        [
            rng.uniform(0, 5),
            rng.uniform(0, 5),
            rng.uniform(-4, 4),
            rng.uniform(0, 1.5),
            rng.uniform(-0.2, 0.2),
        ]
    )
    hulls = veh.position_hulls(x0, 6)
    assert len(hulls) >= 3
    lo, hi = np.array(veh.u_min), np.array(veh.u_max)
    # Uniform controls, and bang-bang ones (the extremes the hull must reach out to).
    u = np.concatenate(
        [rng.uniform(lo, hi, size=(300, 6, 2)), np.where(rng.random((300, 6, 2)) < 0.5, lo, hi)]
    )
    X = trajectory(veh, torch.from_numpy(np.tile(x0, (600, 1))), torch.from_numpy(u)).numpy()
    for k, points in enumerate(hulls, start=1):
        for q in X[:, k, :2]:
            assert _inside_hull(points, q)
    # Tight at step 1 (one point) and 2 (the segment of reachable speeds).
    np.testing.assert_allclose(
        hulls[0], [x0[:2] + x0[3] * np.array([np.cos(x0[2]), np.sin(x0[2])])]
    )
    assert len(hulls[1]) == 2


@pytest.mark.parametrize(
    "system",
    [
        Vehicle(),
        Vehicle(mass=3.0, inertia=7.0),
        Vehicle(u_min=(0.5, -10.0), u_max=(2.0, -1.0)),  # zero outside: the nearest bound
        DoubleIntegrator(2, 0.3),
    ],
)
def test_constant_control_positions_are_a_simulated_path_inside_every_hull(system):
    rng = np.random.default_rng(1)
    lo, hi = np.array(system.u_min), np.array(system.u_max)
    u = np.where(lo > 0, lo, np.where(hi < 0, hi, 0.0))  # by hand: the admissible one nearest 0
    for _ in range(5):
        x0 = rng.uniform(-1, 1, system.n_x)
        if isinstance(system, Vehicle):
            x0[3] = abs(x0[3])
        path = system.constant_control_positions(x0, 6)
        X = trajectory(system, torch.from_numpy(x0[None]), torch.from_numpy(np.tile(u, (1, 6, 1))))
        np.testing.assert_allclose(path, X[0, 1:, list(system.position_dims)], atol=1e-12, rtol=0)
        for k, points in enumerate(system.position_hulls(x0, 6)):
            assert _inside_hull(points, path[k])


def test_position_hulls_stop_where_the_heading_arc_reaches_pi():
    veh = Vehicle(inertia=1.0)  # tau / I up to 10 rad per step: the arc passes pi at step 2
    assert len(veh.position_hulls(np.array([0, 0, 0, 1.0, 0]), 10)) == 2


def test_trajectory_and_its_casadi_twin_give_the_states_by_hand():
    system = DoubleIntegrator(2)  # p+ = p + v, v+ = v + u
    x0 = torch.tensor([[0.0, 1.0, 0.5, -0.5]], dtype=torch.float64)
    u = torch.tensor([[[1.0, 0.0], [0.0, -1.0], [0.5, 0.5]]], dtype=torch.float64)
    want = [[0, 1, 0.5, -0.5], [0.5, 0.5, 1.5, -0.5], [2, 0, 1.5, -1.5], [3.5, -1.5, 2, -1]]
    assert trajectory(system, x0, u)[0].tolist() == want
    symbolic = trajectory_casadi(system, x0[0].numpy(), casadi.DM(u[0].numpy()))
    assert np.array(symbolic).tolist() == want
