"""What the report reads from a run folder: every stage's result, verified against the
SHA-256 recorded when it was written (:class:`~stlsynth.rundir.RunDir`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError
from stlsynth.results import (
    ClassifyResult,
    ClusterResult,
    EvaluateResult,
    RefineResult,
    SolveSummary,
    TrainResult,
)
from stlsynth.rundir import RunDir

__all__ = ["RunResults", "read_results"]

R = TypeVar("R", ClusterResult, ClassifyResult, TrainResult, RefineResult, EvaluateResult)


@dataclass(frozen=True)
class RunResults:
    """Every stage's result that the report reads.

    Attributes
    ----------
    solve, clusters, classify, train, evaluation
        The results of the solve, cluster, classify, train and evaluate stages.
    refine
        The refine stage's, None when it is not enabled or has not run.
    """

    solve: SolveSummary
    clusters: ClusterResult
    classify: ClassifyResult
    train: TrainResult
    evaluation: EvaluateResult
    refine: RefineResult | None = None


_NEEDED = ("cluster", "classify", "train", "evaluate")
"""The stages whose summaries the report needs (and the evaluate stage's rollouts)."""


def read_results(run_dir: str | Path | RunDir, *, refine: bool) -> RunResults:
    """The verified results of every stage of ``run_dir``.

    Parameters
    ----------
    run_dir
        The run folder (a path or a :class:`~stlsynth.rundir.RunDir`).
    refine
        Whether to read the refine stage's result (when it exists).

    Raises
    ------
    StlsynthError
        When a result is missing, is not the one recorded, or is malformed.
    """
    rundir = RunDir(run_dir)
    needed = [*(rundir.summary(stage) for stage in _NEEDED), rundir.rollouts]
    missing = [p.name for p in needed if not p.is_file()]
    if missing:
        raise StlsynthError(f"{rundir} lacks {', '.join(missing)}: run the earlier stages first")

    def read(cls: type[R], stage: str) -> R:
        return cls.from_json(rundir.read_json(rundir.summary(stage)))

    has_refine = refine and rundir.summary("refine").is_file()
    return RunResults(
        solve=SolveSummary.from_optimal(OptimalSet.load(rundir.optimal)),
        clusters=read(ClusterResult, "cluster"),
        classify=read(ClassifyResult, "classify"),
        train=read(TrainResult, "train"),
        evaluation=read(EvaluateResult, "evaluate"),
        refine=read(RefineResult, "refine") if has_refine else None,
    )
