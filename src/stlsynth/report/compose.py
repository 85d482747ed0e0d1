"""``report.md`` of a run folder: its results read, its figures drawn, its sections
joined."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from stlsynth.io import atomic_write_text
from stlsynth.report.animation import ANIMATION, animate_flights
from stlsynth.report.figures import plot_environment, plot_training, plot_trajectories
from stlsynth.report.reading import read_figure_inputs, read_results
from stlsynth.report.sections import render_report
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario

if TYPE_CHECKING:
    from stlsynth.config import ExperimentConfig
    from stlsynth.scenarios import Scenario

__all__ = ["draw_figures", "write_report"]


def draw_figures(
    config: ExperimentConfig, scenario: Scenario, run_dir: str | Path | RunDir
) -> None:
    """Draw the report's figures that the cluster stage has not: the environment, the test
    trajectories, the training curves and, when episodes were flown, their animation, into
    ``run_dir``.

    Every file they are drawn from is read and verified (:func:`read_figure_inputs`)
    before any figure is written.

    Raises
    ------
    StlsynthError
        One line naming the first of those files that is missing or not as recorded.
    """
    rundir = RunDir(run_dir)
    inputs = read_figure_inputs(rundir)
    plot_environment(scenario, inputs.environment, rundir.figure("environment"))
    cases = config.evaluate.cases
    plot_trajectories(scenario, inputs.rollouts, rundir.figure("trajectories"), cases)
    plot_training(inputs.logs, rundir.figure("training"))
    if inputs.flights is not None:
        animate_flights(scenario, inputs.flights, rundir.path / ANIMATION)


def write_report(config: ExperimentConfig, run_dir: str | Path | RunDir) -> Path:
    """``report.md`` and its figures, from the results of every stage of ``run_dir``.

    Every artifact read is verified against the SHA-256 recorded when it was written
    (:mod:`~stlsynth.report.reading`), all of them before any figure is drawn.

    Returns
    -------
    Path
        The report.

    Raises
    ------
    StlsynthError
        One line naming a result that is missing, malformed or not the one recorded.
    """
    rundir = RunDir(run_dir)
    results = read_results(rundir, refine=config.refine.enabled)
    scenario = build_scenario(config.scenario)
    draw_figures(config, scenario, rundir)
    animation = ANIMATION if (rundir.path / ANIMATION).is_file() else None
    text = render_report(config, scenario, results, rundir.path.name, animation)
    atomic_write_text(rundir.report, text)
    return rundir.report
