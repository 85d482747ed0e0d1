"""The refine stage (beyond the paper): the clustered policy refined on its controllers'
own results (see :class:`~stlsynth.config.RefineConfig`).

Every training instance is labelled with the cluster controller that reaches the highest
exact robustness on it; for ``refine.rounds`` rounds each controller is fine-tuned on the
instances so labelled and the instances are labelled again; then a classifier learns the
labels of the round kept.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from stlsynth.checkpoints import checkpoint_meta
from stlsynth.config import ExperimentConfig
from stlsynth.data import Instances
from stlsynth.errors import StlsynthError
from stlsynth.models import Controller, DeepSetsClassifier, best_controllers
from stlsynth.results import RefineResult, RefineRound
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.stages.base import Bars, Folder, Stage, checked, epoch_callback, progress_bar
from stlsynth.stages.common import current_result, drop_stale, load_trained, require
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import cluster_count, load_controllers, policy_keys
from stlsynth.stages.robustness import robustness_matrix
from stlsynth.stages.training import ControllerJob, local_workers, train_controllers
from stlsynth.training import TrainLog, fit_classifier

__all__ = ["STAGE", "describe", "refine_controllers", "run"]

Snapshot = tuple[list[Path], np.ndarray, np.ndarray]
"""A round's controller checkpoints, and their robustness and control cost matrices."""


@checked
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> RefineResult | None:
    """Refine the clustered policy of ``rundir``; None (nothing done) unless
    ``refine.enabled``.

    Reads the train stage's cluster controllers; writes every round's controllers
    (``rundir.controller("refined", c, round=r)``), the refined policy's classifier and
    controllers (``rundir.classifier("refined")``, ``rundir.controller("refined", c)``)
    and the summary. Every controller and the classifier resume from their checkpoints;
    raising ``refine.rounds`` keeps the rounds already done. ``progress`` makes one bar
    per controller and one for the classifier.
    """
    if not config.refine.enabled:
        return None
    return _refine(config, RunDir(rundir), force=force, progress=progress)


@locked()
def _refine(
    config: ExperimentConfig, rundir: RunDir, *, force: bool, progress: Bars | None
) -> RefineResult:
    """:func:`run` of an enabled refinement, holding the folder's lock."""
    key = stage_key(config, "refine")
    if not force and rundir.classifier("refined").is_file():
        if done := current_result(rundir, "refine", RefineResult, key):
            return done
    start = _train_stage_controllers(config, rundir)
    # A round's key leaves out how many rounds follow: more rounds keep those already done.
    keys = (stage_key(config, "refine_round"), key)
    result = refine_controllers(
        config, rundir, start, "refined", keys, force=force, progress=progress
    )
    rundir.write_json(rundir.summary("refine"), result.to_json())
    return result


def refine_controllers(
    config: ExperimentConfig,
    rundir: RunDir,
    start: list[Path],
    policy: str,
    keys: tuple[str, str],
    *,
    force: bool = False,
    progress: Bars | None = None,
) -> RefineResult:
    """Refine the controllers of the checkpoints ``start`` as ``[refine]`` says; the
    result's ``config_hash`` is the classifier's key.

    Parameters
    ----------
    config, rundir
        The configuration and its run folder.
    start
        The checkpoints of the controllers to start from, one per cluster (or part).
    policy
        ``"refined"`` (the refine stage) or ``"random_refined"`` (the ablation's random
        partition): writes ``rundir.controller(policy, c, round=r)`` for every round,
        the kept round's ``rundir.controller(policy, c)`` and ``rundir.classifier(policy)``.
    keys
        The cache keys of the rounds' checkpoints and of the classifier.
    force, progress
        Retrain from scratch; one bar per network.
    """
    round_key, key = keys
    scenario = build_scenario(config.scenario)
    inst = scenario.instances(config.train.seed, "train", range(config.train.n_train))
    t0 = time.perf_counter()
    where = _Where(policy, round_key, force)
    rounds, snapshots, trained = _rounds(config, rundir, scenario, inst, start, where, progress)
    kept = _kept_round(config.refine.keep, rounds)
    paths, rho, cost = snapshots[kept]
    labels = best_controllers(rho, cost, scenario.gamma, config.refine.label)
    classifier, log = _fit_classifier(config, rundir, inst, labels, where, key, progress)
    for c, path in enumerate(paths, start=1):
        _copy(path, rundir.controller(policy, c))
    result = RefineResult(
        config_hash=key,
        rounds=tuple(rounds),
        kept_round=kept,
        label=config.refine.label,
        final_label_counts=_counts(labels, len(paths)),
        n_instances=len(inst.x0),
        classifier_val_accuracy=log.final.val_accuracy,
        classifier_train_accuracy=log.final.train_accuracy,
        clustered_satisfied=_chosen_satisfied(classifier, inst, rho),
        # Summed from the epoch logs, so that rounds resumed or reused still count.
        controllers_train_time_s=float(
            sum(e["wall_time"] for p in trained for e in checkpoint_meta(p).get("log", []))
        ),
        classifier_train_time_s=float(sum(e.wall_time for e in log.epochs)),
        wall_time_s=time.perf_counter() - t0,
    )
    rundir.classifier(policy, partial=True).replace(rundir.classifier(policy))
    return result


@dataclasses.dataclass(frozen=True)
class _Where:
    """Where a refinement writes: the policy's files, the rounds' key, and whether to
    retrain from scratch."""

    policy: str
    round_key: str
    force: bool

    @property
    def prefix(self) -> str:
        """The prefix of its networks' names (``"random-"`` for the random partition's)."""
        return "random-" if self.policy == "random_refined" else ""


def _train_stage_controllers(config: ExperimentConfig, rundir: RunDir) -> list[Path]:
    """The checkpoints of the train stage's cluster controllers, all present and trained
    for ``config`` (as is the classifier that numbers them)."""
    require(rundir.classifier("clustered"), "classify and train")
    n_c = cluster_count(rundir, keys=policy_keys(config))
    paths = [rundir.controller("clustered", c) for c in range(1, n_c + 1)]
    for path in paths:
        if checkpoint_meta(path).get("epoch") is None:
            raise StlsynthError(f"{path} does not exist: run the train stage first")
        load_trained(path, Controller, stage_key(config, "train"), "train")
    return paths


def _counts(labels: np.ndarray, n_c: int) -> tuple[int, ...]:
    return tuple(np.bincount(labels, minlength=n_c).tolist())


def _rounds(
    config: ExperimentConfig,
    rundir: RunDir,
    scenario: Scenario,
    inst: Instances,
    paths: list[Path],
    where: _Where,
    progress: Bars | None,
) -> tuple[list[RefineRound], list[Snapshot], list[Path]]:
    """Label, fine-tune, label again, ``refine.rounds`` times.

    Returns
    -------
    tuple
        Every round (0: the controllers ``paths`` started from), every round's snapshot,
        and the checkpoints fine-tuned.
    """
    cfg = config.refine
    rounds, snapshots, trained = [], [], []
    with local_workers(config.train) as workers:  # one set over the rounds
        for r in range(cfg.rounds + 1):
            rho, cost = robustness_matrix(scenario, load_controllers(paths), inst.x0, inst.params)
            labels = best_controllers(rho, cost, scenario.gamma, "robustness")
            best = float((rho.max(1) > 0).mean())
            rounds.append(RefineRound(r, _counts(labels, len(paths)), best))
            snapshots.append((list(paths), rho, cost))
            if r == cfg.rounds:
                break
            jobs, paths = _round_jobs(config, rundir, inst, labels, paths, r + 1, where)
            trained += [job.checkpoint for job in jobs]
            for _ in train_controllers(rundir, jobs, config.train, progress, workers):
                pass
    return rounds, snapshots, trained


def _round_jobs(
    config: ExperimentConfig,
    rundir: RunDir,
    inst: Instances,
    labels: np.ndarray,
    paths: list[Path],
    r: int,
    where: _Where,
) -> tuple[list[ControllerJob], list[Path]]:
    """The fine-tuning of round ``r`` of each controller on the instances it serves best
    (one that serves none is kept as it is), and the round's controller checkpoints."""
    cfg = config.refine
    key = where.round_key
    options = dataclasses.replace(
        config.train.finetune_options(), epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size
    )
    jobs, after = [], list(paths)
    for c, init in enumerate(paths, start=1):
        idx = np.flatnonzero(labels == c - 1)
        path = rundir.controller(where.policy, c, round=r)
        drop_stale(path, key, force=where.force)
        if len(idx) == 0:
            continue
        name = f"{where.prefix}refine{r}-cluster-{c}"
        x0, params = inst.x0[idx], inst.params[idx]
        jobs.append(ControllerJob(name, config.scenario, x0, params, options, path, key, init))
        after[c - 1] = path
    return jobs, after


def _kept_round(keep: str, rounds: list[RefineRound]) -> int:
    """The round whose controllers the refined policy keeps: the last one, or with
    ``keep="best"`` the latest of those that satisfy the most instances."""
    if keep != "best":
        return len(rounds) - 1
    served = np.array([r.best_satisfied for r in rounds])
    return int(np.flatnonzero(served == served.max())[-1])


def _fit_classifier(
    config: ExperimentConfig,
    rundir: RunDir,
    inst: Instances,
    labels: np.ndarray,
    where: _Where,
    key: str,
    progress: Bars | None,
) -> tuple[DeepSetsClassifier, TrainLog]:
    """Train the refined classifier on ``labels`` (N,), into its partial checkpoint."""
    cfg = config.refine
    options = dataclasses.replace(
        config.classify, epochs=cfg.classifier_epochs, batch_size=cfg.classifier_batch_size
    )
    path = rundir.classifier(where.policy, partial=True)
    drop_stale(path, key, force=where.force)
    name = f"{where.prefix}refined-classifier"
    with progress_bar(progress, name.replace("-", " "), "epoch") as bar:
        classifier, log = fit_classifier(
            inst.x0,
            inst.params,
            labels,
            options,
            checkpoint=path,
            config_hash=key,
            progress=epoch_callback(bar),
            environment=build_scenario(config.scenario).environment(),
        )
    rundir.write(rundir.log(name), log.to_json_lines().encode())
    return classifier, log


def _copy(source: Path, target: Path) -> None:
    """Copy the file ``source`` to ``target``, replacing it whole."""
    tmp = target.with_suffix(".tmp")
    shutil.copyfile(source, tmp)
    tmp.replace(target)


def _chosen_satisfied(classifier: DeepSetsClassifier, inst: Instances, rho: np.ndarray) -> float:
    """The fraction of instances that the controller ``classifier`` picks satisfies, by
    the robustness matrix ``rho`` (N, C)."""
    chosen = classifier.predict(
        torch.as_tensor(inst.x0, dtype=torch.float32),
        torch.as_tensor(inst.params, dtype=torch.float32),
    ).numpy()
    return float((rho[np.arange(len(chosen)), chosen] > 0).mean())


def describe(result: RefineResult | None, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the refinement."""
    if result is None:
        return "refine.enabled is false in this configuration: nothing to do"
    lines = [
        f"round {r.round}: instances per controller {list(r.label_counts)}, "
        f"best controller satisfies {r.best_satisfied:.3f}"
        for r in result.rounds
    ]
    lines.append(
        f"refined classifier: held-out accuracy {result.classifier_val_accuracy:.3f}; "
        f"its choice satisfies {result.clustered_satisfied:.3f} of the training instances"
    )
    return "\n".join(lines)


STAGE = Stage(
    name="refine",
    help="refine the clustered policy on its controllers' results (beyond the paper)",
    description="Label the training instances by the cluster controller that satisfies "
    "them best, fine-tune each controller on its instances, and train a classifier on "
    "the final labels ([refine] in the configuration).",
    run=run,
    describe=describe,
    folder_help="run folder with trained cluster controllers",
    force_help="redo from scratch",
    sections=("refine",),
    part="refine_round",
    result=RefineResult,
)
