"""Classifier, controller and policies: invariance, bounds, gradients, selection."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from stlsynth.errors import SignalError
from stlsynth.models import (
    ClassifierSwitch,
    DeepSetsClassifier,
    Objective,
    RNNController,
    Robustness,
    SimulateSelect,
    SinglePolicy,
    rollout,
)
from stlsynth.models.deepsets import canonical_order
from stlsynth.scenarios import ReachViaTransit
from stlsynth.stl import parse, robustness
from stlsynth.systems import Vehicle


def _params(b=6, n_obs=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n_obs, 3, generator=g) * 10


def test_outputs_are_exactly_equal_under_any_obstacle_permutation():
    torch.manual_seed(0)
    clf = DeepSetsClassifier(5, 3)
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), angle_dims=(2,), heading_dim=2)
    x0, p = torch.randn(6, 5), _params()
    logits = clf(x0, p)
    state = ctl.initial_state(x0, p)
    u, _ = ctl.step(x0, p, state)
    for perm in itertools.permutations(range(4)):
        q = p[:, list(perm)]
        assert torch.equal(clf(x0, q), logits)
        assert torch.equal(ctl.step(x0, q, state)[0], u)
    assert torch.equal(canonical_order(p[:, [3, 1, 0, 2]]), canonical_order(p))


def test_controls_stay_inside_the_bounds_for_any_input():
    torch.manual_seed(1)
    lo, hi = (-2.0, -10.0), (2.0, 10.0)
    ctl = RNNController(5, 2, lo, hi, hidden=8, angle_dims=(2,), heading_dim=2)
    with torch.no_grad():
        for p in ctl.out.parameters():
            p.mul_(1e3)  # saturate the output layer
    for scale in (1.0, 1e3, 1e30):
        x = torch.randn(64, 5) * scale
        p = _params(64, 2) * scale
        u, _ = ctl.step(x, p, ctl.initial_state(x, p))
        assert torch.isfinite(u).all()
        assert (u[:, 0] >= lo[0]).all() and (u[:, 0] <= hi[0]).all()
        assert (u[:, 1] >= lo[1]).all() and (u[:, 1] <= hi[1]).all()
    assert u.abs().amax(0).tolist() == [2.0, 10.0]


@pytest.mark.parametrize("cell", ["lstm", "gru", "rnn"])
def test_gradcheck_of_a_rollout_wrt_the_weights(cell):
    torch.manual_seed(2)
    veh = Vehicle()
    ctl = RNNController(
        5,
        2,
        veh.u_min,
        veh.u_max,
        hidden=3,
        cell=cell,
        obstacle_features=2,
        angle_dims=veh.angle_dims,
        heading_dim=veh.heading_dim,
    ).double()
    x0 = torch.randn(2, 5, dtype=torch.float64)
    p = _params(2, 2).double()
    names = [n for n, _ in ctl.named_parameters()]
    weights = tuple(w.detach().requires_grad_(True) for w in ctl.parameters())
    policy = SinglePolicy(ctl)
    pnames = [f"controller.{n}" for n in names]

    def run(*ws):
        X, U = torch.func.functional_call(policy, dict(zip(pnames, ws)), (veh, x0, p, 4))
        return X[:, 1:], U

    assert torch.autograd.gradcheck(run, weights)


def test_classifier_switch_routes_each_instance_to_its_cluster():
    torch.manual_seed(3)
    veh = Vehicle()
    clf = DeepSetsClassifier(5, 2, hidden_b=())  # nn_b is one linear layer
    with torch.no_grad():  # by hand: cluster 1 where x0[0] > 0, else cluster 0
        clf.nn_b[0].weight.zero_()
        clf.nn_b[0].bias.zero_()
        clf.nn_b[0].weight[1, 0] = 1.0
    c1 = RNNController(5, 2, veh.u_min, veh.u_max)
    c2 = RNNController(5, 2, veh.u_min, veh.u_max)
    x0, p = torch.randn(10, 5), _params(10, 2)
    policy = ClassifierSwitch(clf, [c1, c2])
    labels = policy.choose(x0, p)
    assert labels.tolist() == (x0[:, 0] > 0).long().tolist()
    assert 0 < labels.sum() < 10  # both clusters are used, so both branches are checked
    X, U = rollout(policy, veh, x0, p, 6)
    for c, ctl in enumerate([c1, c2]):
        idx = labels == c
        Xc, Uc = rollout(ctl, veh, x0[idx], p[idx], 6)
        torch.testing.assert_close(X[idx], Xc)
        torch.testing.assert_close(U[idx], Uc)
    with pytest.raises(ValueError, match="1 controllers for a classifier of 2 clusters"):
        ClassifierSwitch(clf, [c1])
    with pytest.raises(TypeError, match=r"needs a classifier \(n_classes, predict\), got None"):
        ClassifierSwitch(None, [c1])


def test_simulate_select_by_robustness_keeps_the_most_robust_run():
    torch.manual_seed(3)
    veh = Vehicle()
    c1 = RNNController(5, 2, veh.u_min, veh.u_max)
    c2 = RNNController(5, 2, veh.u_min, veh.u_max)
    x0, p = torch.randn(10, 5), _params(10, 2)
    spec = ReachViaTransit().spec(p)
    sim = SimulateSelect([c1, c2], Robustness())
    Xs, _ = rollout(sim, veh, x0, p, 6, spec=spec)
    r = torch.stack([robustness(spec, rollout(c, veh, x0, p, 6)[0]) for c in (c1, c2)])
    torch.testing.assert_close(robustness(spec, Xs), r.max(0).values)
    with pytest.raises(ValueError, match="needs the specification"):
        rollout(sim, veh, x0, p, 6)


def test_simulate_select_by_objective_matches_a_naive_loop():
    torch.manual_seed(4)
    sc = ReachViaTransit()
    veh = sc.system
    ctls = [RNNController(5, 2, veh.u_min, veh.u_max) for _ in range(3)]
    inst = sc.instances(0, "test", range(64))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    p = torch.as_tensor(inst.params, dtype=torch.float32)
    # Obstacle avoidance alone: untrained controllers satisfy it on many instances.
    spec = parse("G[0,25] !obs1 & G[0,25] !obs2", predicates=sc.predicates(p))
    gamma = 0.5  # large, so the cheaper controller often wins over the more robust one
    runs = [rollout(c, veh, x0, p, sc.horizon) for c in ctls]
    rho = [robustness(spec, X) for X, _ in runs]
    cost = [sc.control_cost(U) for _, U in runs]
    expected = []
    for i in range(len(x0)):  # naive: the satisfying controller of lowest objective
        sat = [c for c in range(3) if rho[c][i] > 0]
        if sat:
            expected.append(min(sat, key=lambda c: -rho[c][i] + gamma * cost[c][i]))
        else:
            expected.append(max(range(3), key=lambda c: rho[c][i]))
    sim = SimulateSelect(ctls, Objective(gamma, sc.control_cost))
    X, U = rollout(sim, veh, x0, p, sc.horizon, spec=spec)
    most_robust = torch.stack(rho, -1).argmax(-1)
    assert (torch.tensor(expected) != most_robust).sum() >= 5  # the two rules differ here
    for i, c in enumerate(expected):
        torch.testing.assert_close(X[i], runs[c][0][i])
        torch.testing.assert_close(U[i], runs[c][1][i])
    by_rob = SimulateSelect(ctls, Robustness())
    assert (robustness(spec, rollout(by_rob, veh, x0, p, sc.horizon, spec=spec)[0]) > 0).sum() == (
        robustness(spec, X) > 0
    ).sum()  # the rule changes which satisfying controller, never whether one satisfies


def test_policies_refuse_misuse_in_one_line():
    veh = Vehicle()
    ctl = RNNController(5, 2, veh.u_min, veh.u_max)
    with pytest.raises(ValueError, match="at least one controller"):
        SimulateSelect([])
    with pytest.raises(TypeError, match="takes Controllers, got a Linear"):
        SimulateSelect([torch.nn.Linear(2, 2)])
    with pytest.raises(TypeError, match="rule must be Robustness"):
        SimulateSelect([ctl], "objective")
    with pytest.raises(ValueError, match="gamma must be >= 0"):
        Objective(-1.0, lambda u: u.sum((1, 2)))
    with pytest.raises(ValueError, match="gamma must be a finite number"):
        Objective(float("nan"), lambda u: u.sum((1, 2)))
    with pytest.raises(TypeError, match="control_cost must be callable"):
        Objective(0.1, None)
    with pytest.raises(TypeError, match="runs a Controller or a Policy, got Linear"):
        rollout(torch.nn.Linear(2, 2), veh, torch.zeros(1, 5), torch.zeros(1, 1, 3), 2)
    with pytest.raises(TypeError, match="runs a Controller or a Policy, got Vehicle"):
        rollout(veh, ctl, torch.zeros(1, 5), torch.zeros(1, 1, 3), 2)  # the system first
    with pytest.raises(SignalError, match=r"x0 must have shape \(B, 5\), got \(1, 4\)"):
        rollout(ctl, veh, torch.zeros(1, 4), torch.zeros(1, 1, 3), 2)
    with pytest.raises(SignalError, match=r"params must have shape \(2, N_rows, width\)"):
        rollout(ctl, veh, torch.zeros(2, 5), torch.zeros(1, 1, 3), 2)
    with pytest.raises(ValueError, match="horizon must be an integer >= 0, got -1"):
        rollout(ctl, veh, torch.zeros(1, 5), torch.zeros(1, 1, 3), -1)


def test_bad_cell_name():
    with pytest.raises(ValueError, match="cell must be one of lstm, gru, rnn, got 'transformer'"):
        RNNController(5, 2, (-1, -1), (1, 1), cell="transformer")
    assert np.isfinite(RNNController(5, 2, (-1, -1), (1, 1)).u_max.numpy()).all()


def test_angle_features_make_the_controller_periodic_in_the_heading():
    torch.manual_seed(4)
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), angle_dims=(2,))
    x, p = torch.randn(8, 5, dtype=torch.float64), _params(8, 2).double()
    ctl = ctl.double()
    shifted = x.clone()
    shifted[:, 2] += 2 * torch.pi
    state = ctl.initial_state(x, p)
    torch.testing.assert_close(ctl.step(shifted, p, state)[0], ctl.step(x, p, state)[0])
    assert ctl.architecture()["angle_dims"] == [2]


def test_obstacle_inputs_by_hand_and_invariant_to_rotating_the_scene():
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), heading_dim=2).double()
    # Vehicle at (1, 1) heading +y; obstacle centre (1, 4), radius 2: 3 ahead, 0 left,
    # clearance 1. A second at (0, 1), radius 0.5: 0 ahead, 1 to the left, clearance 0.5.
    x = torch.tensor([[1.0, 1.0, torch.pi / 2, 0.7, 0.0]], dtype=torch.float64)
    p = torch.tensor([[[1.0, 4.0, 2.0], [0.0, 1.0, 0.5]]], dtype=torch.float64)
    (z,) = ctl.obstacle_inputs(x, p)  # one set: the discs
    want = [[0.0, 3.0, 2.0, 1.0, 3.0, 0.0], [-1.0, 0.0, 0.5, 0.5, 0.0, 1.0]]
    torch.testing.assert_close(z[0], torch.tensor(want, dtype=torch.float64))
    # Rotating positions, centres and heading together leaves clearance and body frame alone.
    g = torch.Generator().manual_seed(5)
    x = torch.randn(16, 5, generator=g, dtype=torch.float64)
    p = torch.rand(16, 3, 3, generator=g, dtype=torch.float64) * 5
    a = torch.rand(16, 1, generator=g, dtype=torch.float64) * 6.3
    rot = torch.cat([torch.cos(a), -torch.sin(a), torch.sin(a), torch.cos(a)], -1).view(16, 2, 2)
    xr, pr = x.clone(), p.clone()
    xr[:, :2] = (rot @ x[:, :2, None])[..., 0]
    xr[:, 2] = x[:, 2] + a[:, 0]
    pr[..., :2] = (rot[:, None] @ p[..., :2, None])[..., 0]
    torch.testing.assert_close(
        ctl.obstacle_inputs(xr, pr)[0][..., 3:], ctl.obstacle_inputs(x, p)[0][..., 3:]
    )


@pytest.mark.parametrize(
    "module",
    [
        DeepSetsClassifier(4, 3, n_param=5, hidden_a=(7, 6), hidden_b=(5,)),
        RNNController(
            5,
            2,
            (-2.5, -10.0),
            (2.0, 10.0),
            hidden=6,
            cell="gru",
            n_param=3,
            position_dims=(0, 1),
            obstacle_features=4,
            angle_dims=(2,),
            heading_dim=2,
        ),
        RNNController(
            4, 2, (-1.0, -1.0), (1.0, 1.0), environment=[["t", "box", 2, 2, 4]], pooling="rows"
        ),
        DeepSetsClassifier(4, 3, environment=[["t", "box", 2, 2, 4]], pooling="rows"),
    ],
)
def test_architecture_survives_json_and_rebuilds_the_same_shapes(module):
    """Model files store ``architecture()`` as JSON and rebuild from it: every argument
    must come back, and the rebuilt module must have the same tensors."""
    import json

    arch = json.loads(json.dumps(module.architecture()))
    kind = arch.pop("kind")
    assert kind == type(module).__name__
    rebuilt = type(module)(**arch)
    assert rebuilt.architecture() == module.architecture()
    want = {k: (v.shape, v.dtype) for k, v in module.state_dict().items()}
    assert {k: (v.shape, v.dtype) for k, v in rebuilt.state_dict().items()} == want


def _rows_controller(pooling):
    torch.manual_seed(3)
    environment = [["obstacles", "disc", 2, 2, 3], ["targets", "disc", 3, 2, 3]]
    return RNNController(4, 2, (-1.0, -1.0), (1.0, 1.0), environment=environment, pooling=pooling)


def test_a_controller_reading_rows_in_order_tells_rows_apart_where_the_sum_cannot():
    by_sum, by_rows = _rows_controller("sum"), _rows_controller("rows")
    assert by_rows.cell.input_size - by_sum.cell.input_size == 16 * (2 + 3 - 2)
    x, p = torch.randn(6, 4), _params(n_obs=5)
    swapped = p[:, [0, 1, 3, 2, 4]]  # two targets exchanged
    for ctl in (by_sum, by_rows):
        ctl.fit_normalization(x, p)
    assert torch.equal(by_sum.observe(x, swapped), by_sum.observe(x, p))
    seen, seen_swapped = by_rows.observe(x, p), by_rows.observe(x, swapped)
    # The targets' codes (16 columns per row, after the state and two obstacles) swap places.
    start = 4 + 2 * 16
    first, second = slice(start, start + 16), slice(start + 16, start + 32)
    torch.testing.assert_close(seen_swapped[:, first], seen[:, second], rtol=0, atol=0)
    torch.testing.assert_close(seen_swapped[:, second], seen[:, first], rtol=0, atol=0)
    torch.testing.assert_close(seen_swapped[:, :start], seen[:, :start], rtol=0, atol=0)


def test_reading_rows_in_order_needs_a_number_of_rows_per_set():
    with pytest.raises(ValueError, match="pooling 'rows' needs an environment schema"):
        RNNController(4, 2, (-1.0, -1.0), (1.0, 1.0), pooling="rows")
    with pytest.raises(ValueError, match="pooling must be 'sum' or 'rows'"):
        RNNController(4, 2, (-1.0, -1.0), (1.0, 1.0), pooling="max")


def _rows_classifier(pooling):
    torch.manual_seed(5)
    environment = [["obstacles", "disc", 2, 2, 3], ["targets", "disc", 3, 2, 3]]
    return DeepSetsClassifier(4, 3, hidden_a=(8, 6), environment=environment, pooling=pooling)


def test_a_classifier_reading_rows_is_the_sum_one_when_its_weights_are_tied_across_rows():
    by_sum, by_rows = _rows_classifier("sum"), _rows_classifier("rows")
    x, p = torch.randn(6, 4), _params(n_obs=5)
    for clf in (by_sum, by_rows):
        clf.fit_normalization(x, p)
    by_rows.nn_a.load_state_dict(by_sum.nn_a.state_dict())
    by_rows.nn_b[1:].load_state_dict(by_sum.nn_b[1:].state_dict())
    W = by_sum.nn_b[0].weight  # columns: the state (4), then a code of 6 per set
    tied = [W[:, :4], W[:, 4:10], W[:, 4:10], W[:, 10:16], W[:, 10:16], W[:, 10:16]]
    with torch.no_grad():
        by_rows.nn_b[0].weight.copy_(torch.cat(tied, 1))
        by_rows.nn_b[0].bias.copy_(by_sum.nn_b[0].bias)
    # W (sum_j phi_j) = sum_j W phi_j: equal logits, up to the order of the sums' rounding
    torch.testing.assert_close(by_rows(x, p), by_sum(x, p), rtol=1e-5, atol=1e-5)
    swapped = p[:, [0, 1, 3, 2, 4]]  # two targets exchanged
    torch.testing.assert_close(by_sum(x, swapped), by_sum(x, p), rtol=0, atol=0)
    free = _rows_classifier("rows")
    free.fit_normalization(x, p)
    assert not torch.allclose(free(x, swapped), free(x, p))


def test_a_classifier_reading_rows_needs_a_number_of_rows_per_set():
    with pytest.raises(ValueError, match="classifier pooling 'rows' needs an environment schema"):
        DeepSetsClassifier(4, 3, pooling="rows")
    with pytest.raises(ValueError, match="classifier pooling must be 'sum' or 'rows'"):
        DeepSetsClassifier(4, 3, pooling="mean")
