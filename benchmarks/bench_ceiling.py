"""How many test failures are solvable at all: the optimal-control solver on them.

Reads a finished run folder (``stlsynth run``): the test instances of ``evaluate.npz`` that
no evaluated policy satisfies are solved with the run's own ``[solve]`` solver and options
(IPOPT multi-start at paper scale). An instance that the solver satisfies could have been
satisfied by a controller too; the others are most likely infeasible. The printed ceiling,
``(satisfied by some policy + satisfied only by the solver) / n_test``, bounds the accuracy a
policy can be shown to reach on this test set. Where the scenario can prove instances
infeasible (``unavoidable_collision``: every control sequence ends inside an obstacle), the
printed ``upper_bound`` is ``1 - proven infeasible / n_test``: no policy can do better.
Every number comes from this command.

Run: ``python benchmarks/bench_ceiling.py --run runs/paper-b64``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from stlsynth.config import load_config
from stlsynth.data import Instances
from stlsynth.scenarios import build_scenario
from stlsynth.trajopt.run import make_solver, solve_instances


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished run folder")
    parser.add_argument("--seed", type=int, default=12345, help="the solver's random starts")
    args = parser.parse_args()
    run = Path(args.run)
    config = load_config(run / "config.toml")
    scenario = build_scenario(config.scenario)
    rollouts = np.load(run / "evaluate.npz")
    policies = sorted(k[: -len(".robustness")] for k in rollouts.files if k.endswith(".robustness"))
    rho = np.stack([rollouts[f"{p}.robustness"] for p in policies], 1)
    unsolved = np.nonzero((rho <= 0).all(1))[0]
    inst = Instances(
        rollouts["x0"][unsolved], rollouts["params"][unsolved], rollouts["index"][unsolved]
    )
    t0 = time.perf_counter()
    optimal = solve_instances(scenario, make_solver(scenario, config.solve), inst, args.seed)
    solver_s = time.perf_counter() - t0
    n_test = len(rho)
    proven, by_step = None, None
    if hasattr(scenario, "unavoidable_collision"):
        steps = scenario.unavoidable_collision(rollouts["x0"], rollouts["params"])
        proven = int((steps > 0).sum())
        by_step = {int(k): int((steps == k).sum()) for k in np.unique(steps[steps > 0])}
        if (rho[steps > 0] > 0).any():
            raise SystemExit("a policy satisfies an instance proven infeasible: a bug")
    by_policy = int((rho > 0).any(1).sum())
    by_solver = int(optimal.satisfied.sum())
    if proven is not None and (optimal.satisfied & (steps[unsolved] > 0)).any():
        raise SystemExit("the solver satisfies an instance proven infeasible: a bug")
    print(
        json.dumps(
            {
                "bench": "accuracy_ceiling",
                "run": str(run),
                "n_test": n_test,
                "policies": policies,
                "satisfied_by_some_policy": by_policy,
                "satisfied_by_none": len(unsolved),
                "solver": config.solve.solver,
                "solver_satisfies_of_those": by_solver,
                "solver_s": round(solver_s, 1),
                "ceiling": round((by_policy + by_solver) / n_test, 4),
                "proven_infeasible": proven,
                "proven_at_step": by_step,
                "upper_bound": None if proven is None else round(1 - proven / n_test, 4),
                **{
                    f"accuracy.{p}": round(float((rho[:, i] > 0).mean()), 4)
                    for i, p in enumerate(policies)
                },
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
