"""The experiment's stages, each reading the artifacts of the one before from a run folder.

Stages: solve (Algorithm 1, lines 1-4), cluster (Algorithm 1, X-means), classify
(Algorithm 2), train (Algorithms 3 and 4), evaluate (section V), report. Layout of a run
folder::

    runs/NAME/config.toml         the resolved configuration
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
import json
import logging
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from stlsynth.cluster import XMeans, criterion_from_name, distance_features, landmark_mds
from stlsynth.config import ExperimentConfig, dump_config
from stlsynth.data import (
    OptimalSet,
    ShardStore,
    atomic_write_text,
    instance_rng,
    save_npz,
    stable_hash,
)
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.evaluate import compare, roll_out
from stlsynth.models.policy import SwitchingPolicy, best_controllers
from stlsynth.parallel import Executor, make_executor
from stlsynth.progress import NullProgress, Progress
from stlsynth.report import plot_clusters, write_report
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
    ``force`` the stage's previous results are deleted first.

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
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.toml", dump_config(config))
    store = ShardStore(shard_dir, cfg.results_hash(config.scenario), cfg.n, cfg.resolved_shard_size)
    done = sorted(store.done())
    solved = sum(len(store.shard_items(s)) for s in done)
    satisfied = sum(_n_satisfied(store.read(s)) for s in done)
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
    result.save(run_dir / "optimal.npz")
    return result


def _n_satisfied(arrays: dict[str, np.ndarray]) -> int:
    return int(np.sum((arrays["robustness"] > 0) & ~arrays["failed"]))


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
    optimal_path = run_dir / "optimal.npz"
    if not optimal_path.is_file():
        raise StlsynthError(f"{optimal_path} does not exist: run the solve stage first")
    cfg = config.cluster
    key = _stage_hash(config, "cluster")
    summary_path = run_dir / "clusters.json"
    if not force and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("config_hash") == key and (run_dir / "clusters.npz").is_file():
            return summary
    optimal = OptimalSet.load(optimal_path)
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
    save_npz(
        run_dir / "clusters.npz", {"labels": labels, "index": optimal.index, "features": features}
    )
    plot_clusters(scenario, optimal, labels, run_dir / "fig_clusters.png")
    atomic_write_text(summary_path, json.dumps(summary, indent=1))
    return summary


def _stage_hash(config: ExperimentConfig, *sections: str) -> str:
    parts = {"solve": config.solve.results_hash(config.scenario), "n": config.solve.n}
    for name in sections:
        parts[name] = dataclasses.asdict(getattr(config, name))
    if "train" in parts:
        parts["train"].pop("workers")  # where controllers train, not what they learn
        if not parts["train"]["warmup_epochs"]:  # absent before the key existed: runs stay valid
            parts["train"].pop("warmup_epochs")
    return stable_hash(parts)


def _drop_stale(path: Path, key: str) -> None:
    """Delete a checkpoint written for another configuration (it cannot be resumed)."""
    if path.is_file() and load_module(path)[1].get("config_hash") != key:
        log.warning("%s was trained with another configuration; retraining", path)
        path.unlink()


def _write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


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
        "log_path": run_dir / "logs" / f"{name}.jsonl",
    }


def _train_job(job: dict, progress: object = None) -> dict:
    """Train one controller (in this process or a worker) and write its log; its summary."""
    init = load_module(job["init"])[0] if job["init"] is not None else None
    _, tlog = fit_controller(
        job["scenario"].build(),
        job["x0"],
        job["params"],
        job["options"],
        checkpoint=job["path"],
        config_hash=job["key"],
        name=job["name"],
        progress=progress,
        init=init,
    )
    atomic_write_text(job["log_path"], tlog.to_json_lines())
    return {
        "n_instances": len(job["x0"]),
        "epochs": len(tlog.epochs),
        "train_time_s": sum(e.wall_time for e in tlog.epochs),
        "final_satisfied": tlog.epochs[-1].satisfied,
        "final_robustness": tlog.epochs[-1].robustness,
        "fine_tuned_from_single": job["init"] is not None,
    }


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
                yield job["name"], _train_job(job, _epoch_callback(bars[job["name"]]))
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
                        entry = fut.result()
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
    summary_path = run_dir / "classify.json"
    model_path = run_dir / "models" / "classifier.safetensors"
    if force:
        model_path.unlink(missing_ok=True)
    _drop_stale(model_path, key)
    if summary_path.is_file() and model_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("config_hash") == key:
            return summary
    clusters = run_dir / "clusters.npz"
    if not clusters.is_file():
        raise StlsynthError(f"{clusters} does not exist: run the cluster stage first")
    optimal = OptimalSet.load(run_dir / "optimal.npz")
    with np.load(clusters) as data:
        labels, index = data["labels"], data["index"]
    if not np.array_equal(index, optimal.index):
        raise StlsynthError(f"{clusters} does not match optimal.npz: rerun the cluster stage")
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
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "logs" / "classifier.jsonl", log.to_json_lines())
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
    _write_json(summary_path, summary)
    return summary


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
    classifier, _, _ = load_module(clf_path)
    scenario = config.scenario.build()
    cfg = config.train
    inst = scenario.instances(cfg.seed, "train", range(cfg.n_train))
    parts = split_by_cluster(classifier, inst.x0, inst.params)
    key = _stage_hash(config, "cluster", "classify", "train")
    summary_path = run_dir / "train.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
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
        options = cfg.finetune_options() if finetune else cfg.controller_options()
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
            _write_json(summary_path, summary)
    _write_json(summary_path, summary)
    return summary


def _robustness_matrix(
    scenario: object, controllers: list, x0: np.ndarray, params: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact robustness and control cost of every controller on every instance.

    Returns two (N, n_controllers) arrays.
    """
    import torch

    from stlsynth.models.policy import _rollout_controller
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
                X, U = _rollout_controller(ctl, scenario.system, x, p, scenario.horizon)
                rho[lo : lo + len(x), c] = robustness(spec, X).numpy()
                cost[lo : lo + len(x), c] = scenario.control_cost(U).numpy()
    return rho, cost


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
    # A round's controllers depend on the earlier rounds and the fine-tuning options, not on
    # how many rounds follow: raising refine.rounds keeps the rounds already done.
    round_key = stable_hash(
        {
            "train": _stage_hash(config, "cluster", "classify", "train"),
            "refine": [cfg.epochs, cfg.lr, cfg.batch_size],
        }
    )
    out_path = run_dir / "refine.json"
    final = refined / "classifier.safetensors"
    if not force and out_path.is_file() and final.is_file():
        summary = json.loads(out_path.read_text())
        if summary.get("config_hash") == key:
            return summary
    clf_path = models / "classifier.safetensors"
    if not clf_path.is_file():
        raise StlsynthError(f"{clf_path} does not exist: run the classify and train stages first")
    n_c = load_module(clf_path)[0].n_classes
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
        controllers = [load_module(p)[0] for p in paths]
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
    atomic_write_text(run_dir / "logs" / "refined-classifier.jsonl", clf_log.to_json_lines())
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
    _write_json(out_path, summary)
    return summary


def evaluate_stage(config: ExperimentConfig, run_dir: str | Path, *, force: bool = False) -> dict:
    """The paper's evaluation on ``evaluate.n_test`` fresh test instances.

    Compares the single RNN, the clustering-based switching policy (eq. (18)), with
    ``refine.enabled`` the refined one, and with ``evaluate.simulate`` the same controllers
    picked by simulation (``evaluate.simulate_rule``).
    Writes ``evaluate.json`` (metrics per policy, per case and per cluster) and
    ``evaluate.npz`` (every test rollout).
    """
    run_dir = Path(run_dir)
    key = _stage_hash(config, "cluster", "classify", "train", "refine", "evaluate")
    out_path = run_dir / "evaluate.json"
    if not force and out_path.is_file():
        summary = json.loads(out_path.read_text())
        if summary.get("config_hash") == key and (run_dir / "evaluate.npz").is_file():
            return summary
    scenario = config.scenario.build()
    cfg = config.evaluate
    test = scenario.instances(cfg.seed, "test", range(cfg.n_test))
    policies = {
        "single": load_policy(run_dir, "single"),
        "clustered": load_policy(run_dir, "switching"),
    }
    simulate = {
        "select": "simulate",
        "rule": cfg.simulate_rule,
        "control_cost": scenario.control_cost,
        "gamma": scenario.gamma,
    }
    if cfg.simulate:
        policies["clustered_simulate"] = load_policy(run_dir, "switching", **simulate)
    if config.refine.enabled:
        policies["clustered_refined"] = load_policy(run_dir, "refined")
        if cfg.simulate:
            pool = {"rounds": config.refine.rounds} if cfg.simulate_pool == "rounds" else {}
            name = "refined_rounds" if pool else "refined"
            policies["clustered_refined_simulate"] = load_policy(run_dir, name, **pool, **simulate)
    runs = {name: roll_out(scenario, p, test) for name, p in policies.items()}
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
            if isinstance(p, SwitchingPolicy) and p.select == "simulate"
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
    save_npz(run_dir / "evaluate.npz", arrays)
    _write_json(out_path, summary)
    return summary


def report_stage(config: ExperimentConfig, run_dir: str | Path) -> Path:
    """Write ``report.md`` and its figures from the run's artifacts (nothing typed by hand)."""
    return write_report(config, Path(run_dir))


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
