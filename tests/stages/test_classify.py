"""The classify stage: its artifacts, skipping when up to date, refusing clusters of
another clustering without changing anything."""

from __future__ import annotations

import json

import pytest

from stlsynth.config import config_from_dict
from stlsynth.errors import StlsynthError
from stlsynth.results import ClassifyResult
from stlsynth.rundir import RunDir
from stlsynth.stages import classify, cluster

from .tiny import TINY, copy_folder


@pytest.fixture(scope="module")
def run(solved, tmp_path_factory):
    path = copy_folder(solved, tmp_path_factory.mktemp("classify"))
    cluster.run(config_from_dict(TINY), path)
    return path


def test_classify_stage_trains_on_the_clusters_and_skips_when_up_to_date(run):
    cfg = config_from_dict(TINY)
    clusters = cluster.run(cfg, run)
    result = classify.run(cfg, run)
    rundir = RunDir(run)
    assert isinstance(result, ClassifyResult)
    assert result.n_classes == clusters.n_clusters and result.epochs == 5
    assert result.n_labelled == clusters.n_trajectories
    assert len(rundir.log("classifier").read_text().splitlines()) == 5
    assert json.loads(rundir.summary("classify").read_text()) == result.to_json()
    stamp = rundir.classifier("clustered").stat().st_mtime_ns
    assert classify.run(cfg, run) == result
    assert rundir.classifier("clustered").stat().st_mtime_ns == stamp


def test_classify_refuses_clusters_of_another_clustering(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    cluster.run(config_from_dict(TINY), copy)
    classify.run(config_from_dict(TINY), copy)
    before = {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()}
    other = config_from_dict({**TINY, "cluster": {**TINY["cluster"], "criterion": "mic"}})
    with pytest.raises(StlsynthError, match=r"clusters\.npz was computed for another config"):
        classify.run(other, copy)
    # Refused, it changed nothing (the classifier of the other configuration included).
    assert {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()} == before
