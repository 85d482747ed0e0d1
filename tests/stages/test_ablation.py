"""The ablation stage: an ensemble of single RNNs from other seeds and a random partition
of the instances, each of as many controllers as there are clusters, the random
partition refined as the clusters are, evaluated on the paper's test set beside the
clustering."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import stlsynth.stages
from stlsynth.checkpoints import load_module
from stlsynth.config import config_from_dict
from stlsynth.models import SinglePolicy, rollout
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages import ablation, load_policy, training_seconds
from stlsynth.stages.ablation import random_labels
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import policy_keys
from stlsynth.stl import robustness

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


def test_the_random_partition_is_refined_from_its_own_controllers(ablated):
    path, results = ablated
    cfg = config_from_dict(ABLATION)
    keys = policy_keys(cfg)
    refined = results["ablation"].refined
    assert [r.round for r in refined.rounds] == [0, 1] and refined.kept_round == 1  # "last"
    assert all(sum(r.label_counts) == cfg.train.n_train for r in refined.rounds)
    # Round 0 is the random parts' own controllers: its best one satisfies the instances
    # that some random controller satisfies, recomputed here one controller at a time (an
    # instance within 1e-4 of robustness 0 may fall either way).
    random = load_policy(path, "random", keys=keys)
    sc = build_scenario(cfg.scenario)
    inst = sc.instances(cfg.train.seed, "train", range(cfg.train.n_train))
    spec = sc.spec(torch.as_tensor(inst.params, dtype=torch.float32))
    with torch.no_grad():
        rho = torch.stack(
            [
                robustness(
                    spec, rollout(SinglePolicy(c), sc.system, inst.x0, inst.params, sc.horizon)[0]
                )
                for c in random.controllers
            ],
            -1,
        )
    best = round(refined.rounds[0].best_satisfied * cfg.train.n_train)
    top = rho.amax(-1)
    assert int((top > 1e-4).sum()) <= best <= int((top > -1e-4).sum())
    # and labels each instance by the random controller of highest robustness (compared
    # where the best two are more than 1e-4 apart, so that rounding cannot swap them).
    two = rho.topk(2, -1).values
    if bool(((two[:, 0] - two[:, 1]) > 1e-4).all()):
        counts = np.bincount(rho.argmax(-1).numpy(), minlength=rho.shape[-1])
        assert tuple(counts.tolist()) == refined.rounds[0].label_counts
    # The refined policy keeps round 1: a part's fine-tuned controller where it served
    # instances, the random part's own where it served none; beside it, its classifier.
    rundir = RunDir(path)
    kept = load_policy(path, "random_refined", keys=keys)
    for c, served in enumerate(refined.rounds[0].label_counts, start=1):
        source = rundir.controller("random_refined", c, round=1) if served else None
        source = source or rundir.controller("random", c)
        want = load_module(source)[0].state_dict()
        got = kept.controllers[c - 1].state_dict()
        assert all(torch.equal(got[n], w) for n, w in want.items())
    assert kept.classifier.n_classes == len(random.controllers)
    assert "random partition, refined" in (path / "report.md").read_text()
    assert "random_partition_refined" in results["evaluate"].metrics
    seconds = sum(
        c.train_time_s
        for n, c in results["ablation"].controllers.items()
        if n.startswith("random-")
    )
    assert training_seconds(rundir, "random_partition_refined") == pytest.approx(
        seconds + refined.wall_time_s
    )
    assert "random partition refined: round 1 kept" in ablation.describe(
        results["ablation"], cfg, rundir
    )


def test_without_the_ablation_nothing_is_trained_and_no_row_appears(solved, tmp_path):
    path = copy_folder(solved, tmp_path)
    results = stlsynth.stages.run(config_from_dict(TWO), path)
    assert results["ablation"] is None and "random_partition" not in results["evaluate"].metrics
    assert not (path / "models" / "ensemble").exists()
    assert ablation.describe(None, config_from_dict(TWO), RunDir(path)).startswith("ablation.")
