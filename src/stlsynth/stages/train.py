"""The train stage (Algorithms 3 and 4): one controller per cluster, and the single-RNN
baseline.

Beyond the paper, with ``train.conditioned``, also one
:class:`~stlsynth.models.ModeConditionedController` on all the training instances
(``rundir.controller("conditioned")``), holding the classifier that picks each instance's
mode: trained like the single controller, from scratch (never fine-tuned from it), and,
with imitation, shown every satisfied optimal trajectory as the single controller is (the
mode of each is the classifier's, as in closed loop)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from stlsynth.config import ExperimentConfig
from stlsynth.data import Instances
from stlsynth.models import DeepSetsClassifier
from stlsynth.results import ControllerTraining, TrainResult
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import build_scenario
from stlsynth.stages.base import Argument, Bars, Folder, Stage, checked
from stlsynth.stages.classify import labelled_optimal
from stlsynth.stages.common import (
    cluster_demonstrations,
    controller_lines,
    drop_stale,
    load_trained,
    previous_result,
    require,
)
from stlsynth.stages.keys import stage_key
from stlsynth.stages.training import ControllerJob, train_controllers
from stlsynth.training import require_demonstrations, split_by_cluster

__all__ = ["CONTROLLERS", "STAGE", "describe", "run"]

log = logging.getLogger(__name__)

CONTROLLERS = ("all", "clustered", "single")
"""What the stage can train: every controller, the cluster controllers, the single one."""


@checked
@locked()
def run(
    config: ExperimentConfig,
    rundir: Folder,
    *,
    force: bool = False,
    progress: Bars | None = None,
    controllers: str = "all",
) -> TrainResult:
    """Train the cluster controllers and the single baseline on new instances.

    Draws ``train.n_train`` new instances (stage ``"train"`` seeds, never those of the
    solve or test stages), splits them by the classifier's prediction, and trains one
    controller per cluster on its share (``rundir.controller("clustered", c)``) and the
    single baseline on all of them (``rundir.controller("single")``), each with the same
    epochs; with ``train.conditioned`` (and ``controllers="all"``) also the
    mode-conditioned controller (see the module). Every controller resumes from its last
    finished epoch; those already trained for the configuration are kept. Controllers
    train ``train.workers`` at a time, each in its own process.

    Parameters
    ----------
    controllers
        One of :data:`CONTROLLERS` (the single one is trained first in any case with
        ``train.init_from_single``).
    progress
        Makes one bar per controller.

    Returns
    -------
    TrainResult
        Cluster sizes and each controller's training time and final fraction satisfied.

    Raises
    ------
    ValueError
        For another ``controllers``.
    """
    if controllers not in CONTROLLERS:
        raise ValueError(
            f"controllers must be one of {', '.join(CONTROLLERS)}, got {controllers!r}"
        )
    rundir = RunDir(rundir)
    require(rundir.classifier("clustered"), "classify")
    path = rundir.classifier("clustered")
    classifier = load_trained(path, DeepSetsClassifier, stage_key(config, "classify"), "classify")
    cfg = config.train
    inst = build_scenario(config.scenario).instances(cfg.seed, "train", range(cfg.n_train))
    parts = split_by_cluster(classifier, inst.x0, inst.params)
    key = stage_key(config, "train")
    previous = previous_result(rundir, "train", TrainResult, force=force)
    rows = dict(previous.controllers) if previous and previous.config_hash == key else {}
    sizes = tuple(len(p) for p in parts)
    todo = _todo(config, rundir, inst, parts, controllers, rows, key, force, classifier)
    for wave in _waves(todo, cfg.init_from_single):
        for name, row in train_controllers(rundir, wave, cfg, progress):
            rows[name] = row
            rundir.write_json(rundir.summary("train"), TrainResult(key, rows, sizes).to_json())
    result = TrainResult(key, rows, sizes)
    rundir.write_json(rundir.summary("train"), result.to_json())
    return result


def _wanted(config: ExperimentConfig, parts: list[np.ndarray], controllers: str) -> list:
    """``(name, instances, cluster number or None)`` of the controllers ``controllers``
    asks for, in the order they train."""
    cfg = config.train
    wanted: list[tuple[str, np.ndarray, int | None]] = []
    if controllers in ("single", "all") or cfg.init_from_single:
        wanted.append(("single", np.arange(cfg.n_train), None))
    if controllers in ("clustered", "all"):
        wanted += [(f"cluster-{c + 1}", p, c + 1) for c, p in enumerate(parts)]
    if controllers == "all" and cfg.conditioned:
        wanted.append(("conditioned", np.arange(cfg.n_train), None))
    if not cfg.init_from_single:  # the paper's order: clusters, then the baseline
        wanted.sort(key=lambda w: w[0] == "single")
    return wanted


def _checkpoint(rundir: RunDir, name: str, cluster: int | None) -> Path:
    """The checkpoint of the controller ``name`` (of ``cluster``, None for the single and
    the conditioned ones)."""
    if name == "conditioned":
        return rundir.controller("conditioned")
    return rundir.controller("single" if cluster is None else "clustered", cluster)


def _todo(
    config: ExperimentConfig,
    rundir: RunDir,
    inst: Instances,
    parts: list[np.ndarray],
    controllers: str,
    rows: dict[str, ControllerTraining],
    key: str,
    force: bool,
    classifier: DeepSetsClassifier,
) -> list[ControllerJob]:
    """The controllers to train: those wanted and not trained yet for ``key`` (the
    conditioned one holding ``classifier``)."""
    cfg = config.train
    demos = None
    if cfg.controller.imitation.enabled:
        demos = cluster_demonstrations(*labelled_optimal(config, rundir))
    todo = []
    for name, idx, cluster in _wanted(config, parts, controllers):
        path = _checkpoint(rundir, name, cluster)
        drop_stale(path, key, force=force)
        finetune = cfg.init_from_single and cluster is not None
        options = cfg.finetune_options() if finetune else cfg.controller
        done = rows.get(name)
        if done and done.epochs == options.epochs and path.is_file() and not force:
            continue
        if len(idx) == 0:
            # A cluster the classifier never predicts: train on everything so the clustered
            # policy stays defined (it will never route an instance here).
            log.warning("train: cluster %s receives no instances; using all of them", name)
            idx = np.arange(cfg.n_train)
        init = rundir.controller("single") if finetune else None
        shown = None if demos is None or not options.imitation.enabled else demos(cluster)
        require_demonstrations(options.imitation, shown, name)
        job = (name, config.scenario, inst.x0[idx], inst.params[idx], options, path, key, init)
        held = classifier if name == "conditioned" else None
        todo.append(ControllerJob(*job, shown, conditioned_on=held))
    return todo


def _waves(jobs: list[ControllerJob], init_from_single: bool) -> list[list[ControllerJob]]:
    """Groups of jobs that can train at the same time, in order: cluster controllers
    fine-tuned from the single one wait for it."""
    if not init_from_single:
        return [jobs]
    return [[j for j in jobs if j.init is None], [j for j in jobs if j.init is not None]]


def describe(result: TrainResult, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the trained controllers."""
    lines = [f"instances per cluster (Algorithm 3): {list(result.cluster_sizes)}"]
    return "\n".join(lines + controller_lines(result.controllers))


STAGE = Stage(
    name="train",
    help="train the RNN controllers (Algorithms 3 and 4) and the single baseline",
    description="Split new instances by the classifier and train one RNN controller per "
    "cluster by backpropagation through time, and the single-RNN baseline on all.",
    run=run,
    describe=describe,
    folder_help="run folder with a trained classifier",
    force_help="retrain from scratch",
    arguments=(
        Argument(
            "--controllers",
            "which controllers to train (default: all)",
            choices=CONTROLLERS,
            default="all",
        ),
    ),
    sections=("train",),
    result=TrainResult,
)
