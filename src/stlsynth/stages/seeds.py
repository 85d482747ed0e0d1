"""The experiment over several training seeds: the stages after clustering repeated with
other seeds on the same optimal set, clusters and test set, and each policy's accuracy as a
mean and range over them.

Training outcomes vary from seed to seed more than one run's confidence interval says, so a
comparison of policies is made over several seeds. Seed 1 is the run folder itself; seed
``s`` >= 2 is its ``seeds/seed-<s>`` (:meth:`~stlsynth.rundir.RunDir.seed_folder`), a run
folder of its own, whose configuration (:func:`seeded`) moves the classifier's and the
controllers' seeds (``classify.seed``, ``train.seed``) by ``SEED_STRIDE * (s - 1)``. It
starts with the first folder's solve shards and clusters, verified again where they are
read; its later stages run as in any folder, skipped when done, so an interrupted run
resumes.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

from stlsynth.config import ExperimentConfig, dump_config
from stlsynth.experiment import check_config
from stlsynth.io import atomic_write_text
from stlsynth.report import table_seeds
from stlsynth.results import ClusterResult, EvaluateResult, SeedsResult
from stlsynth.rundir import ARRAYS, RunDir, locked
from stlsynth.shards import SHARD_MANIFEST
from stlsynth.stages.base import Bars, Folder

__all__ = ["SEED_STRIDE", "SHARED", "run_seeds", "seeded"]

SEED_STRIDE = 1000
"""How far apart the repetitions' seeds are: the ablation's ensemble members take the next
few seeds after ``train.seed``, so repetitions keep clear of them."""

SHARED = ("solve", "cluster")
"""The stages whose results every repetition shares."""


def seeded(config: ExperimentConfig, seed: int) -> ExperimentConfig:
    """``config`` for the repetition ``seed`` >= 1 (1: ``config`` itself).

    Raises
    ------
    ValueError
        For a ``seed`` below 1.
    """
    if seed < 1:
        raise ValueError(f"seed must be an integer >= 1, got {seed!r}")
    step = SEED_STRIDE * (seed - 1)
    controller = config.train.controller
    train = dataclasses.replace(
        config.train, controller=dataclasses.replace(controller, seed=controller.seed + step)
    )
    classify = dataclasses.replace(config.classify, seed=config.classify.seed + step)
    return dataclasses.replace(config, classify=classify, train=train)


def run_seeds(
    config: ExperimentConfig,
    out: Folder,
    seeds: int,
    *,
    force: bool = False,
    progress: Bars | None = None,
) -> SeedsResult:
    """The whole experiment in ``out``, then its stages after clustering for each further
    seed in its seed folder; ``seeds.json`` and ``seeds.md`` in ``out``.

    Parameters
    ----------
    config
        The experiment (seed 1).
    out
        The run folder, created if it does not exist.
    seeds
        Repetitions, >= 1.
    force
        Recompute every stage of ``out``, and every unshared stage of the seed folders.
    progress
        Makes the progress bars.

    Raises
    ------
    ValueError
        For ``seeds`` below 1.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an integer >= 1, got {seeds!r}")
    check_config(config)
    return _run_seeds(config, out, seeds, force, progress)


@locked(create=True)
def _run_seeds(
    config: ExperimentConfig, out: Folder, seeds: int, force: bool, progress: Bars | None
) -> SeedsResult:
    from stlsynth.stages import PIPELINE, run  # the package imports this module

    rundir = RunDir(out)
    evaluations = [run(config, rundir, force=force, progress=progress)["evaluate"]]
    for seed in range(2, seeds + 1):
        folder = RunDir(rundir.seed_folder(seed))
        with folder.lock(create=True):
            _share(rundir, folder)
            again = seeded(config, seed)
            atomic_write_text(folder.config, dump_config(again))
            for stage in PIPELINE:
                redo = force and stage.name not in SHARED
                stage.run(again, folder, force=redo, progress=progress)
            evaluations.append(_evaluation(folder))
    result = _gathered(rundir, config, evaluations, seeds)
    rundir.write_json(rundir.seeds, result.to_json())
    atomic_write_text(rundir.seeds_table, table_seeds(result))
    return result


def _evaluation(folder: RunDir) -> EvaluateResult:
    return EvaluateResult.from_json(folder.read_json(folder.summary("evaluate")))


def _share(source: RunDir, target: RunDir) -> None:
    """Give ``target`` the solve shards (unless it holds them already) and the clusters of
    ``source``, each checked again where it is read: the shards against their manifest, the
    clusters against the ledger."""
    manifests = source.shards / SHARD_MANIFEST, target.shards / SHARD_MANIFEST
    if source.shards.is_dir() and not _same_file(*manifests):
        shutil.rmtree(target.shards, ignore_errors=True)
        shutil.copytree(source.shards, target.shards)
    for name in (ClusterResult.artifact, ARRAYS["cluster"]):
        target.write(name, source.read(name), source.verify(name))


def _same_file(a: Path, b: Path) -> bool:
    return a.is_file() and b.is_file() and a.read_bytes() == b.read_bytes()


def _gathered(
    rundir: RunDir, config: ExperimentConfig, evaluations: Sequence[EvaluateResult], seeds: int
) -> SeedsResult:
    """The policies every repetition evaluated, and their figures in each."""
    names = [n for n in evaluations[0].metrics if all(n in e.metrics for e in evaluations)]
    folders = [".", *(rundir.name_of(rundir.seed_folder(s)) for s in range(2, seeds + 1))]
    return SeedsResult(
        train_seeds=tuple(seeded(config, s).train.seed for s in range(1, seeds + 1)),
        folders=tuple(folders),
        accuracy={n: tuple(e.metrics[n].accuracy for e in evaluations) for n in names},
        mean_robustness={
            n: tuple(e.metrics[n].mean_robustness for e in evaluations) for n in names
        },
    )
