"""The report of a run: figures (matplotlib, Agg backend, written to files), tables, and
``report.md`` composed of one renderer per section.

Each ``render_*`` function takes one stage's result (:mod:`stlsynth.results`), and the
configuration where it needs it, and returns the markdown of its section;
:func:`write_report` reads the results of a run folder, draws the figures and joins the
sections. Nothing here prints or shows a window; every plotting function writes a file
and returns its path.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from stlsynth.config import config_to_dict
from stlsynth.data import OptimalSet, atomic_write_bytes, atomic_write_text
from stlsynth.errors import StlsynthError
from stlsynth.evaluate import Metrics
from stlsynth.results import (
    Case,
    CaseCosts,
    ClassifyResult,
    ClusterMetrics,
    ClusterResult,
    EvaluateResult,
    Flown,
    RefineResult,
    SeedsResult,
    SolveSummary,
    TrainResult,
)
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario

if TYPE_CHECKING:
    from stlsynth.config import ExperimentConfig, RefineConfig
    from stlsynth.scenarios import Scenario

__all__ = [
    "FIGURES",
    "LABELS",
    "RunResults",
    "draw_figures",
    "figure_link",
    "plot_clusters",
    "plot_environment",
    "plot_training",
    "plot_trajectories",
    "policy_label",
    "read_results",
    "render_cases",
    "render_classifier",
    "render_clustering",
    "render_configuration",
    "render_figures",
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

R = TypeVar("R", ClusterResult, ClassifyResult, TrainResult, RefineResult, EvaluateResult)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a matplotlib figure to ``path`` (PNG by suffix) atomically and close it."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=130, bbox_inches="tight")
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_clusters(
    scenario: Any,
    optimal: OptimalSet,
    labels: np.ndarray,
    path: str | Path,
    examples: int = 2,
    seed: int = 0,
) -> Path:
    """The paper's Fig. 5: optimal trajectories coloured by cluster, on the environment.

    The first panel overlays every trajectory; then one panel per cluster shows its
    trajectories faintly and ``examples`` of them with their own obstacles.

    Parameters
    ----------
    scenario
        Provides ``plot(ax, params)`` and ``system.position_dims``.
    optimal
        The optimal set (``X`` (N, T+1, n_x), ``params`` (N, N_rows, width)).
    labels
        Cluster of each trajectory, (N,).
    path
        Output file (``.png``).
    """
    plt = _pyplot()
    k = int(labels.max()) + 1 if len(labels) else 0
    cols = min(k + 1, 4)
    rows = -(-(k + 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.4 * rows), squeeze=False)
    colors = plt.get_cmap("tab10")
    i0, i1 = scenario.system.position_dims
    rng = np.random.default_rng(seed)
    ax = axes[0, 0]
    scenario.plot(ax)
    for c in range(k):
        for x in optimal.X[labels == c]:
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=0.5, alpha=0.35)
    ax.set_title(f"all {len(labels)} optimal trajectories")
    for c in range(k):
        ax = axes[(c + 1) // cols, (c + 1) % cols]
        members = np.nonzero(labels == c)[0]
        picks = rng.choice(members, size=min(examples, len(members)), replace=False)
        scenario.plot(ax, optimal.params[picks[0]] if len(picks) else None)
        for x in optimal.X[members]:
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=0.4, alpha=0.2)
        for p in picks:
            x = optimal.X[p]
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=2.0, marker=".", ms=3)
        ax.set_title(f"cluster {c + 1}: {len(members)} trajectories")
    for j in range(k + 1, rows * cols):
        axes[j // cols, j % cols].axis("off")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectories(scenario: Any, evaluation: Any, path: str | Path, cases: int = 8) -> Path:
    """The paper's Fig. 8: clustering-based (red) against single (black) trajectories on test
    cases.

    ``evaluation`` is the loaded ``evaluate.npz`` (keys ``params``, ``single.X``,
    ``clustered.X``, ``clustered.cluster``).
    """
    plt = _pyplot()
    n = min(cases, len(evaluation["params"]))
    cols = min(n, 4)
    rows = max(1, -(-n // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.4 * rows), squeeze=False)
    i0, i1 = scenario.system.position_dims
    for i in range(n):
        ax = axes[i // cols, i % cols]
        scenario.plot(ax, evaluation["params"][i])
        for key, color, label in (("single.X", "k", "single"), ("clustered.X", "r", "clustered")):
            x = evaluation[key][i]
            ax.plot(x[:, i0], x[:, i1], color=color, lw=1.8, marker=".", ms=3, label=label)
        ax.set_title(f"case {i + 1} (cluster {int(evaluation['clustered.cluster'][i]) + 1})")
    for j in range(n, rows * cols):
        axes[j // cols, j % cols].axis("off")
    axes[0, 0].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_training(logs: dict[str, list[dict]], path: str | Path) -> Path:
    """Training curves: fraction satisfied of every controller, the classifier's accuracy."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, rows in logs.items():
        epochs = [r["epoch"] for r in rows]
        if name == "classifier":
            b.plot(epochs, [r["val_accuracy"] for r in rows], label="held out")
            b.plot(epochs, [r["train_accuracy"] for r in rows], label="training")
        else:
            a.plot(
                epochs,
                [r["satisfied"] for r in rows],
                label=name,
                color="k" if name == "single" else None,
            )
    a.set_xlabel("epoch")
    a.set_ylabel("fraction satisfied (training sample, exact)")
    b.set_xlabel("epoch")
    b.set_ylabel("classifier accuracy")
    for ax in (a, b):
        if ax.lines:  # a run folder may lack a log (copied in by hand, say)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_environment(scenario: Scenario, params: np.ndarray, path: str | Path) -> Path:
    """The environment of one instance (obstacles, transit and goal regions).

    Parameters
    ----------
    scenario
        Provides ``plot(ax, params)``.
    params
        The instance's parameters, (N_rows, width).
    path
        Output file (``.png``).
    """
    fig, ax = _pyplot().subplots(figsize=(4, 4))
    scenario.plot(ax, params)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=6)
    return save_figure(fig, path)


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
    ("mean distance cost", lambda m: f"{m.mean_distance_cost:.1f}"),
)


def _table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def table_metrics(metrics: Mapping[str, Metrics]) -> str:
    """Table V layout: one row per metric, one column per policy (markdown).

    Parameters
    ----------
    metrics
        Policy name to its metrics, in column order.
    """
    names = list(metrics)
    header = ["metric", *map(policy_label, names)]
    return _table(
        header, ([label, *(fmt(metrics[n]) for n in names)] for label, fmt in _METRIC_ROWS)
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
    return _table(header, rows)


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
    return _table([*header, "total: single / policy"], rows)


def _case_cell(costs: CaseCosts) -> str:
    return (
        f"{costs.robustness:.3f} / {costs.control_cost:.1f} / {costs.total:.3f} / "
        f"{costs.distance_cost:.1f}"
    )


def table_cases(cases: Sequence[Case]) -> str:
    """Table VI: per-case robustness, control, total and distance cost (markdown).

    Parameters
    ----------
    cases
        The rows; the policies of the first are the columns.
    """
    if not cases:
        return "(no cases)\n"
    names = list(cases[0].policies)
    header = ["case", "cluster"]
    header += [f"{policy_label(n)}: rho / control / total / distance" for n in names]
    rows = ([c.case, c.cluster, *(_case_cell(c.policies[n]) for n in names)] for c in cases)
    return _table(header, rows)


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
    return _table(header, rows)


def _counts(values: Iterable[int]) -> str:
    return ", ".join(map(str, values))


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


def figure_link(name: str) -> str:
    """The report's link to the figure ``name`` (see :meth:`~stlsynth.rundir.RunDir.figure`):
    its path relative to the run folder, where ``report.md`` lies."""
    rundir = RunDir(".")
    return rundir.figure(name).relative_to(rundir.path).as_posix()


def render_header(title: str) -> str:
    """The report's title and what it is made from (markdown)."""
    return (
        f"# stlsynth report: {title}\n\n"
        "Generated by stlsynth from the artifacts of this run folder; every number below is\n"
        "read from them.\n\n"
    )


def _criterion(config: ExperimentConfig) -> str:
    """How the cluster stage chose its clusters: the X-means criterion, or the signatures'
    smallest share."""
    cfg = config.cluster
    return f"min_share {cfg.min_share:g}" if cfg.features == "signature" else cfg.criterion


def render_configuration(config: ExperimentConfig, scenario: Scenario, solve: SolveSummary) -> str:
    """The scenario, the specification and each stage's main options (markdown)."""
    plain = config_to_dict(config)["scenario"]
    skip = ("name", "horizon", "gamma", "specification")
    given = [(k, v) for k, v in plain.items() if k not in skip]
    options = f", horizon T = {scenario.horizon}, gamma = {scenario.gamma}"
    options += "".join(f", {k} = {json.dumps(v)}" for k, v in given)
    ctl = config.train.controller
    return f"""## Scenario and configuration

- scenario `{config.scenario.name}`{options}
- specification: `{scenario.spec_text()}`
- optimal trajectories: {solve.n_instances} instances solved with `{config.solve.solver}`,
  {solve.satisfied_fraction:.1%} satisfied (exact robustness > 0)
- clustering: `{_criterion(config)}` on `{config.cluster.features}` features
- training: N_train = {config.train.n_train}, {ctl.epochs} epochs, batch {ctl.batch_size}, \
lr {ctl.lr},
  {ctl.cell.upper()} of {ctl.hidden}
- evaluation: N_test = {config.evaluate.n_test} instances from seeds never used in training

"""


def render_clustering(clusters: ClusterResult) -> str:
    """The clusters of the optimal trajectories (Algorithm 1), markdown."""
    return f"## Clusters\n\n{clusters.n_clusters} clusters, sizes {_counts(clusters.sizes)}.\n"


def render_classifier(classify: ClassifyResult) -> str:
    """The classifier's accuracy (Algorithm 2), markdown."""
    return (
        f"Classifier accuracy: held out {classify.val_accuracy:.3f}, training\n"
        f"{classify.train_accuracy:.3f}.\n"
    )


def render_split(train: TrainResult) -> str:
    """How the classifier splits the training instances (Algorithm 3), markdown."""
    return (
        f"Training instances per cluster (Algorithm 3): {_counts(train.cluster_sizes)}.\n\n"
        f"![optimal trajectories by cluster]({figure_link('clusters')})\n\n"
    )


def render_table_v(evaluation: EvaluateResult) -> str:
    """The paper's Table V: every policy's metrics on the test instances (markdown)."""
    n_joint = evaluation.metrics["single"].n_jointly_satisfied
    return f"""## Single vs clustering-based controllers (the paper's Table V)

The control loss is averaged over the {n_joint} test
instances that every policy satisfies; total = -robustness + gamma x control.

{table_metrics(evaluation.metrics)}
"""


def render_proven_infeasible(evaluation: EvaluateResult) -> str:
    """The test instances no policy can satisfy, and the accuracy bound they give."""
    proof, n = evaluation.proven_infeasible, evaluation.n_test
    if proof is None:
        return ""
    if proof.n_proven == 0:
        return f"None of the {n} test instances is proven infeasible.\n\n"
    among = ", ".join(f"{policy_label(k)} {v:.3f}" for k, v in proof.accuracy_among_rest.items())
    return (
        f"{proof.n_proven} of the {n} test instances are proven infeasible (every control "
        "sequence collides), so no policy can exceed an accuracy of "
        f"{proof.accuracy_upper_bound:.3f}; accuracy among the other {n - proof.n_proven}: "
        f"{among}.\n\n"
    )


def render_vs_single(evaluation: EvaluateResult) -> str:
    """Each policy against the single RNN alone, and the test trajectories (markdown)."""
    return (
        "Each policy against the single RNN alone (control over the instances both satisfy):\n\n"
        f"{table_vs_single(evaluation.vs_single)}\n"
        "![clustering-based (red) and single (black) trajectories]"
        f"({figure_link('trajectories')})\n\n"
    )


def render_cases(evaluation: EvaluateResult) -> str:
    """The paper's Table VI: every policy on the first test cases (markdown)."""
    return f"## Per case (the paper's Table VI)\n\n{table_cases(evaluation.cases)}\n"


def render_per_cluster(evaluation: EvaluateResult) -> str:
    """Every policy on the test instances of each cluster the classifier picks (markdown)."""
    return (
        "## Per cluster\n\nThe test instances grouped by the cluster the classifier picks "
        f"for them.\n\n{table_per_cluster(evaluation.per_cluster)}\n"
    )


def render_flown(evaluation: EvaluateResult, animation: str | None = None) -> str:
    """The policies flown step by step, with and without the backup (markdown); with the
    file name of :func:`animate_flights`'s animation, a link to it."""
    flown = evaluation.flown
    if flown is None:
        return ""
    movie = (
        f"![episodes flown step by step, with the live robustness interval]({animation})\n\n"
        if animation
        else ""
    )
    world = _flown_world(flown)
    rows = (
        [
            policy_label(name),
            f"{flown.accuracy_feasible[name]:.3f}" if flown.accuracy_feasible else "-",
            f"{flown.switches_per_episode[name]:.2f}",
            str(flown.worse_with_backup[name]) if name in flown.worse_with_backup else "-",
            f"{1e3 * flown.median_step_s[name]:.2f}",
            f"{1e3 * flown.worst_step_s[name]:.2f}",
        ]
        for name in flown.metrics
    )
    header = [
        "flown",
        "accuracy, not proven infeasible",
        "switches per episode",
        "episodes worse with the backup",
        "median ms per step",
        "worst ms per step",
    ]
    return (
        f"## Step by step, with a monitor and a backup\n\nThe first {flown.n} test instances "
        f"flown one control at a time through the runtime, {world}; `_backup` rows switch "
        "controller (or solve the rest of the horizon) when the model predicts a "
        "violation, `_open_loop` rows replay the controls the policy gives in the "
        "undisturbed world.\n\n"
        f"{table_metrics(flown.metrics)}\n{_table(header, rows)}\n{movie}"
    )


def _flown_world(flown: Flown) -> str:
    """The world the episodes were flown in, in words."""
    parts = []
    if flown.noise_std:
        parts.append(f"process noise of standard deviation {list(flown.noise_std)}")
    if flown.control_noise:
        parts.append(f"actuator noise of {flown.control_noise:g} of the control range")
    if flown.moving_speed:
        parts.append(f"obstacles moving {flown.moving_speed} per step")
    return "under " + " and ".join(parts) if parts else "on the exact model"


def rounds_pool(evaluation: EvaluateResult) -> int | None:
    """How many controllers the refined simulate-select policy picks from, when it picks
    from every one the refine stage went through (``evaluate.simulate_pool = "rounds"``);
    None otherwise."""
    n_pool = evaluation.simulate_pools.get("clustered_refined_simulate")
    return n_pool if evaluation.simulate_pool == "rounds" and n_pool else None


def render_refinement(
    refine: RefineResult, config: RefineConfig, pool_size: int | None = None
) -> str:
    """The refinement rounds, the kept round and the refined classifier (markdown).

    Parameters
    ----------
    refine
        The refine stage's result.
    config
        The refine section of the configuration.
    pool_size
        See :func:`rounds_pool`: with a number, a sentence says what the refined
        simulate-select policy picks from.
    """
    pool = ""
    if pool_size is not None:
        pool = (
            f'\nThe "{policy_label("clustered_refined_simulate")}" column picks from every '
            f"controller the stage went through ({pool_size}: the train stage's and every "
            'round\'s, `evaluate.simulate_pool = "rounds"`).'
        )
    final = (
        "the satisfying controller of lowest objective -robustness + gamma x control"
        if refine.label == "objective"
        else "the most robust controller"
    )
    rows = [[r.round, _counts(r.label_counts), f"{r.best_satisfied:.3f}"] for r in refine.rounds]
    table = _table(["round", "instances per controller", "best controller satisfies"], rows)
    return f"""## Refinement (beyond the paper)

Each of the {refine.n_instances} training instances is labelled with the cluster controller
of highest exact robustness on it; each controller is fine-tuned on its instances
({config.epochs} epochs per round); a classifier learns the final labels
({final}: {_counts(refine.final_label_counts)} instances per
controller). The policy keeps the controllers after round {refine.kept_round} (`refine.keep =
"{config.keep}"`). The "{policy_label("clustered_refined")}" column above is this policy.{pool}

{table}
Refined classifier: held out {refine.classifier_val_accuracy:.3f}, training
{refine.classifier_train_accuracy:.3f}; its choice satisfies {refine.clustered_satisfied:.3f} of
the training instances. Training time: {refine.controllers_train_time_s:.0f} s for the
controllers of all rounds, {refine.classifier_train_time_s:.0f} s for the classifier.

"""


def _controller_order(name: str) -> tuple[int, int, str]:
    """Clusters in order, then the baseline, then the mode-conditioned controller
    (``train.json`` lists them as they finished)."""
    rank = {"single": 1, "conditioned": 2}.get(name, 0)
    return (rank, len(name), name)


def render_training(train: TrainResult, classify: ClassifyResult, n_train: int) -> str:
    """The paper's Table IV: every network's instances, epochs and training time.

    ``n_train`` is the number of training instances the clustered controllers share.
    """
    rows = [["classifier", classify.n_labelled, classify.epochs, f"{classify.wall_time_s:.1f}"]]
    for name in sorted(train.controllers, key=_controller_order):
        row = train.controllers[name]
        label = f"{name} (fine-tuned from single)" if row.fine_tuned_from_single else name
        rows.append([label, row.n_instances, row.epochs, f"{row.train_time_s:.1f}"])
    clustered = sum(
        r.train_time_s for n, r in train.controllers.items() if n.startswith("cluster-")
    )
    rows.append(["all clustered controllers", n_train, "", f"{clustered:.1f}"])
    table = _table(["network", "instances", "epochs", "training time (s)"], rows)
    devices = sorted(
        {
            row.device + (" (compiled rollouts)" if row.compiled else "")
            for row in train.controllers.values()
        }
    )
    return (
        f"## Training time (the paper's Table IV)\n\n{table}\n"
        f"Controllers trained on: {', '.join(devices)}.\n\n"
        f"![training curves]({figure_link('training')})\n\n"
    )


FIGURES = ("environment", "clusters", "trajectories", "training")
"""The figures of a report (names of :meth:`~stlsynth.rundir.RunDir.figure`), in the order
it lists them."""


def render_figures(figures: Sequence[str] = FIGURES) -> str:
    """The list of the report's figures, ``figures`` their names (markdown)."""
    links = map(figure_link, figures)
    return "## Figures\n\n" + "".join(f"- [{link}]({link})\n" for link in links)


def render_report(
    config: ExperimentConfig,
    scenario: Scenario,
    results: RunResults,
    title: str,
    animation: str | None = None,
) -> str:
    """The whole report (markdown): every section, in order (``animation``: the file name of
    the flown episodes' animation, if drawn)."""
    ev = results.evaluation
    parts = [
        render_header(title),
        render_configuration(config, scenario, results.solve),
        render_clustering(results.clusters),
        render_classifier(results.classify),
        render_split(results.train),
        render_table_v(ev),
        render_proven_infeasible(ev),
        render_vs_single(ev),
        render_cases(ev),
        render_per_cluster(ev),
        render_flown(ev, animation),
    ]
    if results.refine is not None:
        parts.append(render_refinement(results.refine, config.refine, rounds_pool(ev)))
    parts.append(render_training(results.train, results.classify, config.train.n_train))
    parts.append(render_figures())
    return "".join(parts)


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


ANIMATION = "fig_episodes.gif"
"""The report's animation of flown episodes (when the evaluation flies any)."""


def _flight_to_show(arrays: dict[str, np.ndarray]) -> str:
    """The flown policy the animation shows: the refined one with the backup if flown,
    else the best-placed of the others."""
    names = [k.removesuffix(".X") for k in arrays if k.endswith(".X")]
    for want in ("clustered_refined_backup", "clustered_backup", "clustered_refined_flown"):
        if want in names:
            return want
    return names[0]


def animate_flights(scenario: Scenario, path: Path, out: Path, episodes: int = 3) -> Path:
    """A GIF of a few flown episodes, one row each: the robot in its environment (a star
    where the backup switched controller) beside the monitor's robustness interval so far
    (an infinite bound drawn at the edge of the axes).

    Parameters
    ----------
    scenario
        Draws the environment (:meth:`~stlsynth.scenarios.Scenario.plot`).
    path
        The evaluation's ``flown.npz``.
    out
        The GIF to write (replaced whole).
    episodes
        How many of the first flown episodes.
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    name = _flight_to_show(arrays)
    X, bounds = arrays[f"{name}.X"], arrays[f"{name}.intervals"]
    switched = arrays[f"{name}.switched"]
    n, T = min(episodes, len(X)), X.shape[1] - 1
    fig, axes = plt.subplots(n, 2, figsize=(8, 3.2 * n), squeeze=False)
    i0, i1 = scenario.system.position_dims[:2]
    rows = [_flight_axes(scenario, axes[e], arrays["params"][e], bounds[e], T) for e in range(n)]
    for e in range(n):
        axes[e][0].set_title(f"{policy_label(name)}, episode {e + 1}", fontsize=8)

    def frame(k: int) -> list:
        for e, (line, dot, stars, lo_line, hi_line, ylim) in enumerate(rows):
            line.set_data(X[e, : k + 1, i0], X[e, : k + 1, i1])
            dot.set_data([X[e, k, i0]], [X[e, k, i1]])
            where = np.nonzero(switched[e, :k])[0]
            stars.set_data(X[e, where, i0], X[e, where, i1])
            steps = np.arange(k + 1)
            lo_line.set_data(steps, np.clip(bounds[e, : k + 1, 0], *ylim))
            hi_line.set_data(steps, np.clip(bounds[e, : k + 1, 1], *ylim))
        return [a for row in rows for a in row[:5]]

    movie = FuncAnimation(fig, frame, frames=T + 1, blit=False)
    tmp = out.with_suffix(".tmp.gif")
    movie.save(tmp, writer=PillowWriter(fps=4))
    plt.close(fig)
    tmp.replace(out)
    return out


def _flight_axes(scenario: Scenario, axes: Any, params: np.ndarray, bounds: np.ndarray, T: int):
    """One row of :func:`animate_flights`: the environment and the interval's axes, their
    (empty) lines, and the interval axes' limits."""
    left, right = axes
    scenario.plot(left, params)
    line = left.plot([], [], "-", color="tab:red")[0]
    dot = left.plot([], [], "o", color="tab:red")[0]
    stars = left.plot([], [], "*", color="black", markersize=10, linestyle="")[0]
    values = bounds[np.isfinite(bounds)]
    low, high = (values.min(), values.max()) if values.size else (-1.0, 1.0)
    pad = 0.1 * max(high - low, 1.0)
    ylim = (low - pad, high + pad)
    right.set_xlim(0, T)
    right.set_ylim(*ylim)
    right.axhline(0.0, color="gray", linewidth=0.8)
    right.set_xlabel("step")
    right.set_ylabel("robustness interval")
    lo_line = right.plot([], [], color="tab:blue", label="lower bound")[0]
    hi_line = right.plot([], [], color="tab:orange", label="upper bound")[0]
    right.legend(fontsize=7, loc="lower right")
    return line, dot, stars, lo_line, hi_line, ylim


def write_report(config: ExperimentConfig, run_dir: str | Path | RunDir) -> Path:
    """``report.md`` and its figures, from the results of every stage of ``run_dir``.

    Returns
    -------
    Path
        The report.
    """
    rundir = RunDir(run_dir)
    results = read_results(rundir, refine=config.refine.enabled)
    scenario = build_scenario(config.scenario)
    draw_figures(config, scenario, rundir)
    animation = ANIMATION if (rundir.path / ANIMATION).is_file() else None
    text = render_report(config, scenario, results, rundir.path.name, animation)
    atomic_write_text(rundir.report, text)
    return rundir.report
