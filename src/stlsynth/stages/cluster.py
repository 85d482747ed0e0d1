"""The cluster stage (Algorithm 1's features, then X-means) of the optimal trajectories, or
beyond the paper their signatures under the specification (``features = "signature"``)."""

from __future__ import annotations

import numpy as np

from stlsynth.config import ClusterConfig, ExperimentConfig
from stlsynth.errors import StlsynthError
from stlsynth.report import plot_clusters
from stlsynth.results import ClusterResult
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.seeding import instance_rng
from stlsynth.stages.base import Bars, Folder, Stage, checked
from stlsynth.stages.common import current_result, read_optimal
from stlsynth.stages.keys import stage_key
from stlsynth.stl import Formula

__all__ = ["STAGE", "describe", "run"]


@checked
@locked()
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> ClusterResult:
    """Cluster the optimal trajectories of ``rundir``.

    Reads ``rundir.optimal``; writes ``rundir.clusters`` (``labels`` (N,), ``index`` (N,),
    ``features`` (n_usable, d)), the summary and the figure ``rundir.figure("clusters")``
    (the paper's Fig. 5). Failed solves are left out and get label -1; clusters are
    numbered by decreasing size. With ``features = "signature"`` the clusters are the
    frequent signatures (:func:`stlsynth.cluster.cluster_signatures`), the features the
    signatures, and the summary's ``history`` is ``(distinct signatures, clusters)``.
    Skipped when the summary exists for the same configuration, unless ``force``.
    ``progress`` is not used.

    Raises
    ------
    StlsynthError
        When fewer than two optimal trajectories are usable, or an artifact is refused.
    """
    rundir = RunDir(rundir)
    key = stage_key(config, "cluster")
    if not force and (
        done := current_result(rundir, "cluster", ClusterResult, key, rundir.clusters)
    ):
        return done
    optimal = read_optimal(config, rundir)
    scenario = build_scenario(config.scenario)
    usable = ~optimal.failed
    if usable.sum() < 2:
        raise StlsynthError(f"only {int(usable.sum())} usable optimal trajectories: cannot cluster")
    if config.cluster.features == "signature":
        params = optimal.params[usable]
        features, found, n_clusters, history = _signatures(
            config.cluster, scenario.spec(params), optimal.X[usable]
        )
    else:
        features = _features(config.cluster, scenario, optimal.X[usable])
        found, n_clusters, history = _xmeans(config.cluster, features)
    labels = np.full(len(optimal), -1, dtype=np.int64)
    labels[usable] = found
    result = _result(config.cluster, key, labels, n_clusters, features, history)
    rundir.write_npz(
        rundir.clusters, {"labels": labels, "index": optimal.index, "features": features}, key
    )
    plot_clusters(scenario, optimal, labels, rundir.figure("clusters"))
    rundir.write_json(rundir.summary("cluster"), result.to_json())
    return result


def _features(cfg: ClusterConfig, scenario: Scenario, X: np.ndarray) -> np.ndarray:
    """Algorithm 1's features of the trajectories ``X`` (N, T+1, n_x): (N, d)."""
    from stlsynth.cluster import distance_features, landmark_mds  # scikit-learn: slow import

    M = np.asarray(cfg.weights) if cfg.weights else None
    dims = scenario.system.position_dims
    if cfg.features == "distance_rows":
        return distance_features(X, M, position_dims=dims)
    rng = instance_rng(cfg.seed, "cluster", 0)
    return landmark_mds(X, cfg.n_landmarks, cfg.mds_dims, M, position_dims=dims, rng=rng)


def _signatures(
    cfg: ClusterConfig, spec: Formula, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int, list[int]]:
    """The signatures of the trajectories ``X`` (N, T+1, n_x) under ``spec`` (parameters
    batched, one row each), and their clusters: the features (N, 2P) (the option taken at
    each of the P choice points, then its first step), the labels (N,) (0 the largest), the
    number of clusters and ``[distinct signatures, clusters]``."""
    from stlsynth.cluster import cluster_signatures, signature

    sig = signature(spec, X)
    found = cluster_signatures(sig, cfg.min_share, cfg.signature_order)
    features = np.hstack([sig.chosen, sig.first]).astype(np.float64)
    return features, found.labels, len(found.sizes), [found.n_distinct, len(found.sizes)]


def _xmeans(cfg: ClusterConfig, features: np.ndarray) -> tuple[np.ndarray, int, list[int]]:
    """X-means on ``features``: the labels (N,), renumbered so that cluster 0 is the
    largest, the number of clusters, and the number of centres after each step."""
    from stlsynth.cluster import XMeans, criterion_from_name

    xm = XMeans(
        criterion_from_name(cfg.criterion, cfg.covariance),
        kmax=cfg.kmax,
        k_init=cfg.k_init,
        n_split_trials=cfg.n_split_trials,
        random_state=cfg.seed,
        max_samples=cfg.max_samples or None,
    ).fit(features)
    order = np.argsort(-np.bincount(xm.labels_), kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    return relabel[xm.labels_], int(xm.n_clusters_), [int(h) for h in xm.history_]


def _result(
    cfg: ClusterConfig,
    key: str,
    labels: np.ndarray,
    n_clusters: int,
    features: np.ndarray,
    history: list[int],
) -> ClusterResult:
    """The summary of a clustering: ``labels`` (N,), -1 for trajectories left out."""
    usable = labels >= 0
    by_signature = cfg.features == "signature"
    return ClusterResult(
        config_hash=key,
        n_clusters=n_clusters,
        sizes=tuple(np.bincount(labels[usable], minlength=n_clusters).tolist()),
        criterion=f"min_share {cfg.min_share:g}" if by_signature else cfg.criterion,
        covariance="" if by_signature else cfg.covariance,
        features=cfg.features,
        feature_dims=int(features.shape[1]),
        n_trajectories=int(usable.sum()),
        n_failed_left_out=int((~usable).sum()),
        history=tuple(history),
    )


def describe(result: ClusterResult, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of a clustering."""
    return (
        f"{result.n_clusters} clusters of {result.n_trajectories} optimal trajectories "
        f"(sizes {', '.join(map(str, result.sizes))}; {result.criterion} on {result.features})\n"
        f"wrote {rundir.clusters} and {rundir.figure('clusters')}"
    )


STAGE = Stage(
    name="cluster",
    help="cluster the optimal trajectories of a run (Algorithm 1, X-means)",
    description="Compute the Algorithm 1 features of the run's optimal trajectories, "
    "cluster them with X-means, and draw them by cluster (the paper's Fig. 5).",
    run=run,
    describe=describe,
    folder_help="run folder written by the solve stage",
    sections=("cluster",),
    result=ClusterResult,
)
