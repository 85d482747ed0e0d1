"""The experiment's stages, each reading the artifacts of the one before from a run folder.

Stages: solve (Algorithm 1, lines 1-4), cluster (Algorithm 1, X-means), classify
(Algorithm 2), train (Algorithms 3 and 4), evaluate (section V), report. Layout of a run
folder::

    runs/NAME/config.toml         the resolved configuration
    runs/NAME/artifacts.json      the SHA-256 of every artifact below (see stlsynth.rundir)
    runs/NAME/.lock               while a stage runs: the pid of the process that holds it
    runs/NAME/solve/              shards and manifest.json of the solve stage
    runs/NAME/optimal.npz         the OptimalSet, once every shard is done
    runs/NAME/clusters.npz        labels, features and the clustering summary
    runs/NAME/clusters.json       the same summary, readable
    runs/NAME/fig_clusters.png    optimal trajectories by cluster (the paper's Fig. 5)
    runs/NAME/models/             classifier.safetensors, cluster-<c>.safetensors, single...
    runs/NAME/logs/               one JSON line per epoch of every network
    runs/NAME/classify.json       held-out accuracy of the classifier
    runs/NAME/train.json          cluster sizes (Algorithm 3) and training times (Table IV)
    runs/NAME/models/refined/     with refine.enabled: the refined classifier and controllers
    runs/NAME/refine.json         labels per refinement round, refined classifier accuracy
    runs/NAME/evaluate.json       Table V, Table VI and per-cluster metrics on test instances
    runs/NAME/evaluate.npz        the test rollouts of every policy
    runs/NAME/report.md           tables and figures, every number from the files above
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from stlsynth.cluster import XMeans, criterion_from_name, distance_features, landmark_mds
from stlsynth.config import ExperimentConfig, dump_config, stage_key
from stlsynth.data import OptimalSet, ShardStore, atomic_write_text, instance_rng
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.evaluate import compare, evaluate_policy
from stlsynth.models import (
    Controller,
    DeepSetsClassifier,
    RNNController,
    SimulateSelect,
    best_controllers,
    rollout,
    selection_rule,
)
from stlsynth.parallel import Executor, make_executor
from stlsynth.progress import NullProgress, Progress
from stlsynth.report import plot_clusters, write_report
from stlsynth.rundir import (
    locked,
    read_json_artifact,
    read_npz_artifact,
    verify_artifact,
    write_artifact,
    write_json_artifact,
    write_npz_artifact,
)
from stlsynth.train import (
    checkpoint_meta,
    fit_classifier,
    fit_controller,
    load_module,
    load_policy,
    split_by_cluster,
)
from stlsynth.trajopt.run import solve_shard

__all__ = [
    "best_controllers",
    "classify_stage",
    "cluster_stage",
    "evaluate_stage",
    "refine_stage",
    "report_stage",
    "run",
    "solve_stage",
    "train_stage",
]

log = logging.getLogger(__name__)


@locked(create=True)
def solve_stage(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    force: bool = False,
    progress: Progress | None = None,
    executor: Executor | None = None,
) -> OptimalSet:
    """Solve ``config.solve.n`` instances into ``run_dir/optimal.npz``, resumably.

    Finished shards are kept: a run interrupted at any point continues where it stopped and
    gives the same arrays (up to the wall times) as one that was never interrupted. With
    ``force`` the stage's previous results are deleted first. Shards are checked against
    the hashes and instance numbers their manifest records; ``config.toml`` is written
    once the shards on disk are known to belong to ``config`` and to be intact, so a
    refused call leaves the folder as it was.

    Parameters
    ----------
    config
        The experiment configuration (``scenario`` and ``solve`` sections are used).
    run_dir
        The run folder.
    force
        Recompute even if results for this configuration exist.
    progress
        Receives ``update(solved, n, satisfied=fraction)`` after each shard.
    executor
        Where shards run (default: from ``config.solve``).

    Returns
    -------
    OptimalSet
        ``n`` rows ordered by instance number.
    """
    run_dir = Path(run_dir)
    progress = progress or NullProgress()
    cfg = config.solve
    shard_dir = run_dir / "solve"
    if force and shard_dir.exists():
        shutil.rmtree(shard_dir)
    store = ShardStore(shard_dir, stage_key(config, "solve_shard"), cfg.n, cfg.resolved_shard_size)
    done = sorted(store.done())
    solved = sum(len(store.shard_items(s)) for s in done)
    satisfied = sum(_n_satisfied(store.read(s)) for s in done)  # each shard is verified
    atomic_write_text(run_dir / "config.toml", dump_config(config))
    progress.update(solved, cfg.n, satisfied=f"{satisfied / max(solved, 1):.1%}")
    pending = store.pending()
    if pending:
        log.info("solve: %d of %d shards to compute", len(pending), store.n_shards)
        tasks = [(config.scenario, cfg, store.shard_items(s)) for s in pending]
        own = executor is None
        executor = executor or make_executor(cfg.executor, cfg.n_workers, cfg.ray_address)
        try:
            for i, arrays in executor.map_unordered(solve_shard, tasks):
                store.write(pending[i], arrays)
                solved += len(store.shard_items(pending[i]))
                satisfied += _n_satisfied(arrays)
                progress.update(solved, cfg.n, satisfied=f"{satisfied / solved:.1%}")
        finally:
            if own:
                executor.close()
    parts = [OptimalSet.from_arrays(a) for a in store.read_all(range(store.n_shards))]
    result = OptimalSet.concatenate(parts).sorted()
    keep = result.index < cfg.n
    result = dataclasses.replace(
        result, **{f.name: getattr(result, f.name)[keep] for f in dataclasses.fields(result)}
    )
    write_npz_artifact(run_dir, "optimal.npz", result.to_arrays(), _stage_hash(config))
    return result


def _n_satisfied(arrays: dict[str, np.ndarray]) -> int:
    return int(np.sum((arrays["robustness"] > 0) & ~arrays["failed"]))


@locked()
def cluster_stage(config: ExperimentConfig, run_dir: str | Path, *, force: bool = False) -> dict:
    """Cluster the optimal trajectories of ``run_dir`` (Algorithm 1 features, X-means).

    Reads ``optimal.npz``; writes ``clusters.npz`` (``labels`` (N,), ``index`` (N,),
    ``features``), ``clusters.json`` and ``fig_clusters.png``. Skipped when the summary
    exists for the same configuration, unless ``force``. Failed solves are left out and get
    label -1.

    Returns
    -------
    dict
        The summary: number of clusters, sizes, criterion, features, configuration hash.
    """
    run_dir = Path(run_dir)
    cfg = config.cluster
    key = _stage_hash(config, "cluster")
    if not force and (summary := _current_summary(run_dir, "clusters.json", key, "clusters.npz")):
        return summary
    optimal = _read_optimal(config, run_dir)
    scenario = config.scenario.build()
    usable = ~optimal.failed
    X = optimal.X[usable]
    if len(X) < 2:
        raise StlsynthError(f"only {len(X)} usable optimal trajectories: cannot cluster")
    M = np.asarray(cfg.weights) if cfg.weights else None
    dims = scenario.system.position_dims
    if cfg.features == "distance_rows":
        features = distance_features(X, M, position_dims=dims)
    else:
        features = landmark_mds(
            X,
            cfg.n_landmarks,
            cfg.mds_dims,
            M,
            position_dims=dims,
            rng=instance_rng(cfg.seed, "cluster", 0),
        )
    xm = XMeans(
        criterion_from_name(cfg.criterion, cfg.covariance),
        kmax=cfg.kmax,
        k_init=cfg.k_init,
        n_split_trials=cfg.n_split_trials,
        random_state=cfg.seed,
        max_samples=cfg.max_samples or None,
    ).fit(features)
    # Clusters numbered by decreasing size, so cluster 1 is the largest.
    order = np.argsort(-np.bincount(xm.labels_), kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    labels = np.full(len(optimal), -1, dtype=np.int64)
    labels[usable] = relabel[xm.labels_]
    sizes = np.bincount(labels[usable], minlength=xm.n_clusters_).tolist()
    summary = {
        "config_hash": key,
        "n_clusters": int(xm.n_clusters_),
        "sizes": sizes,
        "criterion": cfg.criterion,
        "covariance": cfg.covariance,
        "features": cfg.features,
        "feature_dims": int(features.shape[1]),
        "n_trajectories": int(usable.sum()),
        "n_failed_left_out": int((~usable).sum()),
        "history": xm.history_,
    }
    arrays = {"labels": labels, "index": optimal.index, "features": features}
    write_npz_artifact(run_dir, "clusters.npz", arrays, key)
    plot_clusters(scenario, optimal, labels, run_dir / "fig_clusters.png")
    write_json_artifact(run_dir, "clusters.json", summary)
    return summary


_ALL_SECTIONS = ("cluster", "classify", "train", "refine", "evaluate")


def _stage_hash(config: ExperimentConfig, *sections: str) -> str:
    """The cache key of the stage that reads ``sections`` last (see :func:`stage_key`)."""
    return stage_key(config, sections[-1] if sections else "solve")


def _read_optimal(config: ExperimentConfig, run_dir: Path) -> OptimalSet:
    """The verified ``optimal.npz`` of ``run_dir``, solved for ``config``."""
    return OptimalSet.from_arrays(read_npz_artifact(run_dir, "optimal.npz", _stage_hash(config)))


def _current_summary(run_dir: Path, name: str, key: str, *artifacts: str) -> dict | None:
    """The verified summary ``name`` if it and ``artifacts`` exist and match ``key``.

    None when any is missing or is for another configuration (as a stage interrupted
    between its files leaves them); a file whose content is not the one recorded is
    refused (see :func:`~stlsynth.rundir.read_artifact`).
    """
    if not all((run_dir / n).is_file() for n in (name, *artifacts)):
        return None
    summary = read_json_artifact(run_dir, name)
    if summary.get("config_hash") != key:
        return None
    if any(verify_artifact(run_dir, other) != key for other in artifacts):
        return None
    return summary


def _is_current(path: Path, key: str) -> bool:
    """Whether the checkpoint ``path`` exists and was written for ``key``."""
    return path.is_file() and load_module(path)[1].get("config_hash") == key


def _drop_stale(path: Path, key: str) -> None:
    """Delete a checkpoint written for another configuration (it cannot be resumed)."""
    if path.is_file() and not _is_current(path, key):
        log.warning("%s was trained with another configuration; retraining", path)
        path.unlink()


def _epoch_callback(bar: object) -> object:
    """``progress(epoch, epochs, info)`` for the fit functions, updating ``bar`` (or None)."""
    return (lambda e, n, info: bar.update(e, n, **info)) if bar is not None else None


def _job(
    config: ExperimentConfig,
    inst: object,
    idx: np.ndarray,
    options: object,
    path: Path,
    key: str,
    name: str,
    init: Path | None,
    run_dir: Path,
) -> dict:
    """The arguments of one :func:`_train_job` (picklable, for a worker process)."""
    return {
        "scenario": config.scenario,
        "x0": inst.x0[idx],
        "params": inst.params[idx],
        "options": options,
        "path": path,
        "key": key,
        "name": name,
        "init": init,
        "run_dir": run_dir,
    }


def _train_job(job: dict, progress: object = None) -> tuple[dict, str]:
    """Train one controller (in this process or a worker); its summary and epoch log."""
    scenario = job["scenario"].build()
    if job["init"] is not None:  # fine-tune a copy of a trained controller
        model = load_module(job["init"], kind=Controller)[0]
    else:
        n_param = job["params"].shape[2]
        model = RNNController.for_system(scenario.system, job["options"], n_param)
    _, tlog = fit_controller(
        model,
        scenario,
        job["x0"],
        job["params"],
        job["options"],
        normalize=job["init"] is None,
        checkpoint=job["path"],
        config_hash=job["key"],
        name=job["name"],
        progress=progress,
    )
    return {
        "n_instances": len(job["x0"]),
        "epochs": len(tlog.epochs),
        "train_time_s": sum(e.wall_time for e in tlog.epochs),
        "final_satisfied": tlog.epochs[-1].satisfied,
        "final_robustness": tlog.epochs[-1].robustness,
        "fine_tuned_from_single": job["init"] is not None,
    }, tlog.to_json_lines()


def _finish_job(job: dict, result: tuple[dict, str]) -> dict:
    """Record a trained controller's epoch log in the run folder; its summary."""
    entry, lines = result
    write_artifact(job["run_dir"], f"logs/{job['name']}.jsonl", lines.encode())
    return entry


def _train_wave(jobs: list[dict], workers: int, progress_factory: object) -> Iterator:
    """Train independent controllers, up to ``workers`` at a time; yield (name, summary).

    In worker processes a controller reports progress through its checkpoint, which it
    rewrites after every epoch: the bars here follow the epoch in its header.
    """
    bars = {
        j["name"]: progress_factory(j["name"]) if callable(progress_factory) else None for j in jobs
    }
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                result = _train_job(job, _epoch_callback(bars[job["name"]]))
                yield job["name"], _finish_job(job, result)
            return
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from multiprocessing import get_context

        from stlsynth.parallel import _init_worker

        ctx = get_context("spawn")
        with ProcessPoolExecutor(
            min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker
        ) as pool:
            # Largest first, so the longest job does not start last.
            order = sorted(jobs, key=lambda j: -len(j["x0"]))
            pending = {pool.submit(_train_job, job): job for job in order}
            try:
                while pending:
                    done, _ = wait(pending, timeout=2.0, return_when=FIRST_COMPLETED)
                    for fut in done:
                        job = pending.pop(fut)
                        entry = _finish_job(job, fut.result())
                        if bars[job["name"]] is not None:
                            bars[job["name"]].update(entry["epochs"], job["options"].epochs)
                        yield job["name"], entry
                    for job in pending.values():
                        bar, epoch = bars[job["name"]], checkpoint_meta(job["path"]).get("epoch")
                        if bar is not None and epoch:
                            bar.update(epoch, job["options"].epochs)
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    finally:
        for bar in bars.values():
            if bar is not None and hasattr(bar, "close"):
                bar.close()


@locked()
def classify_stage(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> dict:
    """Algorithm 2: train the classifier from ``(x0, obstacles)`` to the cluster labels.

    Reads ``optimal.npz`` and ``clusters.npz``; writes ``models/classifier.safetensors``,
    ``logs/classifier.jsonl`` and ``classify.json``. Resumes from the last finished epoch.
    """
    run_dir = Path(run_dir)
    progress = progress or NullProgress()
    key = _stage_hash(config, "cluster", "classify")
    model_path = run_dir / "models" / "classifier.safetensors"
    summary = None if force else _current_summary(run_dir, "classify.json", key)
    if summary and _is_current(model_path, key):
        return summary
    optimal, labels = _labelled_optimal(config, run_dir)  # refused before anything changes
    if force:
        model_path.unlink(missing_ok=True)
    _drop_stale(model_path, key)
    keep = labels >= 0
    model, log = fit_classifier(
        optimal.x0[keep],
        optimal.params[keep],
        labels[keep],
        config.classify,
        checkpoint=model_path,
        config_hash=key,
        progress=lambda e, n, info: progress.update(e, n, **info),
    )
    write_artifact(run_dir, "logs/classifier.jsonl", log.to_json_lines().encode())
    last = log.epochs[-1]
    summary = {
        "config_hash": key,
        "n_classes": model.n_classes,
        "n_labelled": int(keep.sum()),
        "val_fraction": config.classify.val_fraction,
        "val_accuracy": last.val_accuracy,
        "train_accuracy": last.train_accuracy,
        "epochs": len(log.epochs),
        "wall_time_s": sum(e.wall_time for e in log.epochs),
    }
    write_json_artifact(run_dir, "classify.json", summary)
    return summary


def _labelled_optimal(config: ExperimentConfig, run_dir: Path) -> tuple[OptimalSet, np.ndarray]:
    """The verified optimal set of ``run_dir`` and its cluster labels (-1: left out)."""
    clusters = read_npz_artifact(run_dir, "clusters.npz", _stage_hash(config, "cluster"))
    optimal = _read_optimal(config, run_dir)
    if not np.array_equal(clusters["index"], optimal.index):
        raise StlsynthError(
            f"{run_dir / 'clusters.npz'} does not match optimal.npz: recompute the cluster stage"
        )
    return optimal, clusters["labels"]


def _previous_summary(run_dir: Path, name: str, force: bool) -> dict:
    """The verified summary ``name`` of an earlier run of a stage, or ``{}`` if none.

    With ``force`` a summary that fails verification is ignored rather than refused.
    """
    if not (run_dir / name).is_file():
        return {}
    try:
        return read_json_artifact(run_dir, name)
    except StlsynthError:
        if force:
            return {}
        raise


@locked()
def train_stage(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    controllers: str = "all",
    force: bool = False,
    progress_factory: object = None,
) -> dict:
    """Algorithms 3 and 4: the per-cluster controllers and the single-RNN baseline.

    Draws ``train.n_train`` new instances (stage ``"train"`` seeds, never those of the
    solve or test stages), splits them by the classifier's prediction, and trains one
    controller per cluster on its share and the single baseline on all of them, each with
    the same epochs. Every controller resumes from its last finished epoch. Controllers
    train in parallel, ``train.workers`` processes at a time (one thread each).

    Parameters
    ----------
    controllers
        ``"clustered"``, ``"single"`` or ``"all"``.
    progress_factory
        ``name -> Progress`` (a bar per controller); none by default.

    Returns
    -------
    dict
        Cluster sizes and each controller's training time and final fraction satisfied.
    """
    if controllers not in ("clustered", "single", "all"):
        raise ConfigError(f"controllers must be clustered, single or all, got {controllers!r}")
    run_dir = Path(run_dir)
    models = run_dir / "models"
    clf_path = models / "classifier.safetensors"
    if not clf_path.is_file():
        raise StlsynthError(f"{clf_path} does not exist: run the classify stage first")
    classifier, _, _ = load_module(clf_path, kind=DeepSetsClassifier)
    scenario = config.scenario.build()
    cfg = config.train
    inst = scenario.instances(cfg.seed, "train", range(cfg.n_train))
    parts = split_by_cluster(classifier, inst.x0, inst.params)
    key = _stage_hash(config, "cluster", "classify", "train")
    summary = _previous_summary(run_dir, "train.json", force)
    if summary.get("config_hash") != key:
        summary = {"config_hash": key, "controllers": {}}
    summary["cluster_sizes"] = [len(p) for p in parts]
    jobs: list[tuple[str, np.ndarray]] = []
    if controllers in ("single", "all") or cfg.init_from_single:
        jobs.append(("single", np.arange(cfg.n_train)))
    if controllers in ("clustered", "all"):
        jobs += [(f"cluster-{c + 1}", p) for c, p in enumerate(parts)]
    if not cfg.init_from_single:  # the paper's order: clusters, then the baseline
        jobs.sort(key=lambda job: job[0] == "single")
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    todo: list[dict] = []
    for name, idx in jobs:
        path = models / f"{name}.safetensors"
        if force:
            path.unlink(missing_ok=True)
        _drop_stale(path, key)
        finetune = cfg.init_from_single and name != "single"
        options = cfg.finetune_options() if finetune else cfg.controller
        done = summary["controllers"].get(name)
        if done and done.get("epochs") == options.epochs and path.is_file() and not force:
            continue
        if len(idx) == 0:
            # A cluster the classifier never predicts: train on everything so the switching
            # policy stays defined (it will never route an instance here).
            log.warning("train: cluster %s receives no instances; using all of them", name)
            idx = np.arange(cfg.n_train)
        init = models / "single.safetensors" if finetune else None
        todo.append(_job(config, inst, idx, options, path, key, name, init, run_dir))
    # Fine-tuned cluster controllers start from the single one: it trains first, alone.
    waves = [[j for j in todo if j["name"] == "single"], [j for j in todo if j["name"] != "single"]]
    if not cfg.init_from_single:
        waves = [todo]
    for wave in waves:
        for name, entry in _train_wave(wave, cfg.n_workers, progress_factory):
            summary["controllers"][name] = entry
            write_json_artifact(run_dir, "train.json", summary)
    write_json_artifact(run_dir, "train.json", summary)
    return summary


def _robustness_matrix(
    scenario: object, controllers: list, x0: np.ndarray, params: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact robustness and control cost of every controller on every instance.

    Returns two (N, n_controllers) arrays.
    """
    import torch

    from stlsynth.stl import robustness

    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    rho = np.empty((len(x0), len(controllers)), dtype=np.float64)
    cost = np.empty_like(rho)
    with torch.no_grad():
        for lo in range(0, len(x0), 4096):
            x, p = X0[lo : lo + 4096], P[lo : lo + 4096]
            spec = scenario.spec(p)
            for c, ctl in enumerate(controllers):
                X, U = rollout(ctl, scenario.system, x, p, scenario.horizon)
                rho[lo : lo + len(x), c] = robustness(spec, X).numpy()
                cost[lo : lo + len(x), c] = scenario.control_cost(U).numpy()
    return rho, cost


@locked()
def refine_stage(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    force: bool = False,
    progress_factory: object = None,
) -> dict:
    """Beyond the paper: refine the switching policy on its controllers' own results.

    See :class:`~stlsynth.config.RefineConfig`. Reads the cluster controllers of the train
    stage, writes ``models/refined/`` (``classifier.safetensors`` and
    ``cluster-<c>.safetensors``) and ``refine.json``; a no-op returning ``{}`` unless
    ``refine.enabled``. Every controller and the classifier resume from their checkpoints.
    """
    cfg = config.refine
    if not cfg.enabled:
        return {}
    run_dir = Path(run_dir)
    models = run_dir / "models"
    refined = models / "refined"
    key = _stage_hash(config, "cluster", "classify", "train", "refine")
    # A round's key leaves out how many rounds follow: more rounds keep those already done.
    round_key = stage_key(config, "refine_round")
    final = refined / "classifier.safetensors"
    if not force and final.is_file() and (summary := _current_summary(run_dir, "refine.json", key)):
        return summary
    clf_path = models / "classifier.safetensors"
    if not clf_path.is_file():
        raise StlsynthError(f"{clf_path} does not exist: run the classify and train stages first")
    n_c = load_module(clf_path, kind=DeepSetsClassifier)[0].n_classes
    paths = [models / f"cluster-{c + 1}.safetensors" for c in range(n_c)]
    for path in paths:
        if checkpoint_meta(path).get("epoch") is None:
            raise StlsynthError(f"{path} does not exist: run the train stage first")
    scenario = config.scenario.build()
    inst = scenario.instances(config.train.seed, "train", range(config.train.n_train))
    options = dataclasses.replace(
        config.train.finetune_options(), epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size
    )
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    rounds = []
    trained = []  # every round's checkpoints, for the training time
    snapshots = []  # every round's controllers and their results on the training instances
    t0 = time.perf_counter()
    for r in range(1, cfg.rounds + 2):
        controllers = [load_module(p, kind=RNNController)[0] for p in paths]
        rho, cost = _robustness_matrix(scenario, controllers, inst.x0, inst.params)
        labels = best_controllers(rho, cost, scenario.gamma, "robustness")
        rounds.append(
            {
                "round": r - 1,
                "label_counts": np.bincount(labels, minlength=n_c).tolist(),
                "best_satisfied": float((rho.max(1) > 0).mean()),
            }
        )
        snapshots.append((list(paths), rho, cost))
        if r > cfg.rounds:
            break
        jobs = []
        for c in range(n_c):
            idx = np.nonzero(labels == c)[0]
            path = refined / f"round{r}-cluster-{c + 1}.safetensors"
            if force:
                path.unlink(missing_ok=True)
            _drop_stale(path, round_key)
            if len(idx) == 0:  # no instance is best served by it: keep it as it is
                continue
            name = f"refine{r}-cluster-{c + 1}"
            jobs.append(_job(config, inst, idx, options, path, round_key, name, paths[c], run_dir))
            paths[c] = path
            trained.append(path)
        for _ in _train_wave(jobs, config.train.n_workers, progress_factory):
            pass
    kept = len(rounds) - 1
    if cfg.keep == "best":  # the latest of the rounds that satisfy the most instances
        served = np.array([e["best_satisfied"] for e in rounds])
        kept = int(np.flatnonzero(served == served.max())[-1])
    paths, rho, cost = snapshots[kept]
    labels = best_controllers(rho, cost, scenario.gamma, cfg.label)
    clf_options = dataclasses.replace(
        config.classify, epochs=cfg.classifier_epochs, batch_size=cfg.classifier_batch_size
    )
    ckpt = refined / "classifier.partial.safetensors"
    if force:
        ckpt.unlink(missing_ok=True)
    _drop_stale(ckpt, key)
    bar = progress_factory("refined classifier") if callable(progress_factory) else None
    try:
        classifier, clf_log = fit_classifier(
            inst.x0,
            inst.params,
            labels,
            clf_options,
            checkpoint=ckpt,
            config_hash=key,
            progress=_epoch_callback(bar),
        )
    finally:
        if bar is not None and hasattr(bar, "close"):
            bar.close()
    write_artifact(run_dir, "logs/refined-classifier.jsonl", clf_log.to_json_lines().encode())
    for c, path in enumerate(paths):
        target = refined / f"cluster-{c + 1}.safetensors"
        tmp = target.with_suffix(".tmp")
        shutil.copyfile(path, tmp)
        tmp.replace(target)
    import torch

    chosen = classifier.predict(
        torch.as_tensor(inst.x0, dtype=torch.float32),
        torch.as_tensor(inst.params, dtype=torch.float32),
    ).numpy()
    summary = {
        "config_hash": key,
        "rounds": rounds,
        "kept_round": kept,
        "label": cfg.label,
        "final_label_counts": np.bincount(labels, minlength=n_c).tolist(),
        "n_instances": len(inst.x0),
        "classifier_val_accuracy": clf_log.epochs[-1].val_accuracy,
        "classifier_train_accuracy": clf_log.epochs[-1].train_accuracy,
        "switching_satisfied": float((rho[np.arange(len(chosen)), chosen] > 0).mean()),
        # Summed from the epoch logs, so that rounds resumed or reused still count.
        "controllers_train_time_s": sum(
            e["wall_time"] for p in trained for e in checkpoint_meta(p).get("log", [])
        ),
        "classifier_train_time_s": sum(e.wall_time for e in clf_log.epochs),
        "wall_time_s": time.perf_counter() - t0,
    }
    ckpt.replace(final)
    write_json_artifact(run_dir, "refine.json", summary)
    return summary


@locked()
def evaluate_stage(config: ExperimentConfig, run_dir: str | Path, *, force: bool = False) -> dict:
    """The paper's evaluation on ``evaluate.n_test`` fresh test instances.

    Compares the single RNN, the clustering-based switching policy (eq. (18)), with
    ``refine.enabled`` the refined one, and with ``evaluate.simulate`` the same controllers
    picked by simulation (``evaluate.simulate_rule``).
    Writes ``evaluate.json`` (metrics per policy, per case and per cluster) and
    ``evaluate.npz`` (every test rollout).
    """
    run_dir = Path(run_dir)
    key = _stage_hash(config, *_ALL_SECTIONS)
    if not force and (summary := _current_summary(run_dir, "evaluate.json", key, "evaluate.npz")):
        return summary
    scenario = config.scenario.build()
    cfg = config.evaluate
    test = scenario.instances(cfg.seed, "test", range(cfg.n_test))
    policies = {
        "single": load_policy(run_dir, "single"),
        "clustered": load_policy(run_dir, "switching"),
    }
    rule = selection_rule(cfg.simulate_rule, scenario.gamma, scenario.control_cost)
    simulate = {"select": "simulate", "rule": rule}
    if cfg.simulate:
        policies["clustered_simulate"] = load_policy(run_dir, "switching", **simulate)
    if config.refine.enabled:
        policies["clustered_refined"] = load_policy(run_dir, "refined")
        if cfg.simulate:
            pool = {"rounds": config.refine.rounds} if cfg.simulate_pool == "rounds" else {}
            name = "refined_rounds" if pool else "refined"
            policies["clustered_refined_simulate"] = load_policy(run_dir, name, **pool, **simulate)
    runs = {name: evaluate_policy(scenario, p, test) for name, p in policies.items()}
    metrics = compare(runs, scenario.gamma)
    # The paper's pairwise comparison: control over the instances both policies satisfy.
    vs_single = {
        name: compare({"single": runs["single"], name: runs[name]}, scenario.gamma)
        for name in runs
        if name != "single"
    }
    cases = []
    for i in range(min(cfg.cases, cfg.n_test)):
        row = {"case": i + 1, "cluster": int(runs["clustered"].cluster[i]) + 1}
        for name, r in runs.items():
            row[name] = {
                "robustness": float(r.robustness[i]),
                "control_cost": float(r.control_cost[i]),
                "total": float(-r.robustness[i] + scenario.gamma * r.control_cost[i]),
                "distance_cost": float(r.distance_cost[i]),
            }
        cases.append(row)
    per_cluster = {}
    chosen = runs["clustered"].cluster
    for c in np.unique(chosen):
        idx = chosen == c
        per_cluster[str(int(c) + 1)] = {
            name: {
                "n": int(idx.sum()),
                "accuracy": float(r.satisfied[idx].mean()),
                "mean_robustness": float(r.robustness[idx].mean()),
            }
            for name, r in runs.items()
        }
    infeasible = scenario.proven_infeasible(test.x0, test.params)
    proof = None
    if infeasible is not None:
        rest = ~infeasible
        proof = {
            "n_proven": int(infeasible.sum()),
            "accuracy_upper_bound": float(rest.mean()),
            "accuracy_among_rest": {
                name: float(r.satisfied[rest].mean()) if rest.any() else float("nan")
                for name, r in runs.items()
            },
        }
    summary = {
        "config_hash": key,
        "n_test": cfg.n_test,
        "gamma": scenario.gamma,
        "proven_infeasible": proof,
        # The controllers each simulate-select policy picks from.
        "simulate_pools": {
            name: len(p.controllers)
            for name, p in policies.items()
            if isinstance(p, SimulateSelect)
        },
        "simulate_pool": cfg.simulate_pool,
        "metrics": {k: dataclasses.asdict(v) for k, v in metrics.items()},
        "vs_single": {
            name: {k: dataclasses.asdict(v) for k, v in pair.items()}
            for name, pair in vs_single.items()
        },
        "cases": cases,
        "per_cluster": per_cluster,
    }
    arrays = {"index": test.index, "x0": test.x0, "params": test.params}
    if infeasible is not None:
        arrays["proven_infeasible"] = infeasible
    for name, r in runs.items():
        arrays.update(
            {
                f"{name}.X": r.X,
                f"{name}.robustness": r.robustness,
                f"{name}.control_cost": r.control_cost,
                f"{name}.cluster": r.cluster,
            }
        )
    write_npz_artifact(run_dir, "evaluate.npz", arrays, key)
    write_json_artifact(run_dir, "evaluate.json", summary)
    return summary


@locked()
def report_stage(config: ExperimentConfig, run_dir: str | Path) -> Path:
    """Write ``report.md`` and its figures from the run's artifacts (nothing typed by hand).

    Every artifact the report reads is verified first; the evaluation must be the one of
    ``config``.
    """
    run_dir = Path(run_dir)
    _verify_report_inputs(config, run_dir)
    return write_report(config, run_dir)


def _verify_report_inputs(config: ExperimentConfig, run_dir: Path) -> None:
    """Refuse any artifact the report reads that is not as recorded (missing ones are left
    to the report to name), and an evaluation of another configuration."""
    logs = sorted(p.relative_to(run_dir).as_posix() for p in (run_dir / "logs").glob("*.jsonl"))
    names = ["optimal.npz", "clusters.json", "classify.json", "train.json", "evaluate.npz"]
    names += ["refine.json"] if config.refine.enabled else []
    for name in names + [n for n in logs if not n.startswith("logs/refine")]:
        if (run_dir / name).is_file():
            verify_artifact(run_dir, name)
    if (run_dir / "evaluate.json").is_file():
        evaluation = read_json_artifact(run_dir, "evaluate.json")
        if evaluation.get("config_hash") != _stage_hash(config, *_ALL_SECTIONS):
            raise StlsynthError(
                f"{run_dir / 'evaluate.json'} was computed for another configuration: "
                "recompute the evaluate stage for this one"
            )


@locked(create=True)
def run(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    force: bool = False,
    progress_factory: object = None,
) -> Path:
    """Every stage in order, each skipped when its artifacts match the configuration.

    Interrupted at any point, running it again continues where it stopped.

    Returns
    -------
    Path
        The report.
    """

    def with_bar(name: str, stage, **kwargs) -> object:
        bar = progress_factory(name) if callable(progress_factory) else None
        try:
            return stage(config, run_dir, force=force, progress=bar, **kwargs)
        finally:
            if bar is not None and hasattr(bar, "close"):
                bar.close()

    with_bar("solve", solve_stage)
    cluster_stage(config, run_dir, force=force)
    with_bar("classifier", classify_stage)
    train_stage(config, run_dir, force=force, progress_factory=progress_factory)
    refine_stage(config, run_dir, force=force, progress_factory=progress_factory)
    evaluate_stage(config, run_dir, force=force)
    return report_stage(config, run_dir)
