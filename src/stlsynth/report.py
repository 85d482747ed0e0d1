"""Figures (matplotlib, Agg backend, written to files) and tables of a run.

Nothing here prints or shows a window; every function writes a file and returns its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.data import OptimalSet, atomic_write_bytes

__all__ = [
    "plot_clusters",
    "plot_training",
    "plot_trajectories",
    "save_figure",
    "table_cases",
    "table_metrics",
    "table_vs_single",
    "write_report",
]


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
        The optimal set (``X`` (N, T+1, n_x), ``params`` (N, N_obs, 3)).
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
        for j, p in enumerate(picks):
            if j > 0:
                for cx, cy, r in np.asarray(optimal.params[p]).reshape(-1, 3):
                    ax.add_patch(plt.Circle((cx, cy), r, fill=False, ls="--", color="k"))
            x = optimal.X[p]
            ax.plot(x[:, i0], x[:, i1], color=colors(c % 10), lw=2.0, marker=".", ms=3)
        ax.set_title(f"cluster {c + 1}: {len(members)} trajectories")
    for j in range(k + 1, rows * cols):
        axes[j // cols, j % cols].axis("off")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectories(scenario: Any, evaluation: Any, path: str | Path, cases: int = 8) -> Path:
    """The paper's Fig. 8: switched (red) against single (black) trajectories on test cases.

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
    a.set_ylabel("fraction satisfied (training set, exact)")
    b.set_xlabel("epoch")
    b.set_ylabel("classifier accuracy")
    for ax in (a, b):
        if ax.lines:  # a run folder may lack a log (copied in by hand, say)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


_LABELS = {
    "single": "single RNN",
    "clustered": "clustering-based RNN",
    "clustered_simulate": "clustering-based, simulate-select",
    "clustered_refined": "clustering-based, refined",
    "clustered_refined_simulate": "clustering-based, refined, simulate-select",
}


def table_metrics(metrics: dict[str, dict]) -> str:
    """Table V layout: one row per metric, one column per policy (markdown)."""
    names = list(metrics)
    head = "| metric | " + " | ".join(_LABELS.get(n, n) for n in names) + " |\n"
    head += "|---" * (len(names) + 1) + "|\n"
    rows = [
        (
            "accuracy (95% CI)",
            lambda m: (
                f"{m['accuracy']:.3f} [{m['accuracy_ci_low']:.3f}, {m['accuracy_ci_high']:.3f}]"
            ),
        ),
        ("mean robustness", lambda m: f"{m['mean_robustness']:.3f}"),
        ("mean control loss", lambda m: f"{m['mean_control_cost']:.2f}"),
        ("mean total loss", lambda m: f"{m['mean_total']:.3f}"),
        ("mean distance cost", lambda m: f"{m['mean_distance_cost']:.1f}"),
    ]
    body = "".join(
        f"| {label} | " + " | ".join(fmt(metrics[n]) for n in names) + " |\n" for label, fmt in rows
    )
    return head + body


def table_vs_single(vs_single: dict[str, dict]) -> str:
    """Each policy against the single RNN alone: control and total over the instances that
    both satisfy (the paper's pairwise definition), markdown."""
    head = (
        "| policy | instances both satisfy | control: single / policy "
        "| total: single / policy |\n|---|---|---|---|\n"
    )
    body = ""
    for name, pair in vs_single.items():
        a, b = pair["single"], pair[name]
        body += (
            f"| {_LABELS.get(name, name)} | {b['n_jointly_satisfied']} "
            f"| {a['mean_control_cost']:.2f} / {b['mean_control_cost']:.2f} "
            f"| {a['mean_total']:.3f} / {b['mean_total']:.3f} |\n"
        )
    return head + body


def table_cases(cases: list[dict]) -> str:
    """Table VI: per-case robustness, control, total and distance cost (markdown)."""
    if not cases:
        return "(no cases)\n"
    names = [k for k in cases[0] if k not in ("case", "cluster")]
    head = (
        "| case | cluster | "
        + " | ".join(f"{_LABELS.get(n, n)}: rho / control / total / distance" for n in names)
        + " |\n"
        + "|---" * (len(names) + 2)
        + "|\n"
    )
    body = ""
    for c in cases:
        cells = [
            f"{c[n]['robustness']:.3f} / {c[n]['control_cost']:.1f} / {c[n]['total']:.3f} / "
            f"{c[n]['distance_cost']:.1f}"
            for n in names
        ]
        body += f"| {c['case']} | {c['cluster']} | " + " | ".join(cells) + " |\n"
    return head + body


def _read_jsonl(path: Path) -> list[dict]:
    import json

    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_report(config: Any, run_dir: Path) -> Path:
    """``report.md`` and its figures, from the artifacts of every stage of ``run_dir``."""
    import json

    from stlsynth.errors import StlsynthError

    needed = ["clusters.json", "classify.json", "train.json", "evaluate.json", "evaluate.npz"]
    missing = [n for n in needed if not (run_dir / n).is_file()]
    if missing:
        raise StlsynthError(f"{run_dir} lacks {', '.join(missing)}: run the earlier stages first")
    scenario = config.scenario.build()
    clusters = json.loads((run_dir / "clusters.json").read_text())
    classify = json.loads((run_dir / "classify.json").read_text())
    train = json.loads((run_dir / "train.json").read_text())
    evaluation = json.loads((run_dir / "evaluate.json").read_text())
    optimal = OptimalSet.load(run_dir / "optimal.npz")
    with np.load(run_dir / "evaluate.npz") as data:
        arrays = {k: data[k] for k in data.files}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4, 4))
    scenario.plot(ax, optimal.params[0])
    ax.legend(loc="upper right", fontsize=6)
    save_figure(fig, run_dir / "fig_environment.png")
    plot_trajectories(scenario, arrays, run_dir / "fig_trajectories.png", config.evaluate.cases)
    logs = {
        p.stem: _read_jsonl(p)
        for p in sorted((run_dir / "logs").glob("*.jsonl"))
        if not p.stem.startswith("refine")
    }
    plot_training(logs, run_dir / "fig_training.png")
    figures = [
        "fig_environment.png",
        "fig_clusters.png",
        "fig_trajectories.png",
        "fig_training.png",
    ]
    solve, tr = config.solve, config.train
    times = "| network | instances | epochs | training time (s) |\n|---|---|---|---|\n"
    times += (
        f"| classifier | {classify['n_labelled']} | {classify['epochs']} "
        f"| {classify['wall_time_s']:.1f} |\n"
    )
    clustered_total = 0.0
    # Clusters in order, then the baseline (the file lists them as they finished).
    order = sorted(train["controllers"], key=lambda n: (n == "single", len(n), n))
    for name, row in ((n, train["controllers"][n]) for n in order):
        label = f"{name} (fine-tuned from single)" if row.get("fine_tuned_from_single") else name
        times += (
            f"| {label} | {row['n_instances']} | {row['epochs']} | {row['train_time_s']:.1f} |\n"
        )
        if name != "single":
            clustered_total += row["train_time_s"]
    times += f"| all clustered controllers | {tr.n_train} | | {clustered_total:.1f} |\n"
    sat = float(optimal.satisfied.mean())
    vs_single = table_vs_single(evaluation.get("vs_single", {}))
    given = [(k, v) for k, v in config.scenario.options if k not in ("horizon", "gamma")]
    options = f", horizon T = {scenario.horizon}, gamma = {scenario.gamma}"
    options += "".join(f", {k} = {json.dumps(v)}" for k, v in given)
    proof = evaluation.get("proven_infeasible")
    bound = ""
    if proof is not None and proof["n_proven"] == 0:
        bound = f"None of the {evaluation['n_test']} test instances is proven infeasible.\n\n"
    elif proof is not None:
        among = ", ".join(
            f"{_LABELS.get(k, k)} {v:.3f}" for k, v in proof["accuracy_among_rest"].items()
        )
        bound = (
            f"{proof['n_proven']} of the {evaluation['n_test']} test instances are proven "
            "infeasible (every control sequence collides), so no policy can exceed an accuracy "
            f"of {proof['accuracy_upper_bound']:.3f}; accuracy among the other "
            f"{evaluation['n_test'] - proof['n_proven']}: {among}.\n\n"
        )
    refine = ""
    if (run_dir / "refine.json").is_file() and config.refine.enabled:
        ref = json.loads((run_dir / "refine.json").read_text())
        rows = "".join(
            f"| {r['round']} | {', '.join(map(str, r['label_counts']))} "
            f"| {r['best_satisfied']:.3f} |\n"
            for r in ref["rounds"]
        )
        final = (
            "the satisfying controller of lowest objective -robustness + gamma x control"
            if ref.get("label") == "objective"
            else "the most robust controller"
        )
        kept = ref.get("kept_round", len(ref["rounds"]) - 1)
        n_pool = evaluation.get("simulate_pools", {}).get("clustered_refined_simulate")
        pool = ""
        if evaluation.get("simulate_pool") == "rounds" and n_pool:
            pool = (
                '\nThe "clustering-based, refined, simulate-select" column picks from every '
                f"controller the stage went through ({n_pool}: the train stage's and every "
                'round\'s, `evaluate.simulate_pool = "rounds"`).'
            )
        refine = f"""## Refinement (beyond the paper)

Each of the {ref["n_instances"]} training instances is labelled with the cluster controller
of highest exact robustness on it; each controller is fine-tuned on its instances
({config.refine.epochs} epochs per round); a classifier learns the final labels
({final}: {", ".join(map(str, ref.get("final_label_counts", [])))} instances per
controller). The policy keeps the controllers after round {kept} (`refine.keep =
"{config.refine.keep}"`). The "clustering-based, refined" column above is this policy.{pool}

| round | instances per controller | best controller satisfies |
|---|---|---|
{rows}
Refined classifier: held out {ref["classifier_val_accuracy"]:.3f}, training
{ref["classifier_train_accuracy"]:.3f}; its choice satisfies {ref["switching_satisfied"]:.3f} of
the training instances. Training time: {ref.get("controllers_train_time_s", 0):.0f} s for the
controllers of all rounds, {ref.get("classifier_train_time_s", 0):.0f} s for the classifier.

"""
    text = f"""# stlsynth report: {run_dir.name}

Generated by `stlsynth report` from the artifacts of this run folder; every number below is
read from them.

## Scenario and configuration

- scenario `{config.scenario.name}`{options}
- specification: `{scenario.spec_text()}`
- optimal trajectories: {len(optimal)} instances solved with `{solve.solver}`,
  {sat:.1%} satisfied (exact robustness > 0)
- clustering: `{clusters["criterion"]}` on `{clusters["features"]}` features
- training: N_train = {tr.n_train}, {tr.epochs} epochs, batch {tr.batch_size}, lr {tr.lr},
  {tr.cell.upper()} of {tr.hidden}
- evaluation: N_test = {evaluation["n_test"]} instances from seeds never used in training

## Clusters

{clusters["n_clusters"]} clusters, sizes {", ".join(map(str, clusters["sizes"]))}.
Classifier accuracy: held out {classify["val_accuracy"]:.3f}, training
{classify["train_accuracy"]:.3f}.
Training instances per cluster (Algorithm 3): {", ".join(map(str, train["cluster_sizes"]))}.

![optimal trajectories by cluster](fig_clusters.png)

## Single vs clustering-based controllers (the paper's Table V)

The control loss is averaged over the {evaluation["metrics"]["single"]["n_jointly_satisfied"]} test
instances that every policy satisfies; total = -robustness + gamma x control.

{table_metrics(evaluation["metrics"])}
{bound}Each policy against the single RNN alone (control over the instances both satisfy):

{vs_single}
![switched (red) and single (black) trajectories](fig_trajectories.png)

## Per case (the paper's Table VI)

{table_cases(evaluation["cases"])}
{refine}## Training time (the paper's Table IV)

{times}
![training curves](fig_training.png)

## Figures

""" + "".join(f"- [{f}]({f})\n" for f in figures)
    out = run_dir / "report.md"
    from stlsynth.data import atomic_write_text

    atomic_write_text(out, text)
    return out
