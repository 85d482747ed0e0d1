"""benchmarks/bench_peers.py at smoke size: its JSON lines, their satisfaction, and the
stlsynth rows of a finished run folder equal to the run's own evaluation."""

from __future__ import annotations

import importlib.util
import json
import tomllib
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

import stlsynth
from stlsynth.builtin_configs import config_path
from stlsynth.config import config_from_dict

ROOT = Path(__file__).resolve().parents[1]
FIELDS = {
    "scenario",
    "method",
    "n_test",
    "satisfied",
    "satisfaction",
    "ci",
    "mean_robustness",
    "mean_control_cost",
    "median_step_ms",
    "worst_step_ms",
    "first_step_ms",
    "worst_first_step_ms",
    "setup_s",
    "n_timed",
}


def _bench():
    spec = importlib.util.spec_from_file_location(
        "bench_peers", ROOT / "benchmarks" / "bench_peers.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _check(rows, out: Path, n: int) -> None:
    assert [json.loads(line) for line in out.read_text().splitlines()] == rows
    for row in rows:
        assert FIELDS <= set(row), row["method"]
        assert row["n_test"] == n
        assert 0.0 <= row["satisfaction"] <= 1.0
        assert row["satisfaction"] == row["satisfied"] / n
        lo, hi = row["ci"]
        assert lo <= row["satisfaction"] <= hi
        assert row["first_step_ms"] > 0


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_rl_and_ipopt_rows_at_smoke_size(tmp_path, capsys):
    out = tmp_path / "peers.jsonl"
    argv = ["--configs", "stlpy_reach_avoid", "--n-test", "8", "--out", str(out)]
    argv += ["--rl-factors", "1", "--rl-max-steps", "300", "--rl-learning-rate", "1e-3"]
    argv += ["--rl-net", "16", "16", "--receding-seconds", "0.005", "--ipopt-starts", "2"]
    rows = _bench().main(argv)
    methods = [r["method"] for r in rows]
    assert methods == ["ppo_x1", "sac_x1", "ipopt_open_loop", "ipopt_receding"]
    _check(rows, out, 8)
    assert all(r["timesteps"] <= 300 + 4 for r in rows[:2])  # PPO steps 4 copies at once
    for row in rows[:2]:  # no run folder: the default budget; the options are recorded
        assert row["budget_s"] == _bench().DEFAULT_RL_SECONDS
        assert row["learning_rate"] == 1e-3 and row["net_arch"] == [16, 16]
    by = {r["method"]: r for r in rows}
    assert by["ipopt_open_loop"]["median_step_ms"] is None
    assert by["ipopt_receding"]["median_step_ms"] > 0
    table = capsys.readouterr().out
    assert table.count("| stlpy_reach_avoid |") == 4


def _tiny_run(path: Path) -> Path:
    """A finished run of stlpy_reach_avoid at the stage tests' sizes."""
    data = tomllib.loads(config_path("stlpy_reach_avoid").read_text())
    data["solve"] |= {"n": 12, "workers": 1, "ipopt": {"max_starts": 2, "max_iter": 100}}
    data["cluster"] |= {"n_landmarks": 8, "mds_dims": 4}
    data["classify"] = {"epochs": 5}
    data["train"] |= {"n_train": 24, "epochs": 2, "batch_size": 8, "hidden": 8}
    data["refine"] = {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 3}
    data["evaluate"] = {"n_test": 16, "cases": 2, "simulate_pool": "rounds"}
    stlsynth.run(config_from_dict(data), path)
    return path


@pytest.mark.slow
def test_the_stlsynth_rows_of_a_run_are_its_own_evaluation(tmp_path):
    run = _tiny_run(tmp_path / "run")
    metrics = json.loads((run / "evaluate.json").read_text())["metrics"]
    out = tmp_path / "peers.jsonl"
    argv = ["--configs", "stlpy_reach_avoid", "--run", f"stlpy_reach_avoid={run}"]
    argv += ["--rl", "ppo", "--rl-factors", "1", "2", "--rl-max-steps", "40"]
    rows = _bench().main([*argv, "--no-ipopt", "--n-timed", "4", "--out", str(out)])
    _check(rows, out, 16)
    best = max(metrics, key=lambda k: (metrics[k]["accuracy"], metrics[k]["mean_robustness"]))
    rows, agents = rows[:-2], rows[-2:]
    assert [r["policy"] for r in rows] == list(dict.fromkeys(["single", best]))
    # the RL budget defaults to the best policy's set-up seconds, times each factor
    assert [r["budget_s"] for r in agents] == [rows[-1]["setup_s"], 2 * rows[-1]["setup_s"]]
    for row in rows:
        assert row["satisfaction"] == metrics[row["policy"]]["accuracy"]
        assert row["mean_robustness"] == pytest.approx(metrics[row["policy"]]["mean_robustness"])
        assert row["n_timed"] == 4 and row["setup_s"] > 0 and row["solve_s"] > 0
