"""The experiment's stages, each reading the artifacts of the one before from a run folder.

So far: the solve stage (Algorithm 1, lines 1-4). Layout of a run folder::

    runs/NAME/config.toml         the resolved configuration
    runs/NAME/solve/              shards and manifest.json of the solve stage
    runs/NAME/optimal.npz         the OptimalSet, once every shard is done
    runs/NAME/clusters.npz        labels, features and the clustering summary
    runs/NAME/clusters.json       the same summary, readable
    runs/NAME/fig_clusters.png    optimal trajectories by cluster (the paper's Fig. 5)
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import numpy as np

from stlsynth.config import ExperimentConfig, dump_config
from stlsynth.data import OptimalSet, ShardStore, atomic_write_text
from stlsynth.parallel import Executor, make_executor
from stlsynth.progress import NullProgress, Progress
from stlsynth.trajopt.run import solve_shard

__all__ = ["cluster_stage", "solve_stage"]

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
    import json

    from stlsynth.cluster import XMeans, criterion_from_name, distance_features, landmark_mds
    from stlsynth.data import instance_rng, stable_hash
    from stlsynth.errors import StlsynthError
    from stlsynth.report import plot_clusters

    run_dir = Path(run_dir)
    optimal_path = run_dir / "optimal.npz"
    if not optimal_path.is_file():
        raise StlsynthError(f"{optimal_path} does not exist: run the solve stage first")
    cfg = config.cluster
    key = stable_hash(
        {
            "cluster": dataclasses.asdict(cfg),
            "solve": config.solve.results_hash(config.scenario),
            "n": config.solve.n,
        }
    )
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
    import io

    from stlsynth.data import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, labels=labels, index=optimal.index, features=features)
    atomic_write_bytes(run_dir / "clusters.npz", buf.getvalue())
    plot_clusters(scenario, optimal, labels, run_dir / "fig_clusters.png")
    atomic_write_text(summary_path, json.dumps(summary, indent=1))
    return summary
