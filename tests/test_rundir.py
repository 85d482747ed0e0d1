"""RunDir: every path of a run folder, under it, distinct, stable and in the layout older
folders have; the stage each artifact belongs to; reads and writes through the ledger.
(That each stage writes its outputs where RunDir says is tested with the stages, in
tests/stages.)"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from stlsynth.results import (
    ClassifyResult,
    ClusterResult,
    EvaluateResult,
    RefineResult,
    TrainResult,
)
from stlsynth.rundir import ARRAYS, RunDir, read_json_artifact, stage_of, summaries

N_CLUSTERS, ROUNDS = 3, 2


def _layout(rundir: RunDir) -> dict[str, Path]:
    """Every path RunDir names for a folder of 3 clusters and 2 refine rounds."""
    paths = {
        "config": rundir.config,
        "ledger": rundir.ledger,
        "lock_file": rundir.lock_file,
        "shards": rundir.shards,
        "optimal": rundir.optimal,
        "clusters": rundir.clusters,
        "rollouts": rundir.rollouts,
        "report": rundir.report,
        "single": rundir.controller("single"),
        "classifier": rundir.classifier(),
        "refined classifier": rundir.classifier("refined"),
        "refined partial": rundir.classifier("refined", partial=True),
        "log single": rundir.log("single"),
        "figure clusters": rundir.figure("clusters"),
    }
    paths |= {f"summary {s}": rundir.summary(s) for s in summaries()}
    for c in range(1, N_CLUSTERS + 1):
        paths[f"clustered {c}"] = rundir.controller("clustered", c)
        paths[f"refined {c}"] = rundir.controller("refined", c)
        for r in range(1, ROUNDS + 1):
            paths[f"refined {c} round {r}"] = rundir.controller("refined", c, round=r)
    return paths


def test_every_path_is_under_the_folder_distinct_and_stable(tmp_path):
    layout = _layout(RunDir(tmp_path))
    assert all(p.is_relative_to(tmp_path) and p != tmp_path for p in layout.values())
    assert len(set(layout.values())) == len(layout)
    for same in (RunDir(str(tmp_path)), RunDir(RunDir(tmp_path)), RunDir(tmp_path / "." / "")):
        assert same == RunDir(tmp_path) and _layout(same) == layout
    assert _layout(RunDir(tmp_path / "other")) != layout


def test_the_layout_is_the_one_older_run_folders_have(tmp_path):
    names = {k: p.relative_to(tmp_path).as_posix() for k, p in _layout(RunDir(tmp_path)).items()}
    assert names["config"] == "config.toml" and names["ledger"] == "artifacts.json"
    assert names["lock_file"] == ".lock" and names["shards"] == "solve"
    assert names["optimal"] == "optimal.npz" and names["clusters"] == "clusters.npz"
    assert names["rollouts"] == "evaluate.npz" and names["report"] == "report.md"
    assert names["summary cluster"] == "clusters.json"
    assert names["summary evaluate"] == "evaluate.json"
    assert names["single"] == "models/single.safetensors"
    assert names["classifier"] == "models/classifier.safetensors"
    assert names["clustered 2"] == "models/cluster-2.safetensors"
    assert names["refined 3"] == "models/refined/cluster-3.safetensors"
    assert names["refined 1 round 2"] == "models/refined/round2-cluster-1.safetensors"
    assert names["refined classifier"] == "models/refined/classifier.safetensors"
    assert names["refined partial"] == "models/refined/classifier.partial.safetensors"
    assert names["log single"] == "logs/single.jsonl"
    assert names["figure clusters"] == "fig_clusters.png"


def test_each_result_names_the_summary_the_run_folder_keeps_it_in(tmp_path):
    results = {
        "cluster": ClusterResult,
        "classify": ClassifyResult,
        "train": TrainResult,
        "refine": RefineResult,
        "evaluate": EvaluateResult,
    }
    names = {s: RunDir(tmp_path).summary(s).name for s in results}
    assert names == {s: cls.artifact for s, cls in results.items()}
    assert names == {
        "cluster": "clusters.json",
        "classify": "classify.json",
        "train": "train.json",
        "refine": "refine.json",
        "evaluate": "evaluate.json",
    }
    assert RunDir(tmp_path).summary("ablation").name == "ablation.json"


def test_each_artifact_belongs_to_the_stage_that_writes_it(tmp_path):
    rundir = RunDir(tmp_path)
    assert {s: rundir.stage_of(rundir.summary(s)) for s in summaries()} == {
        s: s for s in summaries()
    }
    assert {s: stage_of(name) for s, name in ARRAYS.items()} == {s: s for s in ARRAYS}
    assert rundir.stage_of(rundir.log("classifier")) == "classify"
    assert rundir.stage_of(rundir.log("cluster-2")) == "train"
    assert rundir.stage_of(rundir.log("single")) == "train"
    assert rundir.stage_of(rundir.log("refine1-cluster-2")) == "refine"
    assert rundir.stage_of(rundir.log("refined-classifier")) == "refine"
    assert rundir.stage_of(rundir.shards / "shard-00000.npz") == "solve"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda r: r.controller("single", 1), "single controller has no cluster"),
        (lambda r: r.controller("clustered"), "cluster must be an integer >= 1, got None"),
        (lambda r: r.controller("clustered", 0), "cluster must be an integer >= 1, got 0"),
        (lambda r: r.controller("clustered", True), "cluster must be an integer >= 1"),
        (lambda r: r.controller("clustered", 1, round=1), "only refined controllers have"),
        (lambda r: r.controller("refined", 1, round=0), "round must be an integer >= 1"),
        (lambda r: r.controller("switching", 1), r"unknown policy 'switching' \(known: single"),
        (lambda r: r.classifier("clustered", partial=True), "only a refined classifier"),
        (lambda r: r.summary("solve"), "stage 'solve' writes no summary"),
        (lambda r: r.log("../config"), "a log name must be a plain file name"),
        (lambda r: r.figure(""), "a figure name must be a plain file name"),
    ],
)
def test_a_path_that_the_layout_does_not_have_is_refused(tmp_path, call, match):
    with pytest.raises(ValueError, match=match):
        call(RunDir(tmp_path))


def test_a_run_dir_is_a_path_and_nothing_is_created_until_written(tmp_path):
    rundir = RunDir(tmp_path / "run")
    assert Path(rundir) == tmp_path / "run" == rundir.path and os.fspath(rundir) == str(rundir)
    _layout(rundir)
    assert not (tmp_path / "run").exists()


def test_reads_and_writes_go_through_the_ledger_by_path_or_name(tmp_path):
    rundir = RunDir(tmp_path)
    rundir.write_json(rundir.summary("classify"), {"config_hash": "k"})
    rundir.write_npz(rundir.clusters, {"labels": np.arange(3)}, key="c")
    rundir.write(rundir.log("single"), b'{"epoch": 1}\n')
    assert rundir.name_of(rundir.log("single")) == "logs/single.jsonl"
    assert read_json_artifact(tmp_path, "classify.json") == {"config_hash": "k"}
    assert rundir.read_json("classify.json") == rundir.read_json(rundir.summary("classify"))
    assert rundir.read_npz(rundir.clusters, key="c")["labels"].tolist() == [0, 1, 2]
    assert rundir.verify(rundir.clusters) == "c" and rundir.verify(rundir.log("single")) is None
    assert rundir.read(rundir.log("single")) == b'{"epoch": 1}\n'
    assert rundir.logs() == [rundir.log("single")]
    with rundir.lock():
        assert rundir.lock_file.read_text().strip() == str(os.getpid())
    assert not rundir.lock_file.exists()


def test_a_relative_run_folder_writes_its_files_inside_it_not_below_a_copy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rundir = RunDir(Path("runs") / "q")
    rundir.path.mkdir(parents=True)
    rundir.write_json(rundir.summary("cluster"), {"a": 1}, key="k")
    assert (tmp_path / "runs" / "q" / "clusters.json").is_file()
    assert not (tmp_path / "runs" / "q" / "runs").exists()
    assert RunDir("runs/q").read_json(RunDir("runs/q").summary("cluster"), key="k") == {"a": 1}
    assert read_json_artifact("runs/q", "clusters.json", key="k") == {"a": 1}
