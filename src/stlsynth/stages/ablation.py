"""The ablation stage (beyond the paper): what the clustering adds over several controllers.

With ``ablation.enabled`` (:class:`~stlsynth.config.AblationConfig`) it trains, with the
train stage's options and as many controllers as there are clusters, an ensemble (the
single RNN and controllers trained like it from other seeds) and a random partition (a
classifier of random labels, with the cluster sizes, and one controller per part of the
training instances it sends there). With ``refine.enabled`` the random partition's
controllers are then refined as the refine stage refines the clusters' (the same rounds,
labels and classifier), so that the refined policy has a counterpart without the
clusters. The evaluate stage compares them with the paper's policy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from stlsynth.config import ExperimentConfig
from stlsynth.data import Instances, OptimalSet
from stlsynth.models import DeepSetsClassifier
from stlsynth.options import ImitationOptions
from stlsynth.results import AblationResult, ControllerTraining
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import build_scenario
from stlsynth.seeding import instance_rng
from stlsynth.stages.base import Bars, Folder, Stage, checked
from stlsynth.stages.classify import fit_labels, labelled_optimal
from stlsynth.stages.common import (
    cluster_demonstrations,
    controller_lines,
    current_result,
    drop_stale,
    require,
)
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import cluster_count, policy_keys
from stlsynth.stages.refine import refine_controllers
from stlsynth.stages.training import ControllerJob, train_controllers
from stlsynth.training import (
    Demonstrations,
    require_demonstrations,
    split_by_cluster,
)

__all__ = ["STAGE", "describe", "random_labels", "run"]


@checked
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> AblationResult | None:
    """Train the ablation's controllers and classifier; None (nothing done) unless
    ``ablation.enabled``.

    Writes ``rundir.controller("ensemble", j)`` for ``j = 2..K`` (member 1 is the single
    RNN), ``rundir.classifier("random")``, ``rundir.controller("random", c)``, with
    ``refine.enabled`` the refined random partition (``rundir.classifier("random_refined")``,
    ``rundir.controller("random_refined", c)`` and their rounds, see
    :func:`~stlsynth.stages.refine.refine_controllers`), and the summary. Every network
    resumes from its checkpoint. ``progress`` makes one bar per network.
    """
    if not config.ablation.enabled:
        return None
    return _ablate(config, RunDir(rundir), force=force, progress=progress)


@locked()
def _ablate(
    config: ExperimentConfig, rundir: RunDir, *, force: bool, progress: Bars | None
) -> AblationResult:
    """:func:`run` of an enabled ablation, holding the folder's lock."""
    key = stage_key(config, "ablation")
    if not force and (done := current_result(rundir, "ablation", AblationResult, key)):
        return done
    require(rundir.controller("single"), "train")
    n_c = cluster_count(rundir, keys=policy_keys(config))
    optimal, clusters = labelled_optimal(config, rundir)
    labels = random_labels(clusters, config.train.controller.seed)
    classifier, val_accuracy = _random_classifier(
        config, rundir, (optimal.x0, optimal.params, labels), key, force, progress
    )
    cfg = config.train
    inst = build_scenario(config.scenario).instances(cfg.seed, "train", range(cfg.n_train))
    parts = split_by_cluster(classifier, inst.x0, inst.params)
    demos = _demonstrations(cfg.controller.imitation, optimal, labels)
    jobs = [
        ControllerJob(
            f"ensemble-{j}",
            config.scenario,
            inst.x0,
            inst.params,
            dataclasses.replace(cfg.controller, seed=cfg.controller.seed + j - 1),
            rundir.controller("ensemble", j),
            key,
            demonstrations=demos(None),
        )
        for j in range(2, n_c + 1)
    ]
    jobs += _random_jobs(config, rundir, inst, parts, key, demos)
    rows: dict[str, ControllerTraining] = {}
    for job in jobs:
        drop_stale(job.checkpoint, key, force=force)
    for name, row in train_controllers(rundir, jobs, cfg, progress):
        rows[name] = row
    refined = None
    if config.refine.enabled:  # the refine stage's refinement, from the random parts
        start = [rundir.controller("random", c) for c in range(1, len(parts) + 1)]
        refined = refine_controllers(config, rundir, start, "random_refined", (key, key),
                                     force=force, progress=progress)  # fmt: skip
    result = AblationResult(
        config_hash=key,
        controllers=rows,
        random_sizes=tuple(len(p) for p in parts),
        random_label_counts=tuple(np.bincount(labels[labels >= 0], minlength=n_c).tolist()),
        classifier_val_accuracy=val_accuracy,
        refined=refined,
    )
    rundir.write_json(rundir.summary("ablation"), result.to_json())
    return result


def _random_jobs(
    config: ExperimentConfig,
    rundir: RunDir,
    inst: Instances,
    parts: list[np.ndarray],
    key: str,
    demos: Callable[[int | None], Demonstrations | None],
) -> list[ControllerJob]:
    """The training of one controller per random part of the training instances ``inst``
    (``parts``: the indices the random classifier sends to each)."""
    jobs = []
    for c, idx in enumerate(parts, start=1):
        idx = idx if len(idx) else np.arange(config.train.n_train)  # as the train stage does
        job = ControllerJob(
            f"random-cluster-{c}",
            config.scenario,
            inst.x0[idx],
            inst.params[idx],
            config.train.controller,
            rundir.controller("random", c),
            key,
            demonstrations=demos(c),
        )
        jobs.append(job)
    return jobs


def random_labels(clusters: np.ndarray, seed: int) -> np.ndarray:
    """The cluster labels (N,) shuffled among the labelled instances (-1: left out, kept),
    so each random label has as many instances as its cluster."""
    out = clusters.copy()
    keep = np.flatnonzero(clusters >= 0)
    out[keep] = instance_rng(seed, "ablation-labels", 0).permutation(clusters[keep])
    return out


def _random_classifier(
    config: ExperimentConfig,
    rundir: RunDir,
    data: tuple[np.ndarray, np.ndarray, np.ndarray],
    key: str,
    force: bool,
    progress: Bars | None,
) -> tuple[DeepSetsClassifier, float]:
    """The classifier of ``data = (x0, params, labels)``, the optimal instances and their
    random labels (trained, or resumed), and its held-out accuracy."""
    x0, params, labels = data
    path = rundir.classifier("random")
    drop_stale(path, key, force=force)
    keep = labels >= 0
    data = (x0[keep], params[keep], labels[keep])
    model, log = fit_labels(
        config, rundir, data, path, key, name="random-classifier", progress=progress
    )
    return model, float(log.final.val_accuracy)


def describe(result: AblationResult | None, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the ablation."""
    if result is None:
        return "ablation.enabled is false in this configuration: nothing to do"
    lines = [
        f"random partition: {list(result.random_sizes)} training instances per part "
        f"(classifier held-out accuracy {result.classifier_val_accuracy:.3f})"
    ]
    lines += controller_lines(result.controllers)
    if (refined := result.refined) is not None:
        served = refined.rounds[refined.kept_round].best_satisfied
        lines.append(
            f"random partition refined: round {refined.kept_round} kept, its best controller "
            f"satisfies {served:.3f}; classifier held-out accuracy "
            f"{refined.classifier_val_accuracy:.3f}"
        )
    return "\n".join(lines)


STAGE = Stage(
    name="ablation",
    help="train an ensemble and a random partition beside the clusters (beyond the paper)",
    description="Train as many controllers as there are clusters from other seeds on all "
    "instances, and on a random partition with a classifier of random labels.",
    run=run,
    describe=describe,
    folder_help="run folder with trained controllers",
    force_help="retrain from scratch",
    sections=("ablation",),
    result=AblationResult,
)


def _demonstrations(
    imitation: ImitationOptions, optimal: OptimalSet, labels: np.ndarray
) -> Callable[[int | None], Demonstrations | None]:
    """What each ablation controller imitates where the train stage's controllers do: an
    ensemble member every satisfied optimal trajectory, as the single controller; a random
    group's controller those of its random group (of the clusters' sizes), as a cluster's
    controller those of its cluster."""
    if not imitation.enabled:
        return lambda cluster: None
    of = cluster_demonstrations(optimal, labels)

    def checked(cluster: int | None) -> Demonstrations:
        demos = of(cluster)
        name = "an ensemble member" if cluster is None else f"random-cluster-{cluster}"
        require_demonstrations(imitation, demos, name)
        return demos

    return checked
