"""The ablation stage: an ensemble of single RNNs from other seeds and a random partition
of the instances, each of as many controllers as there are clusters, evaluated on the
paper's test set beside the clustering."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import stlsynth.stages
from stlsynth.config import config_from_dict
from stlsynth.rundir import RunDir
from stlsynth.stages import ablation, load_policy, training_seconds
from stlsynth.stages.ablation import random_labels
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import policy_keys

from .tiny import FULL, copy_folder

TWO = {**FULL, "cluster": {**FULL["cluster"], "k_init": 2, "kmax": 2}}
ABLATION = {**TWO, "ablation": {"enabled": True}}


@given(st.lists(st.integers(-1, 3), min_size=1, max_size=60), st.integers(0, 2**31))
def test_random_labels_keep_each_clusters_size_and_the_unlabelled(clusters, seed):
    clusters = np.asarray(clusters)
    labels = random_labels(clusters, seed)
    np.testing.assert_array_equal(labels == -1, clusters == -1)
    np.testing.assert_array_equal(np.sort(labels), np.sort(clusters))
    np.testing.assert_array_equal(labels, random_labels(clusters, seed))


@pytest.fixture(scope="module")
def ablated(solved, tmp_path_factory):
    path = copy_folder(solved, tmp_path_factory.mktemp("ablation"))
    results = stlsynth.stages.run(config_from_dict(ABLATION), path)
    return path, results


def test_the_ensemble_is_the_single_rnn_and_others_from_other_seeds_on_every_instance(ablated):
    path, results = ablated
    cfg = config_from_dict(ABLATION)
    n_c = results["classify"].n_classes
    assert n_c == 2
    done = results["ablation"]
    assert set(done.controllers) == {"ensemble-2", "random-cluster-1", "random-cluster-2"}
    assert done.controllers["ensemble-2"].n_instances == cfg.train.n_train
    ensemble = load_policy(path, "ensemble", "simulate", keys=policy_keys(cfg))
    single = load_policy(path, "single", keys=policy_keys(cfg))
    assert len(ensemble.controllers) == n_c
    first, other = (dict(c.named_parameters()) for c in ensemble.controllers)
    for name, weight in single.controller.named_parameters():
        assert torch.equal(first[name], weight)  # member 1 is the single RNN itself
    assert any(not torch.equal(other[n], w) for n, w in first.items())  # another seed


def test_the_random_partition_has_the_cluster_sizes_and_covers_the_training_instances(ablated):
    path, results = ablated
    done = results["ablation"]
    clusters = RunDir(path).read_npz(
        RunDir(path).clusters, stage_key(config_from_dict(ABLATION), "cluster")
    )
    labels = clusters["labels"]
    want = sorted(np.bincount(labels[labels >= 0], minlength=2).tolist())
    assert sorted(done.random_label_counts) == want
    assert sum(done.random_sizes) == config_from_dict(ABLATION).train.n_train
    sizes = [done.controllers[f"random-cluster-{c}"].n_instances for c in (1, 2)]
    assert sizes == [
        s if s else config_from_dict(ABLATION).train.n_train for s in done.random_sizes
    ]


def test_the_evaluation_shows_the_ablation_beside_the_paper_and_the_ensemble_never_loses(ablated):
    path, results = ablated
    metrics = results["evaluate"].metrics
    assert {"ensemble_simulate", "random_partition", "random_partition_simulate"} <= set(metrics)
    arrays = RunDir(path).read_npz(
        RunDir(path).rollouts, stage_key(config_from_dict(ABLATION), "evaluate")
    )
    single, ensemble = arrays["single.robustness"], arrays["ensemble_simulate.robustness"]
    # Simulate-select over a pool holding the single RNN satisfies wherever it does
    # (up to rounding: an instance within 1e-4 of robustness 0 may change sides).
    assert np.all((ensemble > 0) | (single <= 1e-4))
    text = (path / "report.md").read_text()
    assert "ensemble of single RNNs, simulate-select" in text and "random partition" in text
    seconds = {n: c.train_time_s for n, c in results["ablation"].controllers.items()}
    single = results["train"].controllers["single"].train_time_s
    rundir = RunDir(path)
    assert training_seconds(rundir, "ensemble_simulate") == single + seconds["ensemble-2"]
    random = seconds["random-cluster-1"] + seconds["random-cluster-2"]
    assert training_seconds(rundir, "random_partition") == pytest.approx(random)


def test_without_the_ablation_nothing_is_trained_and_no_row_appears(solved, tmp_path):
    path = copy_folder(solved, tmp_path)
    results = stlsynth.stages.run(config_from_dict(TWO), path)
    assert results["ablation"] is None and "random_partition" not in results["evaluate"].metrics
    assert not (path / "models" / "ensemble").exists()
    assert ablation.describe(None, config_from_dict(TWO), RunDir(path)).startswith("ablation.")
