"""Dynamics: torch against CasADi, against a hand step, rollout shapes and errors."""

from __future__ import annotations

import math

import casadi
import numpy as np
import pytest
import torch

from stlsynth.errors import ConfigError, SignalError
from stlsynth.systems import DoubleIntegrator, Vehicle, rollout, rollout_casadi


@pytest.mark.parametrize("system", [Vehicle(), Vehicle(mass=3.0, inertia=7.0), DoubleIntegrator(3)])
def test_torch_and_casadi_dynamics_agree(system):
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(4, system.n_x))
    u = rng.normal(size=(4, 12, system.n_u))
    X = rollout(system, torch.from_numpy(x0), torch.from_numpy(u)).numpy()
    for i in range(4):
        Xc = np.array(rollout_casadi(system, x0[i], casadi.DM(u[i])))
        np.testing.assert_allclose(Xc, X[i], atol=1e-12, rtol=0)
    assert X.shape == (4, 13, system.n_x)
    np.testing.assert_array_equal(X[:, 0], x0)


def test_vehicle_step_by_hand():
    v = Vehicle()
    x = torch.tensor([[1.0, 2.0, math.pi / 2, 0.5, 0.1]], dtype=torch.float64)
    u = torch.tensor([[2.0, -10.0]], dtype=torch.float64)
    want = [1.0 + 0.5 * math.cos(math.pi / 2), 2.5, math.pi / 2 + 0.1, 0.5 + 0.2, 0.1 - 0.1]
    assert v.step(x, u)[0].tolist() == pytest.approx(want)


def test_rollout_is_differentiable():
    v = Vehicle()
    x0 = torch.tensor([[0.0, 0.0, 0.3, 0.7, 0.0]], dtype=torch.float64)
    u = torch.zeros(1, 4, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: rollout(v, x0, c), (u,))


def test_clip_and_bad_input():
    v = Vehicle()
    clipped = v.clip(torch.tensor([[5.0, -50.0], [0.5, 3.0]]))
    assert clipped.tolist() == [[2.0, -10.0], [0.5, 3.0]]
    with pytest.raises(SignalError, match=r"x0 must have shape \(B, 5\)"):
        rollout(v, torch.zeros(5), torch.zeros(1, 3, 2))
    with pytest.raises(SignalError, match="controls"):
        rollout(v, torch.zeros(2, 5), torch.zeros(2, 3, 3))
    with pytest.raises(ConfigError, match="u_min"):
        Vehicle(u_min=(1.0, -1.0), u_max=(0.0, 1.0))
    with pytest.raises(ConfigError, match="mass"):
        Vehicle(mass=0.0)
