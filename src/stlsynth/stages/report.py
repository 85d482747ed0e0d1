"""The report stage: ``report.md`` and its figures, every number from the run's artifacts
(see :func:`stlsynth.report.write_report`)."""

from __future__ import annotations

from pathlib import Path

from stlsynth.config import ExperimentConfig
from stlsynth.errors import StlsynthError
from stlsynth.report import write_report
from stlsynth.rundir import RunDir, locked
from stlsynth.stages.base import Bars, Folder, Stage, checked
from stlsynth.stages.keys import stage_key

__all__ = ["STAGE", "describe", "run"]


@checked
@locked()
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> Path:
    """Write ``rundir.report`` and its figures from the run's artifacts.

    Every artifact the report reads is verified before anything is drawn
    (:func:`~stlsynth.report.write_report`); the evaluation must be the one of ``config``.
    The report is written anew on every call (``force`` and ``progress`` are not used).

    Returns
    -------
    Path
        The report.
    """
    rundir = RunDir(rundir)
    _check_evaluation(config, rundir)
    return write_report(config, rundir)


def _check_evaluation(config: ExperimentConfig, rundir: RunDir) -> None:
    """Refuse an evaluation of another configuration (the report verifies every file it
    reads against the ledger, and names the missing ones)."""
    evaluation = rundir.summary("evaluate")
    if evaluation.is_file():
        if rundir.read_json(evaluation).get("config_hash") != stage_key(config, "evaluate"):
            raise StlsynthError(
                f"{evaluation} was computed for another configuration: recompute the "
                "evaluate stage for this one"
            )


def describe(result: Path, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the report."""
    return f"wrote {result}"


STAGE = Stage(
    name="report",
    help="write report.md with the tables and figures of a run",
    run=run,
    describe=describe,
    force_help=None,
)
