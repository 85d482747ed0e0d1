"""The optimal-control solvers: dynamics, bounds and robustness of what they store, the
multi-start finding the better homotopy class, and failures recorded on the instance."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stlsynth.errors import ConfigError
from stlsynth.options import BatchedOptions, IpoptOptions
from stlsynth.scenarios import ReachViaTransit
from stlsynth.seeding import instance_rng
from stlsynth.stl import robustness
from stlsynth.systems import trajectory
from stlsynth.trajopt import IpoptSolver
from stlsynth.trajopt.gradient import BatchedSolver, HybridOptions, HybridSolver
from stlsynth.trajopt.result import StartResult, best_result, evaluate_controls
from stlsynth.trajopt.run import solve_instances

FAST_IPOPT = IpoptOptions(max_iter=150, max_starts=4)
FAST_BATCHED = BatchedOptions(iterations=80, random_starts=1)


@pytest.fixture(scope="module")
def scenario():
    return ReachViaTransit()


@pytest.fixture(scope="module")
def instances(scenario):
    return scenario.instances(0, "solve", range(4))


def _check_invariants(scenario, instances, result):
    X = trajectory(scenario.system, torch.from_numpy(result.x0), torch.from_numpy(result.U))
    np.testing.assert_allclose(result.X, X.numpy(), atol=1e-9, rtol=0)
    np.testing.assert_array_equal(result.x0, instances.x0)
    lo, hi = np.array(scenario.u_min), np.array(scenario.u_max)
    assert np.all(result.U >= lo) and np.all(result.U <= hi)
    rho = robustness(scenario.spec(torch.from_numpy(result.params)), torch.from_numpy(result.X))
    np.testing.assert_allclose(result.robustness, rho.numpy(), atol=1e-12)
    cost = scenario.control_cost(torch.from_numpy(result.U)).numpy()
    np.testing.assert_allclose(result.objective, -result.robustness + scenario.gamma * cost)
    assert not result.failed.any()


@pytest.mark.parametrize(
    "make",
    [
        lambda sc: IpoptSolver(sc, FAST_IPOPT),
        lambda sc: IpoptSolver(
            sc, IpoptOptions(formulation="epigraph", max_iter=150, max_starts=3)
        ),
        lambda sc: BatchedSolver(sc, FAST_BATCHED),
        lambda sc: HybridSolver(sc, HybridOptions(FAST_BATCHED, FAST_IPOPT, polish=1)),
    ],
    ids=["ipopt", "ipopt-epigraph", "batched", "hybrid"],
)
def test_stored_solutions_satisfy_dynamics_bounds_and_robustness(scenario, instances, make):
    solver = make(scenario)
    result = solve_instances(scenario, solver, instances, seed=0)
    _check_invariants(scenario, instances, result)
    assert set(result.method) == {solver.method}
    assert result.satisfied.mean() >= 0.5  # these solvers do solve most instances


def _side(X, c, a, b):
    """Which side of the line a->b the trajectory passes obstacle centre c (+1 left)."""
    p = X[:, :2]
    k = np.argmin(np.linalg.norm(p - c, axis=1))
    d = b - a
    return np.sign(d[0] * (p[k, 1] - c[1]) - d[1] * (p[k, 0] - c[0]))


def test_multi_start_keeps_a_solution_of_the_better_homotopy_class():
    # One transit region, and one obstacle straight ahead on the way from it to the goal,
    # offset to the right of the line from the transit's corner (3, 10) to the goal's
    # near corner: passing on its left is the short way round.
    sc = ReachViaTransit(transits=(((0.0, 7.0), (3.0, 10.0)),), n_obstacles=1)
    a, b = np.array([3.0, 10.0]), np.array([6.5, 14.5])
    d = (b - a) / np.linalg.norm(b - a)
    c = a + 0.5 * (b - a) - 0.8 * np.array([-d[1], d[0]])
    x0 = np.array([4.0, 1.5, 2.0, 0.7, 0.0])
    params = np.array([[c[0], c[1], 1.5]])
    solver = IpoptSolver(sc, IpoptOptions(random_starts=0))
    best = solver.solve(x0, params)
    assert {"transit1+obs1L", "transit1+obs1R", "zero"} <= {s.start for s in best.starts}
    assert best.robustness > 0
    assert _side(best.X, c, a, b) == 1.0  # passes left of the obstacle
    # The kept start is the best of the starts it tried.
    assert best.objective == min(s.objective for s in best.starts)
    # Each class on its own: the left one is clearly better, and multi-start found it. Which
    # local optimum a start reaches within the left class depends on the machine's rounding
    # (two left starts end 0.007 apart on some CPUs), so the kept solution is only required
    # to be no worse than the forced left start (it tried that start) and clearly better
    # than every start that ends on the right.
    guesses = sc.initial_guesses(x0, params)
    forced = {
        k: solver.solve(x0, params, guesses={k: guesses[k]})
        for k in ("transit1+obs1L", "transit1+obs1R", "zero")
    }
    sides = {k: _side(r.X, c, a, b) for k, r in forced.items()}
    left = min(r.objective for k, r in forced.items() if sides[k] == 1.0)
    right = min(r.objective for k, r in forced.items() if sides[k] == -1.0)
    assert left < right - 0.3
    assert best.objective <= left + 1e-9
    assert best.objective < right - 0.3
    # A single start from zero control does not find it.
    assert forced["zero"].objective > best.objective + 0.3


def test_failed_starts_and_instances_are_recorded(scenario, instances, monkeypatch):
    solver = IpoptSolver(scenario, FAST_IPOPT)
    x0, p = instances.x0[0], instances.params[0]
    bad = {"nan": np.full((25, 2), np.nan), "zero": np.zeros((25, 2))}
    res = solver.solve(x0, p, guesses=bad)
    assert not res.failed and res.start == "zero"
    assert {s.start for s in res.starts} == {"nan", "zero"}

    original = IpoptSolver.solve

    def flaky(self, x0, params, rng=None, guesses=None):
        if x0[0] == instances.x0[1, 0]:
            raise RuntimeError("solver exploded")
        return original(self, x0, params, rng, guesses)

    monkeypatch.setattr(IpoptSolver, "solve", flaky)
    result = solve_instances(scenario, solver, instances[:3], seed=0)
    assert result.failed.tolist() == [False, True, False]
    assert result.status[1] == "error: RuntimeError: solver exploded"
    assert not result.satisfied[1]


def test_random_starts_come_from_the_instance_seed(scenario, instances):
    solver = IpoptSolver(scenario, FAST_IPOPT)
    a = solver.starts(instances.x0[0], instances.params[0], instance_rng(0, "solve-starts", 0))
    b = solver.starts(instances.x0[0], instances.params[0], instance_rng(0, "solve-starts", 0))
    assert all(np.array_equal(a[k], b[k]) for k in a)


class _NoHeuristicForTheLast(ReachViaTransit):
    """The paper's scenario, but no heuristic guess is kept for the last instance."""

    def guess_waypoints(self, x0, params, detour_margin=1.0):
        names, waypoints, keep = super().guess_waypoints(x0, params, detour_margin)
        keep = keep.copy()
        keep[-1] = False
        return names, waypoints, keep


HEURISTIC_ONLY = BatchedOptions(iterations=20, zero_start=False, random_starts=0)


@pytest.mark.parametrize(
    "make",
    [
        lambda sc: BatchedSolver(sc, HEURISTIC_ONLY),
        lambda sc: HybridSolver(sc, HybridOptions(HEURISTIC_ONLY, FAST_IPOPT, polish=1)),
    ],
    ids=["batched", "hybrid"],
)
def test_batched_solvers_record_an_instance_without_starts_as_failed(make):
    sc = _NoHeuristicForTheLast()
    instances = sc.instances(0, "solve", range(3))
    result = solve_instances(sc, make(sc), instances, seed=0)
    assert len(result.failed) == 3
    assert result.failed.tolist() == [False, False, True]
    assert result.status[2] == "error: no starts"
    np.testing.assert_array_equal(result.x0, instances.x0)


def test_hybrid_options_refuse_a_bool_polish_and_options_of_the_wrong_kind():
    with pytest.raises(ConfigError, match=r"^hybrid\.polish must be an integer, got True$"):
        HybridOptions(polish=True)
    with pytest.raises(ConfigError, match=r"^hybrid\.polish must be >= 1, got 0$"):
        HybridOptions(polish=0)
    with pytest.raises(ConfigError, match=r"^hybrid\.batched must be BatchedOptions options"):
        HybridOptions(batched=FAST_IPOPT)


@pytest.mark.parametrize("options", [IpoptOptions, BatchedOptions])
def test_every_solver_refuses_options_without_starts(options):
    section = "ipopt" if options is IpoptOptions else "batched"
    with pytest.raises(ConfigError, match=rf"^{section}: no starts enabled"):
        options(zero_start=False, heuristic_starts=False, random_starts=0)


def test_best_result_keeps_the_first_lowest_exact_objective_and_scores_every_start(
    scenario, instances
):
    x0, params = instances.x0[0], instances.params[0]
    T, nu = scenario.horizon, scenario.system.n_u
    ramp = np.linspace(-1, 1, T * nu).reshape(T, nu)
    controls = {"zero": np.zeros((T, nu)), "ramp": ramp, "ramp-again": ramp.copy()}
    starts = [
        StartResult("zero", "ok", 3, 0.1, math.inf),
        StartResult("broken", "error: RuntimeError: boom", 0, 0.2, math.inf),
        StartResult("ramp", "acceptable", 7, 0.1, math.inf),
        StartResult("ramp-again", "ok", 5, 0.1, math.inf),
    ]
    res = best_result(scenario, x0, params, controls, starts, 0.5, "ipopt")
    batch = (np.repeat(x0[None], 3, 0), np.repeat(params[None], 3, 0))
    want = evaluate_controls(scenario, *batch, np.stack(list(controls.values())))[-1]
    assert want[1] == want[2] < want[0]  # the ramp beats zero control, twice
    assert [s.objective for s in res.starts] == [want[0], math.inf, want[1], want[2]]
    assert (res.start, res.status, res.iterations) == ("ramp", "acceptable", 7)
    assert res.objective == want[1] and res.solve_time == 0.5 and not res.failed

    none = best_result(scenario, x0, params, {}, starts[1:2], 0.5, "ipopt")
    assert none.failed and none.status == "error: RuntimeError: boom"
    assert best_result(scenario, x0, params, {}, [], 0.5, "ipopt").status == "error: no starts"
