"""The report of a run: figures (:mod:`~stlsynth.report.figures`), tables
(:mod:`~stlsynth.report.tables`), the sections of ``report.md``
(:mod:`~stlsynth.report.sections`), the animation of flown episodes
(:mod:`~stlsynth.report.animation`), what is read from the run folder, every file verified
against the SHA-256 recorded when it was written (:mod:`~stlsynth.report.reading`), and
:func:`write_report`, which puts them together (:mod:`~stlsynth.report.compose`).

Nothing here prints or shows a window; every plotting function writes a file and returns
its path.
"""

from __future__ import annotations

from stlsynth.report.animation import ANIMATION, animate_flights
from stlsynth.report.compose import draw_figures, write_report
from stlsynth.report.figures import (
    FIGURES,
    figure_link,
    plot_clusters,
    plot_environment,
    plot_training,
    plot_trajectories,
    save_figure,
)
from stlsynth.report.reading import (
    FigureInputs,
    RunResults,
    read_figure_inputs,
    read_log,
    read_optimal,
    read_results,
)
from stlsynth.report.sections import (
    render_cases,
    render_classifier,
    render_clustering,
    render_configuration,
    render_figures,
    render_flown,
    render_header,
    render_per_cluster,
    render_proven_infeasible,
    render_refinement,
    render_report,
    render_split,
    render_table_v,
    render_training,
    render_vs_single,
    rounds_pool,
)
from stlsynth.report.tables import (
    LABELS,
    policy_label,
    table_cases,
    table_metrics,
    table_per_cluster,
    table_seeds,
    table_vs_single,
)

__all__ = [
    "ANIMATION",
    "FIGURES",
    "LABELS",
    "FigureInputs",
    "RunResults",
    "animate_flights",
    "draw_figures",
    "figure_link",
    "plot_clusters",
    "plot_environment",
    "plot_training",
    "plot_trajectories",
    "policy_label",
    "read_figure_inputs",
    "read_log",
    "read_optimal",
    "read_results",
    "render_cases",
    "render_classifier",
    "render_clustering",
    "render_configuration",
    "render_figures",
    "render_flown",
    "render_header",
    "render_per_cluster",
    "render_proven_infeasible",
    "render_refinement",
    "render_report",
    "render_split",
    "render_table_v",
    "render_training",
    "render_vs_single",
    "rounds_pool",
    "save_figure",
    "table_cases",
    "table_metrics",
    "table_per_cluster",
    "table_seeds",
    "table_vs_single",
    "write_report",
]
