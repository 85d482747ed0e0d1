"""The cluster, classify and train stages: artifacts, skipping when up to date, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from stlsynth.config import config_from_dict
from stlsynth.errors import StlsynthError
from stlsynth.pipeline import cluster_stage, solve_stage

TINY = {
    "solve": {"n": 12, "solver": "batched", "workers": 1, "batched": {"iterations": 30}},
    "cluster": {"n_landmarks": 8, "mds_dims": 4},
    "classify": {"epochs": 5},
    "train": {"n_train": 24, "epochs": 2, "batch_size": 8, "hidden": 8},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    solve_stage(config_from_dict(TINY), path)
    return path


def test_cluster_stage_writes_labels_summary_and_figure(run):
    cfg = config_from_dict(TINY)
    summary = cluster_stage(cfg, run)
    with np.load(run / "clusters.npz") as data:
        labels, index = data["labels"], data["index"]
    assert index.tolist() == list(range(12))
    assert labels.min() >= 0 and labels.max() == summary["n_clusters"] - 1
    assert summary["sizes"] == np.bincount(labels).tolist()
    assert summary["sizes"] == sorted(summary["sizes"], reverse=True)
    assert json.loads((run / "clusters.json").read_text()) == summary
    assert (run / "fig_clusters.png").stat().st_size > 10_000
    # Up to date: returned without recomputing; another criterion recomputes.
    stamp = (run / "clusters.npz").stat().st_mtime_ns
    assert cluster_stage(cfg, run) == summary
    assert (run / "clusters.npz").stat().st_mtime_ns == stamp
    other = config_from_dict({**TINY, "cluster": {**TINY["cluster"], "criterion": "mic"}})
    assert cluster_stage(other, run)["criterion"] == "mic"


def test_cluster_needs_the_solve_stage(tmp_path):
    with pytest.raises(StlsynthError, match="run the solve stage first"):
        cluster_stage(config_from_dict(TINY), tmp_path)


def test_cli_cluster(run, tmp_path):
    cmd = [sys.executable, "-m", "stlsynth", "cluster", "--run"]
    proc = subprocess.run([*cmd, str(run), "--force"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "clusters of 12 optimal trajectories" in proc.stdout
    missing = subprocess.run([*cmd, str(tmp_path / "none")], capture_output=True, text=True)
    assert missing.returncode == 2 and "config.toml does not exist" in missing.stderr


def test_classify_and_train_stages(run):
    from stlsynth.pipeline import classify_stage, train_stage
    from stlsynth.train import load_policy

    cfg = config_from_dict(TINY)
    clusters = cluster_stage(cfg, run)
    summary = classify_stage(cfg, run)
    assert summary["n_classes"] == clusters["n_clusters"] and summary["epochs"] == 5
    assert len((run / "logs" / "classifier.jsonl").read_text().splitlines()) == 5
    trained = train_stage(cfg, run)
    assert sum(trained["cluster_sizes"]) == 24
    names = {f"cluster-{c + 1}" for c in range(clusters["n_clusters"])} | {"single"}
    assert set(trained["controllers"]) == names
    for name in names:
        assert (run / "models" / f"{name}.safetensors").is_file()
        assert len((run / "logs" / f"{name}.jsonl").read_text().splitlines()) == 2
    assert trained["controllers"]["single"]["n_instances"] == 24
    # Done stages are skipped; policies rebuild from the run folder.
    stamp = (run / "models" / "single.safetensors").stat().st_mtime_ns
    assert train_stage(cfg, run)["controllers"] == trained["controllers"]
    assert (run / "models" / "single.safetensors").stat().st_mtime_ns == stamp
    policy = load_policy(run, "switching")
    assert len(policy.controllers) == clusters["n_clusters"]


def test_cli_classify_and_train(run):
    base = [sys.executable, "-m", "stlsynth"]
    for cmd in (["cluster"], ["classify"], ["train", "--controllers", "single"]):
        proc = subprocess.run([*base, *cmd, "--run", str(run)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
    assert "single: 24 instances, 2 epochs" in proc.stdout


def test_train_stage_can_fine_tune_clusters_from_the_single_controller(run, tmp_path):
    import shutil

    from stlsynth.pipeline import classify_stage, train_stage

    cfg = config_from_dict(
        {**TINY, "train": {**TINY["train"], "init_from_single": True, "finetune_epochs": 1}}
    )
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    cluster_stage(cfg, copy)
    classify_stage(cfg, copy)
    summary = train_stage(cfg, copy, controllers="clustered")
    rows = summary["controllers"]
    assert rows["single"]["epochs"] == 2 and not rows["single"]["fine_tuned_from_single"]
    tuned = [r for k, r in rows.items() if k != "single"]
    assert tuned and all(r["epochs"] == 1 and r["fine_tuned_from_single"] for r in tuned)


def test_parallel_training_gives_the_same_weights_as_serial(run, tmp_path):
    import shutil

    from safetensors.torch import load_file

    from stlsynth.pipeline import classify_stage, train_stage

    paths = {}
    for workers in (1, 2):
        cfg = config_from_dict({**TINY, "train": {**TINY["train"], "workers": workers}})
        copy = tmp_path / f"w{workers}"
        shutil.copytree(run, copy, ignore=shutil.ignore_patterns("models", "train.json"))
        cluster_stage(cfg, copy)
        classify_stage(cfg, copy)
        train_stage(cfg, copy)
        paths[workers] = copy / "models"
    names = sorted(p.name for p in paths[1].glob("*.safetensors"))
    assert names == sorted(p.name for p in paths[2].glob("*.safetensors")) and len(names) >= 3
    for name in names:
        a, b = load_file(str(paths[1] / name)), load_file(str(paths[2] / name))
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
