"""benchmarks/bench_scenarios.py over two training seeds at smoke size: each policy's
figures are the means of its seed folders' own evaluations, and the table shows the range."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "solve.n=12",
    "solve.workers=1",
    "solve.ipopt.max_starts=2",
    "solve.ipopt.max_iter=100",
    "cluster.n_landmarks=8",
    "cluster.mds_dims=4",
    "classify.epochs=5",
    "train.n_train=24",
    "train.epochs=2",
    "train.batch_size=8",
    "train.hidden=8",
    "refine.rounds=1",
    "refine.epochs=1",
    "refine.classifier_epochs=3",
    "evaluate.n_test=16",
    "evaluate.cases=2",
    "train.conditioned=true",  # the record's policies include the mode-conditioned ones
]


def _bench():
    path = ROOT / "benchmarks" / "bench_scenarios.py"
    spec = importlib.util.spec_from_file_location("bench_scenarios", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_two_seeds_are_the_means_of_the_seed_folders(tmp_path, capsys):
    bench = _bench()
    recorded = bench.RECORD.read_bytes()
    argv = ["--only", "stlpy_reach_avoid", "--out", str(tmp_path), "--seeds", "2"]
    argv += [item for assignment in TINY for item in ("--set", assignment)]
    (row,) = bench.main(argv)
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == row
    run = tmp_path / "stlpy_reach_avoid"
    folders = [run, run / "seeds" / "seed-2"]
    metrics = [json.loads((f / "evaluate.json").read_text())["metrics"] for f in folders]
    assert row["seeds"] == 2 and row["n_test"] == 16
    assert set(metrics[0]) <= set(row) and set(bench.POLICIES) <= set(metrics[0])
    for key in metrics[0]:
        seeds = [m[key]["accuracy"] for m in metrics]
        assert row[key]["accuracy_seeds"] == seeds
        assert row[key]["accuracy"] == pytest.approx(np.mean(seeds))
        robustness = [m[key]["mean_robustness"] for m in metrics]
        assert row[key]["mean_robustness"] == pytest.approx(np.mean(robustness))
    trained = [json.loads((f / "train.json").read_text())["controllers"] for f in folders]
    seconds = [t["single"]["train_time_s"] for t in trained]
    assert row["single"]["training_s"] == pytest.approx(np.mean(seconds))
    single = row["single"]["accuracy_seeds"]
    cell = f"{np.mean(single):.3f} [{min(single):.3f}, {max(single):.3f}]"
    assert f"| {cell} |" in bench.table({"rows": [row]})
    rho, training = row["single"]["mean_robustness"], row["single"]["training_s"]
    assert f"| {cell} / {rho:.3f} / " in bench.table({"rows": [row]}, detail=True)
    assert f" / {training:.0f} s |" in bench.table({"rows": [row]}, detail=True)
    # a run of one scenario only leaves the record alone
    assert bench.RECORD.read_bytes() == recorded


def test_a_kept_row_is_read_back_only_for_the_same_options(tmp_path, monkeypatch, capsys):
    bench = _bench()
    row = {"scenario": "stlpy_reach_avoid", "wall_s": 1.0}
    bench.keep_row(tmp_path, "stlpy_reach_avoid", ["--seeds 3"], row)
    assert bench.kept_row(tmp_path, "stlpy_reach_avoid", ["--seeds 3"]) == row
    assert bench.kept_row(tmp_path, "stlpy_reach_avoid", ["--seeds 2"]) is None
    assert bench.kept_row(tmp_path, "stlpy_either_or", ["--seeds 3"]) is None
    ran = []

    def run_one(name, out, seeds, assignments):
        ran.append((name, seeds))
        return {"scenario": name, "wall_s": 2.0}

    monkeypatch.setattr(bench, "run_one", run_one)
    monkeypatch.setattr(bench, "_commit", lambda: "abc1234")
    monkeypatch.setattr(bench, "RECORD", tmp_path / "table.json")
    argv = ["--only", "stlpy_reach_avoid", "stlpy_either_or", "--out", str(tmp_path)]
    rows = bench.main([*argv, "--seeds", "3"])
    assert rows == [row, {"scenario": "stlpy_either_or", "wall_s": 2.0, "commit": "abc1234"}]
    assert ran == [("stlpy_either_or", 3)]
    assert bench.main([*argv, "--seeds", "3"]) == rows and len(ran) == 1
    capsys.readouterr()


def test_a_kept_row_that_does_not_read_is_run_again(tmp_path):
    bench = _bench()
    for text in ["{not json", "[1, 2]", '{"flags": [], "row": {"scenario": "other"}}']:
        (tmp_path / "stlpy_reach_avoid.row.json").write_text(text)
        assert bench.kept_row(tmp_path, "stlpy_reach_avoid", []) is None


def test_rows_of_some_scenarios_join_a_record_of_the_same_options(tmp_path, monkeypatch, capsys):
    bench = _bench()
    monkeypatch.setattr(bench, "RECORD", tmp_path / "table.json")
    monkeypatch.setattr(bench, "run_one", lambda name, *_: {"scenario": name, "wall_s": 2.0})
    monkeypatch.setattr(bench, "_commit", lambda: "1111111")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    names = bench.scenario_names()
    assert names[0].startswith("stlpy_") and names[-1].startswith("hard_")
    bench.main(["--out", str(tmp_path / "every"), "--seeds", "3"])
    record = json.loads(bench.RECORD.read_text())
    assert [r["scenario"] for r in record["rows"]] == names and record["commit"] == "1111111"
    # other options leave the record alone
    monkeypatch.setattr(bench, "_commit", lambda: "2222222")
    bench.main(["--only", names[-1], "--out", str(tmp_path / "other"), "--seeds", "2"])
    assert json.loads(bench.RECORD.read_text()) == record
    # the same options: the new row in place of the old one, with its own commit
    bench.main(["--only", names[-1], "--out", str(tmp_path / "again"), "--seeds", "3"])
    joined = json.loads(bench.RECORD.read_text())
    assert [r["scenario"] for r in joined["rows"]] == names
    assert [r["commit"] for r in joined["rows"]] == ["1111111"] * (len(names) - 1) + ["2222222"]
    assert joined["commit"] == "1111111, 2222222"
    assert joined["rows"][:-1] == record["rows"][:-1]
    # a configuration outside the benchmark's does not join, nor does another machine's record
    bench.main(["--only", "quick", "--out", str(tmp_path / "quick"), "--seeds", "3"])
    assert json.loads(bench.RECORD.read_text()) == joined
    monkeypatch.setattr(bench, "machine", lambda: "elsewhere, 64 cores")
    assert not bench.join_record(joined["command"], joined["rows"][:1])
    assert json.loads(bench.RECORD.read_text()) == joined
    capsys.readouterr()


def test_a_recorded_row_without_its_commit_joins_with_the_records(tmp_path, monkeypatch):
    bench = _bench()
    monkeypatch.setattr(bench, "RECORD", tmp_path / "table.json")
    monkeypatch.setattr(bench, "_commit", lambda: "2222222")
    first, last = bench.scenario_names()[0], bench.scenario_names()[-1]
    old = {"command": "c", "commit": "1111111", "machine": bench.machine()}
    bench.RECORD.write_text(json.dumps({**old, "rows": [{"scenario": first, "wall_s": 1.0}]}))
    assert bench.join_record("c", [{"scenario": last, "wall_s": 2.0, "commit": "2222222"}])
    record = json.loads(bench.RECORD.read_text())
    assert [r["commit"] for r in record["rows"]] == ["1111111", "2222222"]
    assert record["commit"] == "1111111, 2222222"
    for text in ["{not json", "[1]", '{"command": "c"}', json.dumps({**old, "rows": [1]})]:
        bench.RECORD.write_text(text)
        assert not bench.join_record("c", [{"scenario": last}])
        assert bench.RECORD.read_text() == text
