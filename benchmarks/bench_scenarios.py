"""Every built-in stlpy-family scenario and harder variant through the pipeline, quick scale.

For each ``configs/stlpy_*.toml`` and ``configs/hard_*.toml`` (or each name of ``--only``, any
built-in configuration): ``stlsynth run`` from an empty run folder, then one JSON line with
the wall seconds, the fraction of optimal trajectories that satisfy the specification, the
number of clusters, and accuracy / mean robustness / mean control cost / training seconds
(:func:`stlsynth.stages.training_seconds`) of the single RNN, the paper's
clustering-based policy and the refined policies (plain and simulate-select), on the run's
1 000 test instances. With ``--seeds N`` the stages after clustering run again for N
training seeds (:func:`stlsynth.stages.run_seeds`); each policy's figures are then the
means over the seeds, with ``accuracy_seeds`` and ``mean_robustness_seeds`` per seed, and
every policy the run evaluated (the ablation's and the conditioned controller's too) is
recorded. ``--set section.key=value`` changes every configuration (repeatable). Each row is
also kept as ``<out>/<name>.row.json`` with the options that made it, and a later run with
the same options reads it back instead of running that scenario again, so an interrupted
benchmark resumes (and scenarios run with ``--only`` in separate processes join one record).
The lines of a run of every scenario are also written to ``docs/results/scenarios/table.json``
(with the command, its ``--seeds`` and ``--set`` options, commit and machine); the rows of a run
with ``--only`` and the record's options take the place of theirs in it. From the record the
README's scenario table is printed by ``--table`` (and the results page's, with every figure, by
``--table --detail``).

Run: ``python benchmarks/bench_scenarios.py [--out runs/scenarios] [--only NAME ...]
[--seeds 3] [--set train.imitation.weight=1.0 ...]``; ``python
benchmarks/bench_scenarios.py --table [--detail]`` prints the markdown table of the record.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "docs" / "results" / "scenarios" / "table.json"
POLICIES = {
    "single": "single RNN",
    "clustered": "paper's clustering",
    "clustered_refined": "refined",
    "clustered_refined_simulate": "refined, simulate-select",
    "conditioned": "mode-conditioned",
    "conditioned_simulate": "mode-conditioned, simulate-select",
}
"""The policies of the table, each with its column's heading (those the run evaluated)."""


FAMILIES = ("stlpy", "hard")
"""The benchmark's configurations: each ``configs/<family>_*.toml``, family by family."""


def scenario_names() -> list[str]:
    """The built-in stlpy-family configurations and their harder variants, by name."""
    configs = ROOT / "configs"
    return [p.stem for family in FAMILIES for p in sorted(configs.glob(f"{family}_*.toml"))]


def configuration(name: str, assignments: list[str]) -> Any:
    """Built-in configuration ``name`` with the ``section.key=value`` ``assignments``."""
    from stlsynth.builtin_configs import config_path
    from stlsynth.config import config_from_dict, read_config_dict, with_overrides

    return config_from_dict(with_overrides(read_config_dict(config_path(name)), assignments))


def run_one(name: str, out: Path, seeds: int = 1, assignments: list[str] | None = None) -> dict:
    """``stlsynth run`` of one built-in configuration from an empty folder, over ``seeds``
    training seeds; its row."""
    from stlsynth.data import OptimalSet
    from stlsynth.results import ClusterResult, EvaluateResult
    from stlsynth.rundir import RunDir
    from stlsynth.stages import run_seeds, training_seconds

    folder = RunDir(out / name)
    shutil.rmtree(folder.path, ignore_errors=True)
    start = time.perf_counter()
    gathered = run_seeds(configuration(name, assignments or []), folder.path, seeds)
    seconds = time.perf_counter() - start
    folders = [RunDir(folder.path / relative) for relative in gathered.folders]
    evaluations = [EvaluateResult.from_json(f.read_json(f.summary("evaluate"))) for f in folders]
    clusters = ClusterResult.from_json(folder.read_json(folder.summary("cluster")))
    proven = evaluations[0].proven_infeasible
    row = {
        "scenario": name,
        "wall_s": round(seconds, 1),
        "optimal_satisfied": float(OptimalSet.load(folder.optimal).satisfied.mean()),
        "clusters": int(clusters.n_clusters),
        "n_test": int(evaluations[0].n_test),
        "proven_infeasible": proven.n_proven if proven else 0,
    }
    if seeds > 1:
        row["seeds"] = seeds
    keys = (
        evaluations[0].metrics
        if seeds > 1
        else [k for k in POLICIES if k in evaluations[0].metrics]
    )
    for key in keys:
        row[key] = _figures([e.metrics[key] for e in evaluations])
        row[key]["training_s"] = float(np.mean([training_seconds(f, key) for f in folders]))
    return row


def _figures(metrics: list[Any]) -> dict:
    """One policy's figures: those of its one run, or their means over several seeds."""
    if len(metrics) == 1:
        m = metrics[0]
        return {
            "accuracy": m.accuracy,
            "ci": [m.accuracy_ci_low, m.accuracy_ci_high],
            "mean_robustness": m.mean_robustness,
            "mean_control_cost": m.mean_control_cost,
        }
    accuracy = [m.accuracy for m in metrics]
    robustness = [m.mean_robustness for m in metrics]
    costs = [m.mean_control_cost for m in metrics]
    return {
        "accuracy": float(np.mean(accuracy)),
        "accuracy_seeds": accuracy,
        "mean_robustness": float(np.mean(robustness)),
        "mean_robustness_seeds": robustness,
        "mean_control_cost": float(np.nanmean(costs)) if np.isfinite(costs).any() else None,
    }


def table(record: dict, detail: bool = False) -> str:
    """The markdown table of a record: each policy's accuracy (the mean and, over several
    seeds, the range); with ``detail`` also its mean robustness, mean control cost and
    training seconds. A column for each policy of :data:`POLICIES` that every row holds."""
    keys = [k for k in POLICIES if all(k in row for row in record["rows"])]
    head = "| scenario | optimal satisfied | clusters | " + " | ".join(POLICIES[k] for k in keys)
    lines = [head + " | run time |", "|---" * (4 + len(keys)) + "|"]
    for row in record["rows"]:
        cells = [f"`{row['scenario']}`", f"{row['optimal_satisfied']:.3f}", str(row["clusters"])]
        cells += [_cell(row[key], detail) for key in keys]
        cells.append(f"{row['wall_s'] / 60:.1f} min")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(figures: dict, detail: bool) -> str:
    """One policy's cell of :func:`table`."""
    accuracy = f"{figures['accuracy']:.3f}"
    if "accuracy_seeds" in figures:
        seeds = figures["accuracy_seeds"]
        accuracy += f" [{min(seeds):.3f}, {max(seeds):.3f}]"
    if not detail:
        return accuracy
    cost = figures["mean_control_cost"]
    cost = "-" if cost is None or not np.isfinite(cost) else f"{cost:.2f}"
    rho, seconds = figures["mean_robustness"], figures["training_s"]
    return f"{accuracy} / {rho:.3f} / {cost} / {seconds:.0f} s"


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        )
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the benchmark; its rows."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "scenarios")
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--seeds", type=int, default=1, help="training seeds (default: 1)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--table", action="store_true", help="print the recorded table")
    parser.add_argument("--detail", action="store_true", help="the table with every figure")
    args = parser.parse_args(argv)
    if args.table:
        print(table(json.loads(RECORD.read_text()), detail=args.detail))
        return []
    rows = []
    for name in args.only or scenario_names():
        row = kept_row(args.out, name, _flags(args))
        if row is None:
            row = {**run_one(name, args.out, args.seeds, args.set), "commit": _commit()}
            keep_row(args.out, name, _flags(args), row)
        print(json.dumps(row), flush=True)
        rows.append(row)
    threads = os.environ.get("OMP_NUM_THREADS")
    prefix = f"OMP_NUM_THREADS={threads} " if threads else ""
    options = "".join(f" {flag}" for flag in _flags(args))
    command = prefix + "python benchmarks/bench_scenarios.py" + options
    if args.only is None:
        write_record(command, rows)
    elif not join_record(command, rows):
        print(f"{RECORD} holds other options or another machine: left as it was", file=sys.stderr)
    return rows


def machine() -> str:
    """This machine, as the record names it."""
    return f"{platform.machine()}, {os.cpu_count()} cores"


def write_record(command: str, rows: list[dict]) -> None:
    """Write :data:`RECORD`: ``rows``, made by ``command`` on this machine; a row without the
    commit that made it is given this checkout's."""
    from stlsynth.io import atomic_write_text

    head = _commit()
    rows = [{**row, "commit": row.get("commit") or head} for row in rows]
    record = {
        "command": command,
        "commit": ", ".join(dict.fromkeys(row["commit"] for row in rows)),
        "machine": machine(),
        "rows": rows,
    }
    RECORD.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RECORD, json.dumps(record, indent=1) + "\n")


def join_record(command: str, rows: list[dict]) -> bool:
    """Put ``rows`` of some scenarios into :data:`RECORD` in place of theirs, when the record
    was made by the same ``command`` (the same options) on this machine and every row is one
    of :func:`scenario_names`; whether it did. Each row keeps the commit that made it (a
    recorded row without one, the record's)."""
    record = _read_record()
    names = scenario_names()
    if record is None or (record["command"], record["machine"]) != (command, machine()):
        return False
    if any(row["scenario"] not in names for row in rows):
        return False
    joined = {
        r["scenario"]: {**r, "commit": r.get("commit") or record["commit"]} for r in record["rows"]
    }
    joined.update({row["scenario"]: row for row in rows})
    write_record(command, [joined[name] for name in names if name in joined])
    return True


def _read_record() -> dict | None:
    """:data:`RECORD`, or None where it does not read as one."""
    try:
        record = json.loads(RECORD.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    fields = isinstance(record, dict) and all(
        isinstance(record.get(key), str) for key in ("command", "commit", "machine")
    )
    rows = record.get("rows") if fields else None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "scenario" in r for r in rows):
        return None
    return record


def kept_row(out: Path, name: str, flags: list[str]) -> dict | None:
    """The row of scenario ``name`` kept under ``out`` by a run with the same ``flags``, or
    None (none kept, other options, or a file that does not read as one)."""
    try:
        kept = json.loads((out / f"{name}.row.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(kept, dict) or kept.get("flags") != flags:
        return None
    row = kept.get("row")
    return row if isinstance(row, dict) and row.get("scenario") == name else None


def keep_row(out: Path, name: str, flags: list[str], row: dict) -> None:
    """Keep ``row`` of scenario ``name`` under ``out``, with the ``flags`` that made it."""
    from stlsynth.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{name}.row.json", json.dumps({"flags": flags, "row": row}) + "\n")


def _flags(args: argparse.Namespace) -> list[str]:
    """The options of ``args`` that change the record, as on the command line."""
    seeds = [f"--seeds {args.seeds}"] if args.seeds > 1 else []
    return seeds + [f"--set {assignment}" for assignment in args.set]


if __name__ == "__main__":
    main()
