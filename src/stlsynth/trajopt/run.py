"""Solving sets of instances: solver construction and the per-shard task of the solve stage."""

from __future__ import annotations

import time
from functools import lru_cache
from typing import Any

import numpy as np

from stlsynth.data import Instances, OptimalSet
from stlsynth.errors import ConfigError
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.seeding import instance_rng
from stlsynth.trajopt.common import Solver
from stlsynth.trajopt.gradient import BatchedSolver, HybridOptions, HybridSolver
from stlsynth.trajopt.ipopt import IpoptSolver
from stlsynth.trajopt.result import error_status, failed_result, to_optimal_set

__all__ = ["make_solver", "solve_instances", "solve_shard"]


def make_solver(scenario: Scenario, solve_config: Any) -> Solver:
    """The solver named by ``solve_config.solver`` with its options (an
    :class:`IpoptSolver`, :class:`BatchedSolver` or :class:`HybridSolver`)."""
    name = solve_config.solver
    if name == "ipopt":
        return IpoptSolver(scenario, solve_config.ipopt)
    if name == "batched":
        return BatchedSolver(scenario, solve_config.batched)
    if name == "hybrid":
        opts = HybridOptions(solve_config.batched, solve_config.ipopt, solve_config.polish)
        return HybridSolver(scenario, opts)
    raise ConfigError(f"solve.solver: unknown solver {name!r} (known: ipopt, batched, hybrid)")


def solve_instances(
    scenario: Scenario, solver: Solver, instances: Instances, seed: int
) -> OptimalSet:
    """Solve every instance; instance ``i``'s random starts come from its own seed.

    A solver exception on one instance is recorded on that instance (``failed``, with the
    message in ``status``) and the others go on.
    """
    rngs = [instance_rng(seed, "solve-starts", int(i)) for i in instances.index]
    if isinstance(solver, IpoptSolver):
        results = []
        for x0, p, rng in zip(instances.x0, instances.params, rngs):
            t0 = time.perf_counter()
            try:
                results.append(solver.solve(x0, p, rng))
            except Exception as exc:  # recorded on the instance; the run goes on
                results.append(
                    failed_result(
                        scenario, solver.method, error_status(exc), time.perf_counter() - t0
                    )
                )
    else:
        t0 = time.perf_counter()
        try:
            results = solver.solve_batch(instances.x0, instances.params, rngs)
        except Exception as exc:  # the batch failed as a whole: record it on each instance
            per = (time.perf_counter() - t0) / len(instances)
            results = [
                failed_result(scenario, solver.method, error_status(exc), per)
                for _ in range(len(instances))
            ]
    return to_optimal_set(results, instances.x0, instances.params, instances.index)


@lru_cache(maxsize=4)
def _cached(scenario_config: Any, solve_config: Any) -> tuple[Scenario, Any]:
    # One solver per process and configuration, so each process builds its CasADi NLP once
    # rather than once per shard.
    scenario = build_scenario(scenario_config)
    return scenario, make_solver(scenario, solve_config)


def solve_shard(scenario_config: Any, solve_config: Any, items: range) -> dict[str, np.ndarray]:
    """Task of the solve stage: instances ``items`` of the run, solved, as arrays."""
    scenario, solver = _cached(scenario_config, solve_config)
    instances = scenario.instances(solve_config.seed, "solve", items)
    return solve_instances(scenario, solver, instances, solve_config.seed).to_arrays()
