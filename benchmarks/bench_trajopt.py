"""Optimal-control solvers on the same instances: quality and throughput.

For each solver (IPOPT single-start from zero control, the baseline; IPOPT multi-start;
batched Adam; hybrid batched + IPOPT polish) the same N instances of reach_via_transit are
solved through the real solve stage with a process pool over both cores, and one JSON line
reports the fraction satisfied (exact robustness > 0), the median exact robustness, control
cost and objective, and the wall time per instance, with ratios against IPOPT multi-start.

``--config NAME`` takes the scenario (and the solve options the solvers do not set) from a
built-in configuration or a file, e.g. ``paper_b64`` for the paper-scale comparison.

Run: ``python benchmarks/bench_trajopt.py [--n 200] [--workers 2] [--solvers ...]
[--config NAME]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from stlsynth import stages
from stlsynth.builtin_configs import resolve_config
from stlsynth.config import config_from_dict, read_config_dict

SOLVERS = {
    "ipopt_single_start": {
        "solver": "ipopt",
        "ipopt": {"heuristic_starts": False, "random_starts": 0, "zero_start": True},
    },
    "ipopt_multi_start": {"solver": "ipopt"},
    "batched": {"solver": "batched"},
    "hybrid": {"solver": "hybrid", "batched": {"iterations": 400}, "polish": 2},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=list(SOLVERS))
    parser.add_argument("--config", default=None, help="built-in name or TOML file")
    args = parser.parse_args()
    base_config = read_config_dict(resolve_config(args.config)) if args.config else {}
    rows = {}
    for name in args.solvers:
        solve = {k: v for k, v in base_config.get("solve", {}).items() if k in ("ipopt", "batched")}
        solve.update({"n": args.n, "seed": args.seed, "workers": args.workers})
        for key, value in SOLVERS[name].items():  # nested tables merge key by key
            solve[key] = {**solve.get(key, {}), **value} if isinstance(value, dict) else value
        if solve["solver"] != "ipopt":  # one shard per worker: the largest batches
            solve["shard_size"] = max(10, -(-args.n // max(args.workers, 1)))
        cfg = config_from_dict({"scenario": base_config.get("scenario", {}), "solve": solve})
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = stages.solve.run(cfg, tmp)
            wall = time.perf_counter() - t0
        row = {
            "bench": "trajopt",
            "solver": name,
            "n": args.n,
            "config": args.config,
            "workers": args.workers,
            "satisfied": round(float(res.satisfied.mean()), 4),
            "median_robustness": round(float(np.median(res.robustness)), 4),
            "median_control_cost": round(float(np.median(res.control_cost)), 3),
            "median_objective": round(float(np.median(res.objective)), 4),
            "failed": int(res.failed.sum()),
            "wall_s": round(wall, 2),
            "s_per_instance": round(wall / args.n, 4),
        }
        base = rows.get("ipopt_multi_start")
        if base is not None:
            row["throughput_vs_ipopt_multi_start"] = round(base["wall_s"] / wall, 2)
            row["satisfied_points_vs_ipopt_multi_start"] = round(
                100 * (row["satisfied"] - base["satisfied"]), 2
            )
            row["objective_rel_diff_vs_ipopt_multi_start"] = round(
                (row["median_objective"] - base["median_objective"])
                / abs(base["median_objective"]),
                4,
            )
        rows[name] = row
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
