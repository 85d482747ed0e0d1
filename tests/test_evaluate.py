"""The paper's metrics against hand computations and recomputation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stlsynth.evaluate import PolicyRollouts, compare, evaluate_policy, wilson_interval
from stlsynth.models import (
    ClassifierSwitch,
    DeepSetsClassifier,
    RNNController,
    Robustness,
    SimulateSelect,
    SinglePolicy,
)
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


def test_evaluate_policy_scores_exactly():
    sc = ReachViaTransit()
    inst = sc.instances(0, "test", range(6))
    torch.manual_seed(0)
    policy = SinglePolicy(RNNController(5, 2, sc.system.u_min, sc.system.u_max))
    r = evaluate_policy(sc, policy, inst)
    rho = robustness(sc.spec(torch.as_tensor(inst.params)), torch.as_tensor(r.X)).numpy()
    np.testing.assert_allclose(r.robustness, rho)
    np.testing.assert_allclose(r.control_cost, sc.control_cost(torch.as_tensor(r.U)).numpy())
    goal = sc.goal_center
    by_hand = sum(np.linalg.norm(r.X[:, k + 1, :2] - goal, axis=-1) for k in range(sc.horizon))
    np.testing.assert_allclose(r.distance_cost, by_hand)
    assert r.satisfied.tolist() == (rho > 0).tolist()
    assert r.cluster.tolist() == [-1] * 6  # a single controller chooses no cluster


def _controllers(sc, n):
    torch.manual_seed(1)
    return [RNNController(5, 2, sc.system.u_min, sc.system.u_max) for _ in range(n)]


def test_evaluate_policy_records_the_cluster_the_classifier_chose():
    sc = ReachViaTransit()
    inst = sc.instances(0, "test", range(8))
    clf = DeepSetsClassifier(5, 2, hidden_b=())
    with torch.no_grad():  # by hand: cluster 1 where x0[1] > its median, else cluster 0
        clf.nn_b[0].weight.zero_()
        clf.nn_b[0].bias.zero_()
        clf.nn_b[0].weight[1, 1] = 1.0
        clf.nn_b[0].bias[1] = -float(np.median(inst.x0[:, 1]))
    ctls = _controllers(sc, 2)
    r = evaluate_policy(sc, ClassifierSwitch(clf, ctls), inst)
    expected = (inst.x0[:, 1] > np.median(inst.x0[:, 1])).astype(int)
    assert 0 < expected.sum() < 8
    assert r.cluster.tolist() == expected.tolist()
    for c in (0, 1):  # each instance driven by its cluster's controller
        idx = expected == c
        alone = evaluate_policy(sc, SinglePolicy(ctls[c]), sc.instances(0, "test", range(8)))
        np.testing.assert_allclose(r.robustness[idx], alone.robustness[idx], atol=1e-6)
    assert (
        evaluate_policy(sc, SimulateSelect(ctls, Robustness()), inst).cluster.tolist() == [-1] * 8
    )


def test_simulate_select_scores_the_best_of_its_controllers():
    sc = ReachViaTransit()
    inst = sc.instances(0, "test", range(8))
    ctls = _controllers(sc, 3)
    best = evaluate_policy(sc, SimulateSelect(ctls, Robustness()), inst).robustness
    each = np.stack([evaluate_policy(sc, SinglePolicy(c), inst).robustness for c in ctls])
    np.testing.assert_allclose(best, each.max(0), atol=1e-6)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_an_evaluation_on_cuda_without_one_is_one_line_naming_the_key():
    from stlsynth.config import config_from_dict
    from stlsynth.errors import ConfigError
    from stlsynth.experiment import check_config

    with pytest.raises(ConfigError) as info:
        check_config(config_from_dict({"evaluate": {"device": "cuda"}}))
    assert str(info.value).startswith("evaluate.device: is 'cuda' but torch sees no CUDA")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_an_evaluation_on_cuda_scores_as_on_the_cpu_within_float32_rounding():
    sc = ReachViaTransit()
    inst = sc.instances(0, "test", range(64))
    policy = ClassifierSwitch(DeepSetsClassifier(5, 2), _controllers(sc, 2))
    cpu = evaluate_policy(sc, policy, inst)
    gpu = evaluate_policy(sc, policy, inst, device="cuda")
    np.testing.assert_allclose(gpu.X, cpu.X, rtol=1e-4, atol=1e-4)
    assert next(policy.parameters()).device.type == "cpu"
