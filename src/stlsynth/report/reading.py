"""What the report reads from a run folder: every stage's result and the arrays of its
figures, each verified against the SHA-256 recorded when it was written
(:class:`~stlsynth.rundir.RunDir`), so a changed or damaged artifact is refused in one line
rather than reported."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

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

__all__ = [
    "FigureInputs",
    "RunResults",
    "read_figure_inputs",
    "read_log",
    "read_optimal",
    "read_results",
]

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
        solve=SolveSummary.from_optimal(read_optimal(rundir)),
        clusters=read(ClusterResult, "cluster"),
        classify=read(ClassifyResult, "classify"),
        train=read(TrainResult, "train"),
        evaluation=read(EvaluateResult, "evaluate"),
        refine=read(RefineResult, "refine") if has_refine else None,
    )


@dataclass(frozen=True)
class FigureInputs:
    """The arrays the report's figures are drawn from (:func:`read_figure_inputs`).

    Attributes
    ----------
    environment
        The parameters of the first optimal instance, (N_rows, width).
    rollouts
        The evaluate stage's test rollouts (``evaluate.npz``): ``params``
        (N, N_rows, width), ``<policy>.X`` (N, T+1, n_x), ``clustered.cluster`` (N,).
    logs
        Each network's epoch log by name (one dict per epoch), the refine stage's left out.
    flights
        The episodes flown step by step (``flown.npz``, see
        :func:`~stlsynth.report.animation.animate_flights`), None when none were flown.
    """

    environment: np.ndarray
    rollouts: dict[str, np.ndarray]
    logs: dict[str, list[dict]]
    flights: dict[str, np.ndarray] | None = None


def read_optimal(run_dir: str | Path | RunDir) -> OptimalSet:
    """The verified optimal set of ``run_dir`` (``optimal.npz``).

    Raises
    ------
    StlsynthError
        When the file is missing, is not the one recorded, or lacks a field.
    """
    rundir = RunDir(run_dir)
    return OptimalSet.from_arrays(rundir.read_npz(rundir.optimal))


def read_log(run_dir: str | Path | RunDir, path: str | Path) -> list[dict]:
    """The verified epoch log ``path`` of ``run_dir`` (one JSON object a line), one dict
    per epoch."""
    text = RunDir(run_dir).read(path).decode()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def read_figure_inputs(run_dir: str | Path | RunDir) -> FigureInputs:
    """Everything the report's figures are drawn from, each file verified.

    Raises
    ------
    StlsynthError
        One line naming the first file that is missing or is not the one recorded.
    """
    rundir = RunDir(run_dir)
    logs = rundir.logs()
    return FigureInputs(
        environment=read_optimal(rundir).params[0],
        rollouts=rundir.read_npz(rundir.rollouts),
        logs={p.stem: read_log(rundir, p) for p in logs if not p.stem.startswith("refine")},
        flights=rundir.read_npz(rundir.flights) if rundir.flights.is_file() else None,
    )
