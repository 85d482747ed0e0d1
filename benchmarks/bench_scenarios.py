"""Every built-in scenario of the stlpy family through the whole pipeline, at a quick scale.

For each ``configs/stlpy_*.toml``: ``stlsynth run`` from an empty run folder, then one JSON
line with the wall seconds, the fraction of optimal trajectories that satisfy the
specification, the number of clusters, and accuracy / mean robustness / mean control cost
of the single RNN, the paper's clustering-based policy and the refined policies (plain and
simulate-select), on the run's 1 000 test instances. The lines are also written to
``docs/results/scenarios/table.json`` (with the command, commit and machine), from which the
README's scenario table is printed by ``--table``.

Run: ``python benchmarks/bench_scenarios.py [--out runs/scenarios] [--only NAME ...]``;
``python benchmarks/bench_scenarios.py --table`` prints the markdown table of the record.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "docs" / "results" / "scenarios" / "table.json"
POLICIES = {
    "single": "single RNN",
    "clustered": "paper's clustering",
    "clustered_refined": "refined",
    "clustered_refined_simulate": "refined, simulate-select",
}


def scenario_names() -> list[str]:
    """The built-in stlpy-family configurations, by name."""
    return sorted(p.stem for p in (ROOT / "configs").glob("stlpy_*.toml"))


def run_one(name: str, out: Path) -> dict:
    """``stlsynth run`` of one built-in configuration from an empty folder; its row."""
    import stlsynth
    from stlsynth.builtin_configs import config_path
    from stlsynth.config import load_config
    from stlsynth.data import OptimalSet
    from stlsynth.rundir import RunDir

    folder = out / name
    shutil.rmtree(folder, ignore_errors=True)
    start = time.perf_counter()
    results = stlsynth.run(load_config(config_path(name)), folder)
    seconds = time.perf_counter() - start
    optimal = OptimalSet.load(RunDir(folder).optimal)
    evaluate = results["evaluate"]
    proven = evaluate.proven_infeasible
    row = {
        "scenario": name,
        "wall_s": round(seconds, 1),
        "optimal_satisfied": float(optimal.satisfied.mean()),
        "clusters": int(results["cluster"].n_clusters),
        "n_test": int(evaluate.n_test),
        "proven_infeasible": proven.n_proven if proven else 0,
    }
    for key in POLICIES:
        m = evaluate.metrics[key]
        row[key] = {
            "accuracy": m.accuracy,
            "ci": [m.accuracy_ci_low, m.accuracy_ci_high],
            "mean_robustness": m.mean_robustness,
            "mean_control_cost": m.mean_control_cost,
        }
    return row


def table(record: dict) -> str:
    """The README's markdown table of a record."""
    head = "| scenario | optimal satisfied | clusters | " + " | ".join(POLICIES.values())
    lines = [head + " | run time |", "|---" * (4 + len(POLICIES)) + "|"]
    for row in record["rows"]:
        cells = [f"`{row['scenario']}`", f"{row['optimal_satisfied']:.3f}", str(row["clusters"])]
        for key in POLICIES:
            m = row[key]
            rho, cost = m["mean_robustness"], m["mean_control_cost"]
            cells.append(f"{m['accuracy']:.3f} / {rho:.3f} / {cost:.2f}")
        cells.append(f"{row['wall_s'] / 60:.1f} min")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        )
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "scenarios")
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--table", action="store_true", help="print the recorded table")
    args = parser.parse_args()
    if args.table:
        print(table(json.loads(RECORD.read_text())))
        return
    names = args.only or scenario_names()
    rows = []
    for name in names:
        row = run_one(name, args.out)
        print(json.dumps(row), flush=True)
        rows.append(row)
    threads = os.environ.get("OMP_NUM_THREADS")
    prefix = f"OMP_NUM_THREADS={threads} " if threads else ""
    record = {
        "command": prefix + "python benchmarks/bench_scenarios.py",
        "commit": _commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "rows": rows,
    }
    if args.only is None:
        RECORD.parent.mkdir(parents=True, exist_ok=True)
        RECORD.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
