"""The whole experiment in one command on a tiny configuration."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import torch

from stlsynth.config import config_from_dict, dump_config
from stlsynth.scenarios import ReachViaTransit
from stlsynth.stl import robustness

TINY = {
    "solve": {"n": 16, "solver": "batched", "workers": 1, "batched": {"iterations": 40}},
    "cluster": {"n_landmarks": 10, "mds_dims": 4, "kmax": 3},
    "classify": {"epochs": 5},
    "train": {"n_train": 32, "epochs": 2, "batch_size": 16, "hidden": 8},
    "refine": {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 2},
    "evaluate": {"n_test": 20, "cases": 4},
}


def test_stlsynth_run_end_to_end(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(dump_config(config_from_dict(TINY)))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "stlsynth", "run", "--config", str(cfg_path), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "clustering-based RNN" in proc.stdout and "report:" in proc.stdout
    for name in (
        "config.toml",
        "optimal.npz",
        "clusters.npz",
        "clusters.json",
        "classify.json",
        "train.json",
        "evaluate.json",
        "evaluate.npz",
        "report.md",
        "models/classifier.safetensors",
        "models/single.safetensors",
        "refine.json",
        "models/refined/classifier.safetensors",
    ):
        assert (out / name).is_file(), name
    summary = json.loads((out / "evaluate.json").read_text())
    sc = ReachViaTransit()
    with np.load(out / "evaluate.npz") as data:
        params = torch.as_tensor(data["params"])
        for name, m in summary["metrics"].items():
            X = torch.as_tensor(data[f"{name}.X"])
            rho = robustness(sc.spec(params), X).numpy()
            np.testing.assert_allclose(rho, data[f"{name}.robustness"], atol=1e-9)
            assert m["accuracy"] == np.mean(rho > 0)
            # (NaN when no test instance is satisfied by every policy, as in a tiny run.)
            total = -m["mean_robustness"] + sc.gamma * m["mean_control_cost"]
            np.testing.assert_equal(m["mean_total"], total)
        # The proven-infeasible instances are the scenario's own proof, and none is satisfied.
        infeasible = sc.proven_infeasible(data["x0"], data["params"])
        np.testing.assert_array_equal(data["proven_infeasible"], infeasible)
        proof = summary["proven_infeasible"]
        assert proof["n_proven"] == infeasible.sum()
        for name in summary["metrics"]:
            sat = data[f"{name}.robustness"] > 0
            assert not sat[infeasible].any()
            assert proof["accuracy_among_rest"][name] == sat[~infeasible].mean()
    report = (out / "report.md").read_text()
    assert "proven infeasible" in report
    figures = re.findall(r"\(([\w.]+\.png)\)", report)
    assert len(set(figures)) >= 4
    assert "clustered_refined" in summary["metrics"] and "## Refinement" in report
    for fig in figures:
        assert (out / fig).is_file(), fig
    # Everything is done: a second run skips every stage and reports the same numbers.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and json.loads((out / "evaluate.json").read_text()) == summary
