"""The paper's metrics against hand computations and recomputation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stlsynth.evaluate import PolicyRollouts, compare, roll_out, wilson_interval
from stlsynth.models import RNNController, SinglePolicy
from stlsynth.scenarios import ReachViaTransit
from stlsynth.stl import robustness


def _runs(rob, ctrl, dist):
    n = len(rob)
    z = np.zeros((n, 1, 1))
    return PolicyRollouts(
        z,
        z,
        np.asarray(rob, float),
        np.asarray(ctrl, float),
        np.asarray(dist, float),
        np.full(n, -1),
    )


def test_compare_by_hand():
    a = _runs([0.5, -0.1, 0.2, 0.3], [10, 20, 30, 40], [100, 110, 120, 130])
    b = _runs([0.1, 0.4, -0.2, 0.6], [1, 2, 3, 4], [50, 60, 70, 80])
    m = compare({"a": a, "b": b}, gamma=0.01)
    # Both satisfy instances 0 and 3 only.
    assert m["a"].n_jointly_satisfied == 2
    assert m["a"].mean_control_cost == pytest.approx((10 + 40) / 2)
    assert m["b"].mean_control_cost == pytest.approx((1 + 4) / 2)
    assert m["a"].accuracy == 0.75 and m["b"].accuracy == 0.75
    assert m["a"].mean_robustness == pytest.approx(0.225)
    assert m["a"].mean_total == pytest.approx(-0.225 + 0.01 * 25)
    assert m["b"].mean_distance_cost == pytest.approx(65)


def test_wilson_interval_by_hand():
    lo, hi = wilson_interval(8, 10)
    z = 1.959963984540054
    c = (0.8 + z * z / 20) / (1 + z * z / 10)
    h = z * math.sqrt(0.8 * 0.2 / 10 + z * z / 400) / (1 + z * z / 10)
    assert (lo, hi) == pytest.approx((c - h, c + h))
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0


def test_roll_out_scores_exactly():
    sc = ReachViaTransit()
    inst = sc.instances(0, "test", range(6))
    torch.manual_seed(0)
    policy = SinglePolicy(RNNController(5, 2, sc.system.u_min, sc.system.u_max))
    r = roll_out(sc, policy, inst)
    rho = robustness(sc.spec(torch.as_tensor(inst.params)), torch.as_tensor(r.X)).numpy()
    np.testing.assert_allclose(r.robustness, rho)
    np.testing.assert_allclose(r.control_cost, sc.control_cost(torch.as_tensor(r.U)).numpy())
    goal = sc.goal_center
    by_hand = sum(np.linalg.norm(r.X[:, k + 1, :2] - goal, axis=-1) for k in range(sc.horizon))
    np.testing.assert_allclose(r.distance_cost, by_hand)
    assert r.satisfied.tolist() == (rho > 0).tolist()
