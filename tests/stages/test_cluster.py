"""The cluster stage: its artifacts where the run folder says, skipping when up to date,
the CLI, refusing an optimal set of another configuration."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from stlsynth.cluster import signature
from stlsynth.config import config_from_dict, dump_config
from stlsynth.errors import StlsynthError
from stlsynth.results import ClusterResult
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages import cluster
from stlsynth.stages.common import read_optimal

from .tiny import OTHER_SOLVE, STLSYNTH, TINY, copy_folder


@pytest.fixture(scope="module")
def run(solved, tmp_path_factory):
    return copy_folder(solved, tmp_path_factory.mktemp("cluster"))


def test_cluster_stage_writes_labels_summary_and_figure(run):
    cfg = config_from_dict(TINY)
    result = cluster.run(cfg, run)
    rundir = RunDir(run)
    assert isinstance(result, ClusterResult)
    with np.load(rundir.clusters) as data:
        labels, index = data["labels"], data["index"]
    assert index.tolist() == list(range(12))
    assert labels.min() >= 0 and labels.max() == result.n_clusters - 1
    assert list(result.sizes) == np.bincount(labels).tolist()
    assert list(result.sizes) == sorted(result.sizes, reverse=True)
    assert json.loads(rundir.summary("cluster").read_text()) == result.to_json()
    assert rundir.figure("clusters").stat().st_size > 10_000
    # Up to date: returned without recomputing; another criterion recomputes.
    stamp = rundir.clusters.stat().st_mtime_ns
    assert cluster.run(cfg, run) == result
    assert rundir.clusters.stat().st_mtime_ns == stamp
    other = config_from_dict({**TINY, "cluster": {**TINY["cluster"], "criterion": "mic"}})
    assert cluster.run(other, run).criterion == "mic"


def test_cluster_needs_the_solve_stage(tmp_path):
    with pytest.raises(StlsynthError, match="run the solve stage first"):
        cluster.run(config_from_dict(TINY), tmp_path)


def test_cli_cluster(run, tmp_path):
    cmd = [*STLSYNTH, "cluster", "--run"]
    proc = subprocess.run([*cmd, str(run), "--force"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "clusters of 12 optimal trajectories" in proc.stdout
    assert f"wrote {RunDir(run).clusters} and {RunDir(run).figure('clusters')}" in proc.stdout
    missing = subprocess.run([*cmd, str(tmp_path / "none")], capture_output=True, text=True)
    assert missing.returncode == 2 and "config.toml does not exist" in missing.stderr


def test_refused_solve_keeps_config_toml_and_cluster_still_uses_it(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    cluster.run(config_from_dict(TINY), copy)
    before = (copy / "config.toml").read_bytes()
    other = tmp_path / "other.toml"
    other.write_text(dump_config(config_from_dict(OTHER_SOLVE)))
    proc = subprocess.run(
        [*STLSYNTH, "solve", "--config", str(other), "--out", str(copy)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "holds shards for another configuration" in proc.stderr
    assert (copy / "config.toml").read_bytes() == before
    # Up to date under the run's own configuration: the CLI recomputes nothing.
    stamp = (copy / "clusters.npz").stat().st_mtime_ns
    proc = subprocess.run([*STLSYNTH, "cluster", "--run", str(copy)], capture_output=True)
    assert proc.returncode == 0, proc.stderr
    assert (copy / "clusters.npz").stat().st_mtime_ns == stamp


def test_cluster_refuses_an_optimal_set_of_another_configuration(run):
    with pytest.raises(StlsynthError, match=r"optimal\.npz was computed for another config"):
        cluster.run(config_from_dict(OTHER_SOLVE), run, force=True)


def test_signature_clusters_are_the_distinct_signatures_of_the_optimal_trajectories(run):
    cfg = config_from_dict(
        {**TINY, "cluster": {**TINY["cluster"], "features": "signature", "min_share": 0.0}}
    )
    result = cluster.run(cfg, run)
    rundir = RunDir(run)
    optimal = read_optimal(cfg, rundir)
    usable = ~optimal.failed
    X = optimal.X[usable]
    sig = signature(build_scenario(cfg.scenario).spec(optimal.params[usable]), X)
    with np.load(rundir.clusters) as data:
        labels, features = data["labels"], data["features"]
    # The paper's specification chooses one of two transit regions: one choice point.
    assert sig.paths == ("spec.args[0]",)
    assert np.array_equal(features, np.hstack([sig.chosen, sig.first]))
    # min_share 0: one cluster per distinct signature, the largest first.
    distinct = {tuple(row) for row in sig.chosen}
    assert result.n_clusters == len(distinct) == len(set(labels[usable].tolist()))
    for c in range(result.n_clusters):
        assert len({tuple(row) for row in sig.chosen[labels[usable] == c]}) == 1
    assert list(result.sizes) == sorted(result.sizes, reverse=True)
    assert result.features == "signature" and result.history == (len(distinct),) * 2
    assert result.criterion == "min_share 0"
