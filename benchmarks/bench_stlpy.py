"""The optimal-control solvers against stlpy's, on stlpy's own fixed benchmark instances.

For each built-in stlpy-family scenario (``configs/stlpy_*.toml``), on the instance of
stlpy's examples (its map, its initial state, the scenario's horizon): stlsynth's IPOPT
multi-start and batched solvers with the configuration's options, and stlpy's
``ScipyGradientSolver`` (SLSQP on ``-rho + sum_k x^T Q x + u^T R u`` with stlpy's example
weights). One JSON line per solver and scenario: satisfied, exact robustness (stlsynth's
semantics of the same specification), control cost ``sum_k sqrt(u^T R u)`` with the
scenario's ``R``, the largest control magnitude against the bound, and seconds.

stlpy's scipy solver takes no control bounds (it says so), so its controls may leave them;
``u_max_abs`` shows by how much. stlpy's Gurobi solvers need ``gurobipy`` with a licence.
Its Drake solvers import ``pydrake.solvers.branch_and_bound``, which the drake that
installs from the registries (1.51) no longer has: with it installed, ``stlpy.solvers``
does not import at all. Both are left out, which the output says.

Run: ``python benchmarks/bench_stlpy.py [--only NAME ...]`` (stlpy from the bench extra).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from stlsynth.builtin_configs import config_path
from stlsynth.config import load_config
from stlsynth.scenarios import build_scenario
from stlsynth.stl import robustness
from stlsynth.systems import trajectory
from stlsynth.trajopt.gradient import BatchedSolver
from stlsynth.trajopt.ipopt import IpoptSolver


def _box(xmin, xmax, ymin, ymax):
    return [xmin, ymin, xmax, ymax]


def stlpy_instances() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """stlpy's example instance of each benchmark: ``x0`` and the environment rows."""
    from stlpy.benchmarks import RandomMultitarget

    walls = [(2, 5, 4, 6), (5.5, 9, 3.8, 5.7), (4.6, 8, 0.5, 3.5), (2.2, 4.4, 6.4, 11)]
    multi = RandomMultitarget(1, 3, 2, 25, seed=0)
    targets = [t for group in multi.targets for t in group]
    return {
        "stlpy_reach_avoid": (np.array([1.0, 2.0, 0, 0]), np.array([_box(3, 5, 4, 6)])),
        "stlpy_either_or": (np.array([2.0, 2.0, 0, 0]), np.array([_box(3, 5, 4, 6)])),
        "stlpy_narrow_passage": (
            np.array([3.0, 3.6, 0, 0]),
            np.array([_box(*w) for w in walls]),
        ),
        "stlpy_random_multitarget": (
            np.array([5.0, 2.0, 0, 0]),
            np.array([_box(*multi.obstacles[0])] + [_box(*t) for t in targets]),
        ),
        "stlpy_nonlinear_reach_avoid": (np.array([1.0, 2.0, 0.0]), np.array([[3.5, 5.0, 1.5]])),
    }


def _stlpy_problem(name: str, scenario, params: np.ndarray):
    """stlpy's specification, system and example cost weights for the instance."""
    from stlpy import benchmarks

    def corners(r):
        return (r[0], r[2], r[1], r[3])

    T = scenario.horizon
    if name == "stlpy_reach_avoid":
        bench = benchmarks.ReachAvoid((7, 8, 8, 9), corners(params[0]), T)
    elif name == "stlpy_either_or":
        bench = benchmarks.EitherOr(
            (7, 8, 8, 9), (1, 2, 6, 7), (7, 8, 4.5, 5.5), corners(params[0]), T, 5
        )
    elif name == "stlpy_narrow_passage":
        bench = benchmarks.NarrowPassage(T)
    elif name == "stlpy_random_multitarget":
        bench = benchmarks.RandomMultitarget(1, 3, 2, T, seed=0)
    else:
        bench = benchmarks.NonlinearReachAvoid((7.5, 8.5), 0.75, (3.5, 5.0), 1.5, T)
    sys = bench.GetSystem()
    if name == "stlpy_nonlinear_reach_avoid":
        Q, R = np.zeros((3, 3)), 1e-3 * np.eye(2)
    else:
        Q, R = 1e-1 * np.diag([0, 0, 1, 1]), 1e-1 * np.eye(2)
    return bench.GetSpecification(), sys, Q, R


def _row(name, solver, scenario, x0, params, U, seconds, note=""):
    X = trajectory(scenario.system, torch.as_tensor(x0[None]), torch.as_tensor(U[None]))
    rho = float(robustness(scenario.spec(params), X)[0])
    cost = float(scenario.control_cost(torch.as_tensor(U[None]))[0])
    bound = float(np.max(np.abs(np.concatenate([scenario.system.u_min, scenario.system.u_max]))))
    return {
        "scenario": name,
        "solver": solver,
        "satisfied": rho > 0,
        "robustness": round(rho, 4),
        "control_cost": round(cost, 3),
        "u_max_abs": round(float(np.abs(U).max()), 3),
        "bound": bound,
        "seconds": round(seconds, 3),
        "note": note,
    }


def bench(name: str) -> list[dict]:
    """Every solver on stlpy's instance of ``name``."""
    config = load_config(config_path(name))
    scenario = build_scenario(config.scenario)
    x0, params = stlpy_instances()[name]
    rows = []
    result = IpoptSolver(scenario, config.solve.ipopt).solve(x0, params)
    rows.append(
        _row(name, "stlsynth ipopt multi-start", scenario, x0, params, result.U, result.solve_time)
    )
    batched = BatchedSolver(scenario, config.solve.batched)
    result = batched.solve_batch(x0[None], params[None], [np.random.default_rng(0)])[0]
    rows.append(_row(name, "stlsynth batched", scenario, x0, params, result.U, result.solve_time))
    from stlpy.solvers import ScipyGradientSolver

    spec, sys, Q, R = _stlpy_problem(name, scenario, params)
    solver = ScipyGradientSolver(spec, sys, x0, scenario.horizon + 1, verbose=False)
    solver.AddQuadraticCost(Q, R)
    start = time.perf_counter()
    _, u, rho_theirs, _ = solver.Solve()
    seconds = time.perf_counter() - start
    if u is None:
        U = np.zeros((scenario.horizon, scenario.system.n_u))
        note = "stlpy reports no solution"
    else:
        U = u.T[: scenario.horizon]
        note = f"no control bounds (stlpy's own robustness {float(np.ravel(rho_theirs)[0]):.4f})"
    rows.append(_row(name, "stlpy ScipyGradientSolver", scenario, x0, params, U, seconds, note))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None)
    args = parser.parse_args()
    for name in args.only or list(stlpy_instances()):
        for row in bench(name):
            print(json.dumps(row), flush=True)
    left_out = "stlpy's Gurobi solvers (gurobipy, a licence) and Drake solvers (stlpy 0.3 needs"
    left_out += " pydrake.solvers.branch_and_bound, which drake 1.51 does not have)"
    print(json.dumps({"left_out": left_out}))


if __name__ == "__main__":
    main()
