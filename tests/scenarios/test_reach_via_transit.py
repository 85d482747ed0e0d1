"""The paper's scenario: the sampler's constraints, the specification, costs and guesses."""

from __future__ import annotations

import math

import casadi
import matplotlib
import numpy as np
import pytest
import torch

from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError
from stlsynth.scenarios import ReachViaTransit, build_scenario, make_scenario
from stlsynth.stl import Smooth, parse, robustness, to_casadi
from stlsynth.systems import trajectory

matplotlib.use("Agg")


def _box_distance(points, rect):
    lo, hi = np.asarray(rect[0]), np.asarray(rect[1])
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0), axis=-1)


def test_sampler_constraints_hold_on_10000_samples():
    sc = ReachViaTransit()
    inst = sc.sample(10_000, np.random.default_rng(0))
    x0, obs = inst.x0, inst.params
    assert x0.shape == (10_000, 5) and obs.shape == (10_000, 2, 3)
    assert np.all((x0[:, 0] >= 2) & (x0[:, 0] <= 12) & (x0[:, 1] >= 1) & (x0[:, 1] <= 2))
    assert np.all(np.abs(x0[:, 2]) <= math.pi) and np.all(x0[:, 4] == 0)
    assert np.all((x0[:, 3] >= 0.5) & (x0[:, 3] <= 1.0))
    c, r = obs[..., :2], obs[..., 2]
    assert np.all((c[..., 0] >= 2) & (c[..., 0] <= 14) & (c[..., 1] >= 3) & (c[..., 1] <= 14))
    assert np.all((r >= 1.5) & (r <= 2.0))
    assert np.all(np.linalg.norm(c[:, 0] - c[:, 1], axis=-1) > r[:, 0] + r[:, 1])
    for region in (*sc.transits, sc.goal):
        assert np.all(_box_distance(c, region) > r)
    assert np.all(np.linalg.norm(x0[:, None, :2] - c, axis=-1) >= r + 0.25)
    # The draws cover their ranges (not stuck in a corner).
    assert c[..., 0].min() < 2.5 and c[..., 0].max() > 13.5 and x0[:, 2].std() > 1.5


def test_instances_depend_only_on_their_own_seed():
    sc = ReachViaTransit()
    a = sc.instances(7, "solve", [3, 4, 5])
    b = sc.instances(7, "solve", [5, 3])
    np.testing.assert_array_equal(a.x0[[2, 0]], b.x0)
    np.testing.assert_array_equal(a.params[[2, 0]], b.params)
    c = sc.instances(7, "test", [3])
    assert not np.array_equal(a.x0[0], c.x0[0])


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"obstacle_radius": (3.0, 2.0)}, "obstacle_radius"),
        ({"obstacle_radius": (9.0, 9.5)}, "obstacle_radius"),
        ({"init_position": ((12.0, 1.0), (2.0, 2.0))}, "init_position"),
        ({"goal": "the top"}, "goal"),
        ({"horizon": 0}, "horizon"),
        ({"gamma": -1.0}, "gamma"),
        ({"R": (10.0, -1.0)}, "R"),
        ({"max_tries": 0}, "max_tries"),
    ],
)
def test_impossible_configurations_name_the_field(options, field):
    with pytest.raises(ConfigError, match=field):
        ReachViaTransit(**options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"init_speed": (math.nan, 1.0)}, "init_speed[0] must be a finite number, got nan"),
        ({"init_speed": (0.5, math.inf)}, "init_speed[1] must be a finite number, got inf"),
        ({"R": (math.inf, 1.0)}, "R[0] must be a finite number, got inf"),
        ({"clearance": math.nan}, "clearance must be a finite number, got nan"),
        ({"gamma": -math.inf}, "gamma must be a finite number, got -inf"),
        ({"goal": ((6.0, 14.0), (10.0, math.nan))}, "goal[1][1] must be a finite number"),
        ({"mass": math.nan}, "mass must be a finite number, got nan"),
        ({"u_max": (2.0, math.inf)}, "u_max[1] must be a finite number, got inf"),
    ],
)
def test_non_finite_fields_are_refused_at_construction_not_in_the_solver(options, message):
    with pytest.raises(ConfigError) as info:
        ReachViaTransit(**options)
    assert str(info.value).startswith(message)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"clearance": "x"}, "clearance must be a number, got 'x'"),
        ({"n_obstacles": 2.5}, "n_obstacles must be an integer, got 2.5"),
        ({"horizon": "25"}, "horizon must be an integer, got '25'"),
        ({"R": (10.0, "one")}, "R[1] must be a number, got 'one'"),
        ({"init_theta": 0.0}, "init_theta must be a list, got 0.0"),
        ({"transits": ((0, 7), (3, 10))}, "transits[0][0] must be a list, got 0"),
        ({"u_min": (-2.0, -10.0, 0.0)}, "u_min must be a list of 2 entries"),
    ],
)
def test_a_field_of_the_wrong_type_is_named_before_any_comparison(options, message):
    with pytest.raises(ConfigError) as info:
        ReachViaTransit(**options)
    assert str(info.value).startswith(message)


def test_cross_field_constraints_name_the_field():
    with pytest.raises(ConfigError, match=r"^u_min must be below u_max \[2.0, 10.0\]"):
        ReachViaTransit(u_min=(-2.0, 10.0))
    with pytest.raises(ConfigError, match=r"^obstacle_radius must fit in the workspace"):
        ReachViaTransit(obstacle_radius=(8.5, 9.0))
    # Equal ends of a range are a fixed value, allowed; a disc exactly the workspace's width fits.
    sc = ReachViaTransit(init_speed=(0.7, 0.7), obstacle_radius=(8.0, 8.0), n_obstacles=0)
    assert sc.sample(3, np.random.default_rng(0)).x0[:, 3].tolist() == [0.7, 0.7, 0.7]


def test_unsatisfiable_sampler_gives_a_clear_error_in_bounded_time():
    sc = ReachViaTransit(n_obstacles=12, max_tries=200)
    with pytest.raises(ConfigError, match=r"^scenario.n_obstacles: could not place 12 obstacles"):
        sc.sample(1, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="n must be"):
        ReachViaTransit().sample(0, np.random.default_rng(0))


def test_a_configuration_with_more_obstacles_than_fit_is_refused_naming_the_key():
    scenario = build_scenario(config_from_dict({"scenario": {"n_obstacles": 500}}).scenario)
    with pytest.raises(ConfigError) as info:
        scenario.sample(1, np.random.default_rng(0))
    message = str(info.value)
    assert message.startswith("scenario.n_obstacles: could not place 500 obstacles")
    assert "within scenario.max_tries = 10000 draws" in message and "\n" not in message


def test_registry():
    assert isinstance(make_scenario("reach_via_transit", horizon=10), ReachViaTransit)
    with pytest.raises(ConfigError, match="unknown scenario 'maze'"):
        make_scenario("maze")
    with pytest.raises(ConfigError, match="unknown option"):
        make_scenario("reach_via_transit", speed=3)


def test_spec_is_the_papers_and_batched_params_match_casadi():
    sc = ReachViaTransit()
    assert sc.spec_text() == (
        "(F[0,25] transit1 | F[0,25] transit2) & F[0,25] goal & G[0,25] !obs1 & G[0,25] !obs2"
    )
    inst = sc.sample(5, np.random.default_rng(1))
    X = torch.from_numpy(np.random.default_rng(2).uniform(0, 16, size=(5, 26, 5)))
    batched = robustness(sc.spec(torch.from_numpy(inst.params)), X, Smooth(10.0))
    traj, P = casadi.SX.sym("X", 26, 5), casadi.SX.sym("P", 2, 3)
    f = casadi.Function("rho", [traj, P], [to_casadi(sc.spec(P), traj, Smooth(10.0))])
    for i in range(5):
        single = robustness(sc.spec(inst.params[i]), X[i : i + 1], Smooth(10.0))
        assert single.item() == pytest.approx(batched[i].item(), abs=1e-12)
        assert float(f(X[i].numpy(), inst.params[i])) == pytest.approx(batched[i].item(), abs=1e-9)
    # The text is the paper's formula over the named predicates.
    assert parse(sc.spec_text(), sc.predicates(inst.params)) == sc.spec(inst.params)


def test_stage_cost_is_the_R_norm():
    sc = ReachViaTransit()
    u = torch.tensor([[[1.0, 2.0], [0.0, 0.0]]], dtype=torch.float64)
    assert sc.control_cost(u).item() == pytest.approx(math.sqrt(10 + 4))
    c = sc.control_cost_casadi(casadi.DM([[1.0, 2.0], [0.0, 0.0]]), 0.0)
    assert float(c) == pytest.approx(math.sqrt(14))
    assert sc.objective(0.5, 10.0) == pytest.approx(-0.5 + 0.01 * 10)


def test_initial_guesses_are_homotopy_aware_and_bounded():
    sc = ReachViaTransit()
    inst = sc.sample(50, np.random.default_rng(3))
    names, wps, blocking = sc.guess_waypoints(inst.x0, inst.params)
    assert names[0] == "transit1" and "transit2+obs2R" in names and len(names) == 10
    assert wps.shape == (50, 10, 3, 2) and blocking[:, [0, 5]].all()
    g = sc.initial_guesses(inst.x0[0], inst.params[0])
    assert {"zero", "transit1", "transit2"} <= set(g)
    for u in g.values():
        assert u.shape == (25, 2)
        assert np.all(u >= np.array(sc.u_min) - 1e-12) and np.all(u <= np.array(sc.u_max) + 1e-12)
    # Left and right detours of an obstacle pass it on opposite sides.
    i = names.index("transit1+obs1L")
    left, right = wps[:, i], wps[:, i + 1]
    c = inst.params[:, 0, :2]
    assert np.all(np.linalg.norm(left - right, axis=-1).max(-1) > 2 * 1.5)
    mid = (left + right) / 2
    assert np.allclose(mid[np.arange(50), np.argmax(np.linalg.norm(left - right, axis=-1), 1)], c)


def test_plot_returns_the_axes():
    import matplotlib.pyplot as plt

    sc = ReachViaTransit()
    fig, ax = plt.subplots()
    out = sc.plot(ax, sc.sample(1, np.random.default_rng(0)).params[0])
    assert out is ax and len(ax.patches) == 2 + 1 + 1 + 1 + 2
    plt.close(fig)


def test_unavoidable_collision_by_hand_and_against_random_controls():
    sc = ReachViaTransit()
    x0 = np.array([[5.0, 1.5, math.pi / 2, 1.0, 0.0], [5.0, 1.5, -math.pi / 2, 0.5, 0.0]])
    # A disc 2 straight ahead of the first vehicle (its first step ends 1 from the centre,
    # inside the radius 1.5); the second one drives away from it.
    params = np.array([[[5.0, 3.5, 1.5], [12.0, 12.0, 1.5]]] * 2)
    np.testing.assert_array_equal(sc.unavoidable_collision(x0, params), [1, 0])
    # On instances of the paper's sampler (docs/scenario.md): wherever a collision is proven,
    # every control sequence tried (uniform and bang-bang) ends inside that disc at that step.
    inst = ReachViaTransit(reject_infeasible=False).instances(0, "test", range(400))
    steps = sc.unavoidable_collision(inst.x0, inst.params)
    assert (steps > 0).sum() >= 5 and (steps > 1).sum() >= 2
    rng = np.random.default_rng(0)
    lo, hi = np.array(sc.system.u_min), np.array(sc.system.u_max)
    u = np.concatenate(
        [rng.uniform(lo, hi, size=(200, 8, 2)), np.where(rng.random((200, 8, 2)) < 0.5, lo, hi)]
    )
    for i in np.nonzero(steps)[0]:
        x0 = torch.from_numpy(np.tile(inst.x0[i], (400, 1)))
        X = trajectory(sc.system, x0, torch.from_numpy(u))
        p = X[:, steps[i], :2].numpy()
        dist = np.linalg.norm(p[:, None, :] - inst.params[i, None, :, :2], axis=-1)
        assert (dist < inst.params[i, None, :, 2]).any(1).all()
    with pytest.raises(ConfigError, match="need x0"):
        sc.unavoidable_collision(inst.x0[0], inst.params)


def _hull_proof(sc, x0, params, steps=8):
    """The proof by hulls alone, without the quick test of a reachable path first."""
    found = np.zeros(len(x0), dtype=int)
    for i in range(len(x0)):
        for k, points in enumerate(sc.system.position_hulls(x0[i], steps)):
            dist = np.linalg.norm(points[None, :, :] - params[i, :, None, :2], axis=-1)
            if (dist.max(1) < params[i, :, 2]).any():
                found[i] = k + 1
                break
    return found


def test_the_quick_path_test_changes_no_proof():
    sc = ReachViaTransit(reject_infeasible=False)
    inst = sc.instances(3, "test", range(500))
    # Discs moved onto the vehicle's early path too, so that many proofs are near misses.
    params = inst.params.copy()
    params[::3, 0, :2] = inst.x0[::3, :2] + 2.0 * inst.x0[::3, 3:4] * np.stack(
        [np.cos(inst.x0[::3, 2]), np.sin(inst.x0[::3, 2])], -1
    )
    for p in (inst.params, params):
        found = sc.unavoidable_collision(inst.x0, p)
        np.testing.assert_array_equal(found, _hull_proof(sc, inst.x0, p))
    assert (found > 0).sum() >= 20 and (found > 1).sum() >= 5
    # Controls that exclude zero put the path on the hull's edge, where only rounding (which
    # grows with the state's size) tells them apart: the margin must grow with it.
    edge = ReachViaTransit(u_min=(0.5, 1.0), u_max=(2.0, 10.0), n_obstacles=1)
    x0 = np.array([[-4.657492450546526, 9.61431155709959, 12411.459350118123, 723.3154269444892]])
    x0 = np.append(x0, [[952.8939052977121]], axis=1)
    disc = np.array([[[784.210809586079, -519.8212410156297, 1000.0000000000002]]])
    assert _hull_proof(edge, x0, disc)[0] > 0
    np.testing.assert_array_equal(edge.unavoidable_collision(x0, disc), _hull_proof(edge, x0, disc))


def test_reject_infeasible_draws_only_instances_without_a_proven_collision():
    plain, strict = ReachViaTransit(reject_infeasible=False), ReachViaTransit()
    a = plain.instances(0, "test", range(300))
    b = strict.instances(0, "test", range(300))
    proven = plain.unavoidable_collision(a.x0, a.params) > 0
    assert proven.sum() >= 3 and not (strict.unavoidable_collision(b.x0, b.params) > 0).any()
    # Only the rejected draws change: the other instances are the same draws.
    keep = ~proven
    np.testing.assert_array_equal(a.x0[keep], b.x0[keep])
    np.testing.assert_array_equal(a.params[keep], b.params[keep])
    with pytest.raises(ConfigError, match="reject_infeasible must be true or false"):
        ReachViaTransit(reject_infeasible="yes")
