"""The controllers teach the solver: a run's unsatisfied instances solved again from its
trained policies' rollouts, and (``--retrain``) one more round of the loop on the result.

Loads the run folder's configuration, its verified optimal set and the controllers of the
chosen policies (each controller once: a refined controller the refine stage copied from
the train stage counts once), and runs :func:`stlsynth.resolve.resolve_unsatisfied` with
the run's own IPOPT options. It prints one JSON line: the optimal set's satisfied fraction
before and after, the rows solved again, improved and now satisfied, and the seconds; with
``--control`` also how many of those rows IPOPT satisfies from its own starts alone (so
that what the policies' starts add is told apart from what IPOPT adds to the run's
solver).

With ``--retrain OUT`` the resolved set becomes ``OUT/optimal.npz`` (recorded for the
run's solve key, beside its ``config.toml``; no shards, no later artifacts) and every stage
after solve runs in ``OUT``: a second line gives each policy's test accuracy there beside
the original run's ``evaluate.json`` (the same test instances).

Run: ``python benchmarks/bench_resolve.py --run runs/quick [--policies single,clustered,
refined] [--limit N] [--control] [--retrain runs/quick-resolved]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from stlsynth.config import ExperimentConfig, dump_config, load_config
from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError
from stlsynth.io import atomic_write_text
from stlsynth.models import Controller
from stlsynth.options import IpoptOptions
from stlsynth.resolve import Resolved, ResolveOptions, resolve_unsatisfied
from stlsynth.rundir import RunDir
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.stages import PIPELINE, load_policy
from stlsynth.stages.common import read_optimal
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import policy_keys
from stlsynth.trajopt import IpoptSolver


def policy_controllers(
    rundir: RunDir, config: ExperimentConfig, names: list[str]
) -> tuple[dict[str, Controller], list[str]]:
    """The controllers of the policies ``names`` by ``<policy>`` or ``<policy>-<c>``, each
    distinct one once, and the policies that could not be loaded."""
    found: dict[str, Controller] = {}
    skipped = []
    for name in names:
        try:
            policy = load_policy(rundir.path, name, keys=policy_keys(config))
        except StlsynthError as exc:
            skipped.append(f"{name}: {exc}")
            continue
        if hasattr(policy, "controllers"):
            own = {f"{name}-{c}": m for c, m in enumerate(policy.controllers, 1)}
        else:
            own = {name: policy.controller}
        for key, controller in own.items():
            if not any(_same(controller, other) for other in found.values()):
                found[key] = controller
    return found, skipped


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    """Whether two modules hold the same tensors (the same trained controller)."""
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(
        sa[k].shape == sb[k].shape and torch.equal(sa[k], sb[k]) for k in sa
    )


def retrain(config: ExperimentConfig, resolved: Resolved, out: Path) -> None:
    """Write the resolved set to the new run folder ``out`` and run every later stage."""
    rundir = RunDir(out)
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"--retrain: {out} exists and is not empty: give a new folder")
    with rundir.lock(create=True):
        atomic_write_text(rundir.config, dump_config(config))
        rundir.write_npz(rundir.optimal, resolved.optimal.to_arrays(), stage_key(config, "solve"))
    for stage in PIPELINE[1:]:  # not solve: it would gather optimal.npz from shards again
        stage.run(config, rundir.path)


def own_starts_satisfy(
    scenario: Scenario, optimal: OptimalSet, rows: np.ndarray, ipopt: IpoptOptions
) -> int:
    """How many of ``rows`` IPOPT satisfies from its own starts (no policy): the control."""
    solver = IpoptSolver(scenario, ipopt)
    results = [solver.solve(optimal.x0[r], optimal.params[r]) for r in rows]
    return sum(not res.failed and res.robustness > 0 for res in results)


def accuracies(rundir: RunDir) -> dict[str, float]:
    """Each policy's test accuracy in the run folder's verified ``evaluate.json``."""
    metrics = rundir.read_json(rundir.summary("evaluate"))["metrics"]
    return {name: m["accuracy"] for name, m in metrics.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="the run folder")
    parser.add_argument("--policies", default="single,clustered,refined")
    parser.add_argument("--limit", type=int, default=None, help="at most N rows")
    parser.add_argument("--retrain", type=Path, default=None, metavar="OUT")
    parser.add_argument(
        "--control", action="store_true", help="also solve the rows from IPOPT's own starts"
    )
    args = parser.parse_args()
    rundir = RunDir(args.run)
    config = load_config(rundir.config)
    optimal = read_optimal(config, rundir)
    controllers, skipped = policy_controllers(rundir, config, args.policies.split(","))
    options = ResolveOptions(ipopt=config.solve.ipopt, limit=args.limit)
    scenario = build_scenario(config.scenario)
    resolved = resolve_unsatisfied(scenario, optimal, controllers, options)
    line = {"bench": "resolve", "run": str(args.run), "controllers": list(controllers)}
    line |= {k: round(v, 4) if isinstance(v, float) else v for k, v in resolved.summary().items()}
    methods = resolved.optimal.method[resolved.replaced].tolist()
    line |= {"replaced_by": {m: methods.count(m) for m in sorted(set(methods))}}
    line["now_satisfied"] = int(resolved.optimal.satisfied[resolved.rows].sum())
    if args.control:
        rows = resolved.rows
        line["own_starts_satisfy"] = own_starts_satisfy(scenario, optimal, rows, options.ipopt)
    print(json.dumps(line | {"skipped": skipped}), flush=True)
    if args.retrain is None:
        return
    t0 = time.perf_counter()
    retrain(config, resolved, args.retrain)
    before, after = accuracies(rundir), accuracies(RunDir(args.retrain))
    rows = {p: {"before": before.get(p, math.nan), "after": a} for p, a in after.items()}
    line = {"bench": "resolve_retrain", "out": str(args.retrain), "accuracy": rows}
    print(json.dumps(line | {"seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
