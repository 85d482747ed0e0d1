"""Receding-horizon IPOPT: Bellman's principle on a convex problem, never worse than the
open-loop plan on an undisturbed plant, the plant's disturbances, and bad options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlsynth.builtin_configs import config_path
from stlsynth.config import load_config
from stlsynth.errors import SignalError
from stlsynth.options import IpoptOptions
from stlsynth.scenarios import Task, build_scenario
from stlsynth.systems import DoubleIntegrator
from stlsynth.trajopt import RecedingOptions, ShrinkingHorizon, plan_open_loop, receding_horizon
from stlsynth.validation import FieldError

TIGHT = IpoptOptions(tol=1e-10, acceptable_tol=1e-10, max_iter=1000, random_starts=0)


@pytest.fixture(scope="module")
def convex():
    """A planar double integrator that must stay in a box over steps 6 to 10, its control
    bound far from active: the smooth robustness of ``G`` over a box is a soft minimum of
    affine functions of the controls (concave) and the control cost is strictly convex,
    so every instance has one optimum."""
    return Task(
        specification="G[6,10] goal",
        system=DoubleIntegrator(2, 5.0),
        horizon=10,
        gamma=0.1,
        initial={"low": [0, 0, 0, 0], "high": [1, 1, 0.2, 0.2]},
        regions={"goal": {"box": [[3, 3], [4, 4]]}},
        workspace=((-10, -10), (10, 10)),
    )


@pytest.fixture(scope="module")
def convex_plans(convex):
    instances = convex.instances(0, "test", range(2))
    return instances, plan_open_loop(convex, instances, TIGHT)


def test_re_solving_from_the_optimal_states_gives_the_optimal_rest(convex, convex_plans):
    instances, plans = convex_plans
    assert np.abs(plans.controls).max() < 4.0  # the bound is not active
    solver = ShrinkingHorizon(convex, 30.0, TIGHT)
    for i in range(len(instances)):
        for k in (1, 4, 9):
            zero = np.zeros((convex.horizon - k, 2))
            past = plans.states[i, : k + 1], plans.controls[i, :k]
            rest = solver.solve(*past, instances.params[i], zero)
            np.testing.assert_allclose(rest.controls, plans.controls[i, k:], atol=1e-5)


def test_the_closed_loop_of_a_convex_problem_is_the_open_loop_optimum(convex, convex_plans):
    instances, plans = convex_plans
    options = RecedingOptions(step_seconds=30.0, ipopt=TIGHT)
    flown = receding_horizon(convex, instances, options, plans=plans)
    np.testing.assert_allclose(flown.controls, plans.controls, atol=1e-5)
    np.testing.assert_allclose(flown.states, plans.states, atol=1e-5)
    np.testing.assert_allclose(flown.objective, plans.objective, atol=1e-8)
    np.testing.assert_allclose(flown.robustness, plans.robustness, atol=1e-5)
    np.testing.assert_array_equal(flown.first_seconds, plans.seconds)
    assert flown.step_seconds.shape == (2, convex.horizon)
    assert (flown.step_seconds > 0).all()


@pytest.fixture(scope="module")
def reach_avoid():
    return build_scenario(load_config(config_path("stlpy_reach_avoid")).scenario)


def test_an_undisturbed_plant_is_never_flown_worse_than_the_plan(reach_avoid):
    # The shifted plan is always a candidate, and without disturbances the prediction is
    # what happens: the exact objective can only improve on the plan's, even when every
    # re-solve is cut short.
    instances = reach_avoid.instances(0, "test", range(3))
    fast = IpoptOptions(max_iter=100, max_starts=4)
    plans = plan_open_loop(reach_avoid, instances, fast)
    flown = receding_horizon(reach_avoid, instances, RecedingOptions(0.002, fast), plans=plans)
    assert (flown.objective <= plans.objective + 1e-9).all()
    assert flown.replanned[:, 0].all()
    np.testing.assert_array_equal(flown.satisfied, flown.robustness > 0)
    # Made here, the plans are the same.
    again = receding_horizon(reach_avoid, instances[:1], RecedingOptions(0.002, fast))
    np.testing.assert_array_equal(again.controls[:, 0], plans.controls[:1, 0])


def test_the_plant_adds_the_disturbances(reach_avoid):
    instances = reach_avoid.instances(0, "test", range(1))
    fast = IpoptOptions(max_iter=50, max_starts=2)
    T, n_x = reach_avoid.horizon, reach_avoid.system.n_x
    w = np.random.default_rng(0).normal(0, 0.05, (1, T, n_x))
    flown = receding_horizon(reach_avoid, instances, RecedingOptions(0.002, fast), disturbances=w)
    X, U = torch.as_tensor(flown.states[0]), torch.as_tensor(flown.controls[0])
    model = reach_avoid.system.step(X[:-1], U).numpy()
    np.testing.assert_allclose(flown.states[0, 1:], model + w[0], atol=1e-12)
    with pytest.raises(SignalError, match="disturbances must be"):
        receding_horizon(
            reach_avoid, instances, RecedingOptions(0.002, fast), disturbances=w[:, 1:]
        )


@pytest.mark.parametrize("seconds", [0, -1.0])
def test_a_step_limit_of_zero_or_less_is_refused_naming_the_option(seconds):
    with pytest.raises(FieldError, match=r"^receding\.step_seconds must be > 0"):
        RecedingOptions(step_seconds=seconds)
