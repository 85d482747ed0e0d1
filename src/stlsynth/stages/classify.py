"""The classify stage (Algorithm 2): the classifier from an instance ``(x0, obstacles)`` to
the cluster of its optimal trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stlsynth.config import ExperimentConfig
from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError
from stlsynth.models import DeepSetsClassifier
from stlsynth.results import ClassifyResult
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import build_scenario
from stlsynth.stages.base import Bars, Folder, Stage, checked, epoch_callback, progress_bar
from stlsynth.stages.common import current_result, drop_stale, is_current, read_optimal
from stlsynth.stages.keys import stage_key
from stlsynth.training import TrainLog, fit_classifier

__all__ = ["STAGE", "describe", "fit_labels", "labelled_optimal", "run"]


@checked
@locked()
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> ClassifyResult:
    """Train the classifier on the labelled optimal instances of ``rundir``.

    Reads ``rundir.optimal`` and ``rundir.clusters``; writes the checkpoint
    ``rundir.classifier("clustered")``, the log ``rundir.log("classifier")`` and the
    summary. Resumes from the last finished epoch; skipped when done for the same
    configuration, unless ``force``. ``progress`` makes the bar ``"classifier"``.
    """
    rundir = RunDir(rundir)
    key = stage_key(config, "classify")
    path = rundir.classifier("clustered")
    done = None if force else current_result(rundir, "classify", ClassifyResult, key)
    if done and is_current(path, key):
        return done
    optimal, labels = labelled_optimal(config, rundir)  # refused before anything changes
    drop_stale(path, key, force=force)
    keep = labels >= 0
    model, log = fit_labels(
        config,
        rundir,
        (optimal.x0[keep], optimal.params[keep], labels[keep]),
        path,
        key,
        name="classifier",
        progress=progress,
    )
    last = log.final
    result = ClassifyResult(
        config_hash=key,
        n_classes=model.n_classes,
        n_labelled=int(keep.sum()),
        val_fraction=config.classify.val_fraction,
        val_accuracy=last.val_accuracy,
        train_accuracy=last.train_accuracy,
        epochs=len(log.epochs),
        wall_time_s=float(sum(e.wall_time for e in log.epochs)),
        kept_epoch=log.kept,
    )
    rundir.write_json(rundir.summary("classify"), result.to_json())
    return result


def fit_labels(
    config: ExperimentConfig,
    rundir: RunDir,
    data: tuple[np.ndarray, np.ndarray, np.ndarray],
    path: Path,
    key: str,
    *,
    name: str,
    progress: Bars | None,
) -> tuple[DeepSetsClassifier, TrainLog]:
    """A classifier of ``data = (x0 (N, n_x), params (N, N_rows, width), labels (N,))``
    with the ``[classify]`` options, trained (or resumed) at the checkpoint ``path`` for
    the cache key ``key``; its epoch log is written to ``rundir.log(name)``, its progress
    bar is ``name`` with spaces."""
    x0, params, labels = data
    with progress_bar(progress, name.replace("-", " "), "epoch") as bar:
        model, log = fit_classifier(
            x0,
            params,
            labels,
            config.classify,
            checkpoint=path,
            config_hash=key,
            progress=epoch_callback(bar),
            environment=build_scenario(config.scenario).environment(),
        )
    rundir.write(rundir.log(name), log.to_json_lines().encode())
    return model, log


def labelled_optimal(config: ExperimentConfig, rundir: RunDir) -> tuple[OptimalSet, np.ndarray]:
    """The verified optimal set of ``rundir`` and its cluster labels (N,), -1: left out.

    Raises
    ------
    StlsynthError
        When either is refused, or the labels are not those of the optimal set.
    """
    clusters = rundir.read_npz(rundir.clusters, stage_key(config, "cluster"))
    optimal = read_optimal(config, rundir)
    if not np.array_equal(clusters["index"], optimal.index):
        raise StlsynthError(
            f"{rundir.clusters} does not match {rundir.optimal.name}: recompute the cluster stage"
        )
    return optimal, clusters["labels"]


def describe(result: ClassifyResult, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the classifier."""
    accuracy = f"held-out accuracy {result.val_accuracy:.3f} after {result.epochs} epochs"
    return f"classifier: {result.n_classes} clusters, {accuracy}\nwrote {rundir.classifier()}"


STAGE = Stage(
    name="classify",
    help="train the classification network (Algorithm 2)",
    description="Train the DeepSets classifier from (x0, obstacles) to the run's clusters.",
    run=run,
    describe=describe,
    folder_help="run folder with clusters.npz",
    force_help="retrain from scratch",
    sections=("classify",),
    result=ClassifyResult,
)
