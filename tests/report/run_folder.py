"""A run folder for the report's tests: the summaries of a tiny run (tests/data/report_run,
beside the report the single-template version wrote from them) and placeholder trajectories,
every file recorded in the ledger as a stage would write it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stlsynth.config import config_from_dict
from stlsynth.data import OptimalSet
from stlsynth.rundir import write_json_artifact, write_npz_artifact
from stlsynth.scenarios import build_scenario

DATA = Path(__file__).resolve().parents[1] / "data" / "report_run"

# The configuration of the run in DATA.
RUN = {
    "solve": {"n": 48, "solver": "batched", "workers": 1, "batched": {"iterations": 80}},
    "cluster": {"n_landmarks": 10, "mds_dims": 4, "kmax": 4, "criterion": "mic"},
    "classify": {"epochs": 5},
    "train": {"n_train": 64, "epochs": 15, "workers": 1, "batch_size": 16, "hidden": 8},
    "refine": {"enabled": True, "rounds": 2, "epochs": 2, "classifier_epochs": 2},
    "evaluate": {"n_test": 40, "cases": 4, "simulate_pool": "rounds"},
}
SUMMARIES = ("clusters.json", "classify.json", "train.json", "refine.json", "evaluate.json")


def optimal_set(n: int, satisfied: np.ndarray, params: np.ndarray, horizon: int) -> OptimalSet:
    """An optimal set of ``n`` placeholder solutions, ``satisfied`` of them satisfied."""
    return OptimalSet(
        index=np.arange(n),
        x0=np.zeros((n, 4)),
        params=params,
        X=np.zeros((n, horizon + 1, 4)),
        U=np.zeros((n, horizon, 2)),
        robustness=np.where(satisfied, 1.0, -1.0),
        control_cost=np.zeros(n),
        objective=np.zeros(n),
        status=np.array(["Solve_Succeeded"] * n),
        failed=np.zeros(n, dtype=bool),
        iterations=np.zeros(n, dtype=np.int64),
        solve_time=np.zeros(n),
        method=np.array(["batched"] * n),
        start=np.array(["zero"] * n),
    )


def run_folder(path: Path) -> Path:
    """A run folder with the summaries of DATA and placeholder trajectories.

    The report reads only the number of optimal solutions and the fraction satisfied from
    ``optimal.npz`` (48, all satisfied in that run); the trajectories are for the figures.
    """
    config = config_from_dict(RUN)
    scenario = build_scenario(config.scenario)
    for name in SUMMARIES:
        write_json_artifact(path, name, json.loads((DATA / name).read_text()))
    n, T = config.solve.n, scenario.horizon
    solved = scenario.instances(config.solve.seed, "solve", range(n))
    optimal = optimal_set(n, np.ones(n, dtype=bool), solved.params, T)
    write_npz_artifact(path, "optimal.npz", optimal.to_arrays())
    test = scenario.instances(config.evaluate.seed, "test", range(config.evaluate.n_test))
    cases = json.loads((DATA / "evaluate.json").read_text())["cases"]
    cluster = np.full(len(test.x0), -1)
    cluster[: len(cases)] = [c["cluster"] - 1 for c in cases]
    X = np.zeros((len(test.x0), T + 1, 4))
    arrays = {"params": test.params, "single.X": X, "clustered.X": X, "clustered.cluster": cluster}
    write_npz_artifact(path, "evaluate.npz", arrays)
    return path
