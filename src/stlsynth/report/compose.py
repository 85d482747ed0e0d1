"""``report.md`` of a run folder: its results read, its figures drawn, its sections
joined."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.data import OptimalSet, atomic_write_text
from stlsynth.report.animation import ANIMATION, animate_flights
from stlsynth.report.figures import plot_environment, plot_training, plot_trajectories
from stlsynth.report.reading import read_results
from stlsynth.report.sections import render_report
from stlsynth.rundir import RunDir

if TYPE_CHECKING:
    from stlsynth.config import ExperimentConfig
    from stlsynth.scenarios import Scenario

__all__ = ["draw_figures", "write_report"]


def _read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def draw_figures(
    config: ExperimentConfig, scenario: Scenario, run_dir: str | Path | RunDir
) -> None:
    """Draw the report's figures that the cluster stage has not: the environment, the test
    trajectories and the training curves, into ``run_dir``."""
    rundir = RunDir(run_dir)
    optimal = OptimalSet.load(rundir.optimal)
    plot_environment(scenario, optimal.params[0], rundir.figure("environment"))
    with np.load(rundir.rollouts) as data:
        arrays = {k: data[k] for k in data.files}
    plot_trajectories(scenario, arrays, rundir.figure("trajectories"), config.evaluate.cases)
    logs = {p.stem: _read_jsonl(p) for p in rundir.logs() if not p.stem.startswith("refine")}
    plot_training(logs, rundir.figure("training"))
    if rundir.flights.is_file():
        animate_flights(scenario, rundir.flights, rundir.path / ANIMATION)


def write_report(config: ExperimentConfig, run_dir: str | Path | RunDir) -> Path:
    """``report.md`` and its figures, from the results of every stage of ``run_dir``.

    Returns
    -------
    Path
        The report.
    """
    rundir = RunDir(run_dir)
    results = read_results(rundir, refine=config.refine.enabled)
    scenario = config.scenario.build()
    draw_figures(config, scenario, rundir)
    animation = ANIMATION if (rundir.path / ANIMATION).is_file() else None
    text = render_report(config, scenario, results, rundir.path.name, animation)
    atomic_write_text(rundir.report, text)
    return rundir.report
