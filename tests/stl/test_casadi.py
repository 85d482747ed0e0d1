"""CasADi compilation against the torch robustness, exact and smooth."""

from __future__ import annotations

import casadi
import numpy as np
import pytest
import torch
from stl_reference import random_formula

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import (
    Always,
    Circle,
    Eventually,
    Exact,
    FunctionPredicate,
    Smooth,
    comparison,
    robustness,
    robustness_trace,
    to_casadi,
    to_casadi_trace,
)


@pytest.mark.parametrize("semantics", [Exact(), Smooth(0.7), Smooth(8.0)])
def test_numeric_casadi_trace_equals_torch(semantics):
    rng = np.random.default_rng(21)
    horizon, n = 7, 3
    for _ in range(150):
        phi = random_formula(rng, int(rng.integers(1, 5)), n, horizon)
        signal = rng.normal(size=(horizon + 1, n))
        ours = robustness_trace(phi, torch.from_numpy(signal[None]), semantics)[0].numpy()
        theirs = np.array(to_casadi_trace(phi, signal, semantics)).ravel()
        np.testing.assert_allclose(theirs, ours, atol=1e-9, rtol=1e-12, err_msg=str(phi))


@pytest.mark.parametrize("semantics", [Exact(), Smooth(4.0)])
def test_symbolic_function_equals_torch(semantics):
    rng = np.random.default_rng(22)
    horizon, n = 6, 2
    traj = casadi.SX.sym("X", horizon + 1, n)
    for _ in range(40):
        phi = random_formula(rng, int(rng.integers(1, 5)), n, horizon)
        f = casadi.Function("rho", [traj], [to_casadi(phi, traj, semantics)])
        for _ in range(3):
            signal = rng.normal(size=(horizon + 1, n))
            want = robustness(phi, torch.from_numpy(signal[None]), semantics).item()
            assert float(f(signal)) == pytest.approx(want, abs=1e-9, rel=1e-12), str(phi)


def test_symbolic_parameters_and_gradient_match_torch():
    horizon = 5
    traj = casadi.SX.sym("X", horizon + 1, 2)
    center = casadi.SX.sym("c", 2)
    radius = casadi.SX.sym("r")
    phi_sym = Always(Circle(center, radius, inside=False)) & Eventually(comparison(1, ">", 1.0))
    rho = to_casadi(phi_sym, traj, Smooth(5.0))
    grad = casadi.Function("g", [traj, center, radius], [rho, casadi.gradient(rho, traj)])
    rng = np.random.default_rng(0)
    signal = rng.normal(size=(horizon + 1, 2))
    c, r = np.array([0.3, -0.2]), 0.4
    value, g = grad(signal, c, r)

    s = torch.tensor(signal[None], requires_grad=True)
    phi_num = Always(Circle(c, r, inside=False)) & Eventually(comparison(1, ">", 1.0))
    rho_t = robustness(phi_num, s, Smooth(5.0))
    rho_t.backward()
    assert float(value) == pytest.approx(rho_t.item(), abs=1e-9)
    np.testing.assert_allclose(np.array(g), s.grad[0].numpy(), atol=1e-9)


def test_casadi_bad_input():
    with pytest.raises(SignalError, match=r"shape \(T\+1, n\)"):
        to_casadi(comparison(0, ">", 0.0), np.zeros((2, 3, 1)))
    with pytest.raises(SignalError, match="reads component 3"):
        to_casadi(comparison(3, ">", 0.0), casadi.SX.sym("X", 4, 2))
    batched = Circle(np.zeros((3, 2)), np.ones(3))
    with pytest.raises(SignalError, match="one instance"):
        to_casadi(batched, np.zeros((4, 2)))
    torch_only = FunctionPredicate(lambda s: s[..., 0], name="h")
    with pytest.raises(SpecError, match="casadi_fn"):
        to_casadi(torch_only, np.zeros((4, 2)))
