"""The report's tables (markdown) and the titles of the policies in them."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from types import MappingProxyType

import numpy as np

from stlsynth.evaluate import Metrics
from stlsynth.results import Case, CaseCosts, ClusterMetrics, SeedsResult

__all__ = [
    "LABELS",
    "join_counts",
    "markdown_table",
    "policy_label",
    "table_cases",
    "table_metrics",
    "table_per_cluster",
    "table_seeds",
    "table_vs_single",
]


LABELS = MappingProxyType(
    {
        "single": "single RNN",
        "clustered": "clustering-based RNN",
        "clustered_simulate": "clustering-based, simulate-select",
        "clustered_refined": "clustering-based, refined",
        "clustered_refined_simulate": "clustering-based, refined, simulate-select",
        "ensemble_simulate": "ensemble of single RNNs, simulate-select",
        "random_partition": "random partition",
        "random_partition_simulate": "random partition, simulate-select",
        "random_partition_refined": "random partition, refined",
        "conditioned": "mode-conditioned RNN",
        "conditioned_simulate": "mode-conditioned RNN, simulate-select over its modes",
    }
)
"""The report's column title of each policy name of ``evaluate.json``."""


_FLOWN = {
    "_flown": "step by step",
    "_backup": "step by step with backup",
    "_open_loop": "its undisturbed controls, open loop",
}


def policy_label(name: str) -> str:
    """The report's title of the policy ``name`` (the name itself when it has none); a
    flown row (``"<policy>_flown"``, ``"<policy>_backup"``) is its policy's title, flown."""
    for suffix, how in _FLOWN.items():
        if name.endswith(suffix) and name.removesuffix(suffix) in LABELS:
            return f"{LABELS[name.removesuffix(suffix)]}, {how}"
    return LABELS.get(name, name)


_METRIC_ROWS: tuple[tuple[str, Callable[[Metrics], str]], ...] = (
    (
        "accuracy (95% CI)",
        lambda m: f"{m.accuracy:.3f} [{m.accuracy_ci_low:.3f}, {m.accuracy_ci_high:.3f}]",
    ),
    ("mean robustness", lambda m: f"{m.mean_robustness:.3f}"),
    ("mean control loss", lambda m: f"{m.mean_control_cost:.2f}"),
    ("mean total loss", lambda m: f"{m.mean_total:.3f}"),
)
_DISTANCE_ROW: tuple[str, Callable[[Metrics], str]] = (
    "mean distance cost",
    lambda m: f"{m.mean_distance_cost:.1f}",
)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A markdown table.

    Parameters
    ----------
    header
        The column titles.
    rows
        The cells of each row, as many as ``header`` (each written with ``str``).
    """
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def table_metrics(metrics: Mapping[str, Metrics]) -> str:
    """Table V layout: one row per metric, one column per policy (markdown).

    Parameters
    ----------
    metrics
        Policy name to its metrics, in column order. The distance cost has a row where a
        policy's is a number (a scenario without one gives NaN throughout).
    """
    names = list(metrics)
    header = ["metric", *map(policy_label, names)]
    has_distance = any(not np.isnan(m.mean_distance_cost) for m in metrics.values())
    rows = _METRIC_ROWS + ((_DISTANCE_ROW,) if has_distance else ())
    return markdown_table(
        header, ([label, *(fmt(metrics[n]) for n in names)] for label, fmt in rows)
    )


def table_seeds(seeds: SeedsResult) -> str:
    """Each policy's accuracy and mean robustness over the repetitions of
    :func:`~stlsynth.stages.run_seeds`: mean, range and every seed's (markdown).

    Parameters
    ----------
    seeds
        The repetitions' figures.
    """
    n = len(seeds.train_seeds)
    header = [
        "policy",
        f"accuracy: mean of {n} seeds",
        "range",
        "each seed",
        "mean robustness: mean",
    ]
    rows = (
        [
            policy_label(name),
            f"{np.mean(acc):.3f}",
            f"[{min(acc):.3f}, {max(acc):.3f}]",
            " / ".join(f"{a:.3f}" for a in acc),
            f"{np.mean(seeds.mean_robustness[name]):.3f}",
        ]
        for name, acc in seeds.accuracy.items()
    )
    return markdown_table(header, rows)


def table_vs_single(vs_single: Mapping[str, Mapping[str, Metrics]]) -> str:
    """Each policy against the single RNN alone: control and total over the instances that
    both satisfy (the paper's pairwise definition), markdown.

    Parameters
    ----------
    vs_single
        Policy name to the metrics of ``"single"`` and of that policy, compared alone.
    """
    header = ["policy", "instances both satisfy", "control: single / policy"]
    rows = (
        [
            policy_label(name),
            pair[name].n_jointly_satisfied,
            f"{pair['single'].mean_control_cost:.2f} / {pair[name].mean_control_cost:.2f}",
            f"{pair['single'].mean_total:.3f} / {pair[name].mean_total:.3f}",
        ]
        for name, pair in vs_single.items()
    )
    return markdown_table([*header, "total: single / policy"], rows)


def _case_cell(costs: CaseCosts, distance: bool) -> str:
    cell = f"{costs.robustness:.3f} / {costs.control_cost:.1f} / {costs.total:.3f}"
    return cell + (f" / {costs.distance_cost:.1f}" if distance else "")


def table_cases(cases: Sequence[Case]) -> str:
    """Table VI: per-case robustness, control, total and distance cost (markdown).

    Parameters
    ----------
    cases
        The rows; the policies of the first are the columns. The distance cost is shown
        where one is a number (a scenario without one gives NaN throughout).
    """
    if not cases:
        return "(no cases)\n"
    names = list(cases[0].policies)
    distance = any(not np.isnan(k.distance_cost) for c in cases for k in c.policies.values())
    title = "rho / control / total" + (" / distance" if distance else "")
    header = ["case", "cluster", *(f"{policy_label(n)}: {title}" for n in names)]
    rows = (
        [c.case, c.cluster, *(_case_cell(c.policies[n], distance) for n in names)] for c in cases
    )
    return markdown_table(header, rows)


def table_per_cluster(per_cluster: Mapping[str, Mapping[str, ClusterMetrics]]) -> str:
    """Accuracy and mean robustness of every policy on the test instances of each cluster
    (the classifier's choice), markdown.

    Parameters
    ----------
    per_cluster
        1-based cluster number to policy name to the policy's metrics there.
    """
    if not per_cluster:
        return "(no clusters)\n"
    names = list(next(iter(per_cluster.values())))
    header = ["cluster", "test instances"]
    header += [f"{policy_label(n)}: accuracy / robustness" for n in names]
    rows = (
        [
            c,
            next(iter(row.values())).n,
            *(f"{row[n].accuracy:.3f} / {row[n].mean_robustness:.3f}" for n in names),
        ]
        for c, row in per_cluster.items()
    )
    return markdown_table(header, rows)


def join_counts(values: Iterable[int]) -> str:
    """Counts as the report writes them: ``"9, 5, 2"``."""
    return ", ".join(map(str, values))
