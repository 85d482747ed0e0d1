"""The ``stlsynth`` command line.

Errors caused by the user's input (:class:`~stlsynth.errors.StlsynthError`, a missing or
unreadable file, a bad option) are printed as one line on stderr, and the exit status is 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stlsynth.errors import SignalError, StlsynthError

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def load_signal(path: str | Path) -> np.ndarray:
    """Read a signal file; kept here for compatibility, see :func:`stlsynth.signals.load_signal`.

    Returns
    -------
    numpy.ndarray
        Shape (B, T+1, n), float64, every value finite.
    """
    from stlsynth.signals import load_signal as load

    return load(path)


def _json_row(index: int, rho: float, satisfied: bool) -> str:
    """One strict-JSON line of ``check-spec --json``: a non-finite robustness is null, as text."""
    row: dict[str, object] = {"signal": index, "robustness": rho, "satisfied": satisfied}
    if not np.isfinite(rho):
        row["robustness"] = None
        row["robustness_text"] = "nan" if np.isnan(rho) else ("inf" if rho > 0 else "-inf")
    return json.dumps(row, allow_nan=False)


def _check_spec(args: argparse.Namespace) -> int:
    from stlsynth.stl import Exact, Smooth, parse, robustness

    phi = parse(args.formula)
    signal = load_signal(args.signal)
    semantics = Exact() if args.temperature is None else Smooth(args.temperature)
    rho = robustness(phi, signal, semantics).numpy()
    exact = rho if args.temperature is None else robustness(phi, signal).numpy()
    sat = exact > 0
    if args.json:
        for i, (r, s) in enumerate(zip(rho.tolist(), sat.tolist())):
            print(_json_row(i, r, s))
    else:
        label = (
            "robustness"
            if args.temperature is None
            else f"smooth robustness (k={args.temperature})"
        )
        print(f"formula: {phi}")
        for i, (r, s) in enumerate(zip(rho.tolist(), sat.tolist())):
            print(f"signal {i}: {label} = {r:.6g}, {'satisfied' if s else 'violated'}")
        if len(sat) > 1:
            print(f"satisfied: {int(sat.sum())} of {len(sat)}")
    return 0


def _solve(args: argparse.Namespace) -> int:
    import numpy as np

    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import config_from_dict, read_config_dict
    from stlsynth.pipeline import solve_stage
    from stlsynth.progress import TqdmProgress

    data = read_config_dict(resolve_config(args.config))
    solve = dict(data.get("solve", {}))
    for key in ("n", "solver", "executor", "workers", "ray_address"):
        value = getattr(args, key)
        if value is not None:
            solve[key] = value
    data["solve"] = solve
    config = config_from_dict(data)
    bar = TqdmProgress("solve", unit="solved")
    try:
        result = solve_stage(config, args.out, force=args.force, progress=bar)
    finally:
        bar.close()
    sat = result.satisfied
    print(
        f"solved {len(result)} instances with {config.solve.solver}: "
        f"{sat.mean():.1%} satisfied, median robustness {np.median(result.robustness):.3f}, "
        f"median control cost {np.median(result.control_cost):.2f}, "
        f"median objective {np.median(result.objective):.3f}, "
        f"{int(result.failed.sum())} failed"
    )
    print(f"wrote {Path(args.out) / 'optimal.npz'}")
    return 0


def _run_config(args: argparse.Namespace) -> object:
    """The configuration of a run folder: ``--config`` if given, else its config.toml."""
    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import load_config

    path = resolve_config(args.config) if args.config else Path(args.run) / "config.toml"
    if not args.config and not path.is_file():
        raise SignalError(f"{path} does not exist: run 'stlsynth solve --out {args.run}' first")
    return load_config(path)


def _cluster(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import cluster_stage
    from stlsynth.results import ClusterResult

    summary = cluster_stage(_run_config(args), args.run, force=args.force)
    result = ClusterResult.from_json(summary)
    print(
        f"{result.n_clusters} clusters of {result.n_trajectories} optimal trajectories "
        f"(sizes {', '.join(map(str, result.sizes))}; {result.criterion} on {result.features})"
    )
    print(f"wrote {Path(args.run) / 'clusters.npz'} and {Path(args.run) / 'fig_clusters.png'}")
    return 0


def _classify(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import classify_stage
    from stlsynth.progress import TqdmProgress
    from stlsynth.results import ClassifyResult

    bar = TqdmProgress("classifier", unit="epoch")
    try:
        summary = classify_stage(_run_config(args), args.run, force=args.force, progress=bar)
    finally:
        bar.close()
    result = ClassifyResult.from_json(summary)
    print(
        f"classifier: {result.n_classes} clusters, held-out accuracy "
        f"{result.val_accuracy:.3f} after {result.epochs} epochs"
    )
    print(f"wrote {Path(args.run) / 'models' / 'classifier.safetensors'}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import train_stage
    from stlsynth.progress import TqdmProgress
    from stlsynth.results import TrainResult

    summary = train_stage(
        _run_config(args),
        args.run,
        controllers=args.controllers,
        force=args.force,
        progress_factory=lambda name: TqdmProgress(name, unit="epoch"),
    )
    result = TrainResult.from_json(summary)
    print(f"instances per cluster (Algorithm 3): {list(result.cluster_sizes)}")
    for name, row in result.controllers.items():
        print(
            f"{name}: {row.n_instances} instances, {row.epochs} epochs, "
            f"{row.train_time_s:.1f} s, satisfied {row.final_satisfied:.3f} (training set)"
        )
    return 0


def _refine(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import refine_stage
    from stlsynth.progress import TqdmProgress
    from stlsynth.results import RefineResult

    config = _run_config(args)
    if not config.refine.enabled:
        print("refine.enabled is false in this configuration: nothing to do")
        return 0
    summary = refine_stage(
        config,
        args.run,
        force=args.force,
        progress_factory=lambda name: TqdmProgress(name, unit="epoch"),
    )
    result = RefineResult.from_json(summary)
    for r in result.rounds:
        print(
            f"round {r.round}: instances per controller {list(r.label_counts)}, "
            f"best controller satisfies {r.best_satisfied:.3f}"
        )
    print(
        f"refined classifier: held-out accuracy {result.classifier_val_accuracy:.3f}; "
        f"its choice satisfies {result.switching_satisfied:.3f} of the training instances"
    )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import evaluate_stage
    from stlsynth.report import table_metrics
    from stlsynth.results import EvaluateResult

    summary = evaluate_stage(_run_config(args), args.run, force=args.force)
    result = EvaluateResult.from_json(summary)
    print(f"{result.n_test} test instances, gamma = {result.gamma}")
    print(table_metrics(result.metrics), end="")
    return 0


def _report(args: argparse.Namespace) -> int:
    from stlsynth.pipeline import report_stage

    print(f"wrote {report_stage(_run_config(args), args.run)}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import load_config
    from stlsynth.pipeline import run
    from stlsynth.progress import TqdmProgress
    from stlsynth.report import table_metrics
    from stlsynth.results import EvaluateResult
    from stlsynth.rundir import read_json_artifact

    config = load_config(resolve_config(args.config))
    out = Path(args.out)
    report = run(
        config, out, force=args.force, progress_factory=lambda n: TqdmProgress(n, unit="it")
    )
    result = EvaluateResult.from_json(read_json_artifact(out, EvaluateResult.artifact))
    print(table_metrics(result.metrics), end="")
    print(f"report: {report}")
    return 0


def _run_arguments(parser: argparse.ArgumentParser, run_help: str, force_help: str | None) -> None:
    """The ``--run``, ``--config`` (and ``--force``) options of the per-stage commands."""
    parser.add_argument("--run", required=True, help=run_help)
    parser.add_argument("--config", help="TOML configuration (default: the run's config.toml)")
    if force_help is not None:
        parser.add_argument("--force", action="store_true", help=force_help)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stlsynth`` command."""
    parser = _Parser(prog="stlsynth", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    check = sub.add_parser(
        "check-spec",
        help="robustness of a formula on a signal file",
        description="Print the robustness of FORMULA on each signal in FILE and whether the "
        "signal satisfies it. Predicates are comparisons on components, e.g. "
        "'G[0,10] (x[0] > 1 -> F[0,3] x[1] < 2)'.",
    )
    check.add_argument("formula", help="STL formula in stlsynth's text syntax")
    check.add_argument(
        "--signal",
        required=True,
        metavar="FILE",
        help=".npy of shape (T+1, n) or (B, T+1, n), or .csv of one signal: a row per step, "
        "a comma-separated column per component, an optional first row of names",
    )
    check.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="report the smooth (log-sum-exp) robustness with this temperature",
    )
    check.add_argument(
        "--json",
        action="store_true",
        help="print one strict JSON object per signal: signal, robustness, satisfied; a "
        "robustness that is not finite is written as null, with 'robustness_text' set to "
        "'inf', '-inf' or 'nan'",
    )
    check.set_defaults(handler=_check_spec)

    solve = sub.add_parser(
        "solve",
        help="solve the optimal-control problem for many random instances",
        description="Solve paper eq. (12) for random instances of the configured scenario, "
        "in parallel and resumably (rerunning continues an interrupted run).",
    )
    solve.add_argument("--config", help="TOML file or built-in configuration name (default: quick)")
    solve.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    solve.add_argument("--n", type=int, help="number of instances (overrides solve.n)")
    solve.add_argument("--solver", help="ipopt, batched or hybrid (overrides solve.solver)")
    solve.add_argument("--executor", help="local or ray (overrides solve.executor)")
    solve.add_argument("--workers", type=int, help="local processes, 0 = all cores")
    solve.add_argument("--ray-address", dest="ray_address", help="Ray cluster address")
    solve.add_argument("--force", action="store_true", help="discard previous results")
    solve.set_defaults(handler=_solve)

    cluster = sub.add_parser(
        "cluster",
        help="cluster the optimal trajectories of a run (Algorithm 1, X-means)",
        description="Compute the Algorithm 1 features of the run's optimal trajectories, "
        "cluster them with X-means, and draw them by cluster (the paper's Fig. 5).",
    )
    _run_arguments(
        cluster, "run folder written by 'stlsynth solve'", "recompute even if up to date"
    )
    cluster.set_defaults(handler=_cluster)

    classify = sub.add_parser(
        "classify",
        help="train the classification network (Algorithm 2)",
        description="Train the DeepSets classifier from (x0, obstacles) to the run's clusters.",
    )
    _run_arguments(classify, "run folder with clusters.npz", "retrain from scratch")
    classify.set_defaults(handler=_classify)

    train = sub.add_parser(
        "train",
        help="train the RNN controllers (Algorithms 3 and 4) and the single baseline",
        description="Split new instances by the classifier and train one RNN controller per "
        "cluster by backpropagation through time, and the single-RNN baseline on all.",
    )
    _run_arguments(train, "run folder with a trained classifier", "retrain from scratch")
    train.add_argument(
        "--controllers",
        default="all",
        choices=("clustered", "single", "all"),
        help="which controllers to train (default: all)",
    )
    train.set_defaults(handler=_train)

    refine = sub.add_parser(
        "refine",
        help="refine the switching policy on its controllers' results (beyond the paper)",
        description="Label the training instances by the cluster controller that satisfies "
        "them best, fine-tune each controller on its instances, and train a classifier on "
        "the final labels ([refine] in the configuration).",
    )
    _run_arguments(refine, "run folder with trained cluster controllers", "redo from scratch")
    refine.set_defaults(handler=_refine)

    for name, handler, text in (
        (
            "evaluate",
            _evaluate,
            "evaluate single vs clustering-based controllers on test instances",
        ),
        ("report", _report, "write report.md with the tables and figures of a run"),
    ):
        p = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        _run_arguments(p, "run folder", "recompute" if name == "evaluate" else None)
        p.set_defaults(handler=handler)

    runp = sub.add_parser(
        "run",
        help="run every stage: solve, cluster, classify, train, refine, evaluate, report",
        description="Run the whole experiment; stages already done for the same configuration "
        "are skipped, so an interrupted run continues where it stopped.",
    )
    runp.add_argument("--config", help="TOML file or built-in configuration name (default: quick)")
    runp.add_argument("--out", default="runs/quick", help="run folder (default: runs/quick)")
    runp.add_argument("--force", action="store_true", help="recompute every stage")
    runp.set_defaults(handler=_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print("stlsynth: interrupted; finished work is saved, rerun to resume", file=sys.stderr)
        return 130
    except (StlsynthError, OSError) as exc:
        message = " ".join(str(exc).split())
        print(f"stlsynth: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
