"""Solve the paper's optimal-control problem for a few random instances, cluster the optimal
trajectories, and draw them by cluster.

Run: ``python examples/solve_and_cluster.py`` (writes ``runs/example/fig_clusters.png``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stlsynth.cluster import PyclusteringBIC, XMeans, landmark_mds
from stlsynth.options import BatchedOptions
from stlsynth.report import plot_clusters
from stlsynth.scenarios import ReachViaTransit
from stlsynth.seeding import instance_rng
from stlsynth.trajopt import to_optimal_set
from stlsynth.trajopt.gradient import BatchedSolver


def main(n: int = 64, iterations: int = 300, out: str = "runs/example") -> dict:
    """Solve ``n`` instances with the batched solver, cluster them, save the figure."""
    scenario = ReachViaTransit()
    instances = scenario.instances(seed=0, stage="solve", indices=range(n))
    rngs = [instance_rng(0, "solve-starts", i) for i in range(n)]
    results = BatchedSolver(scenario, BatchedOptions(iterations=iterations)).solve_batch(
        instances.x0, instances.params, rngs
    )
    optimal = to_optimal_set(results, instances.x0, instances.params, instances.index)
    features = landmark_mds(optimal.X, n_landmarks=min(n, 50), dims=10)
    xmeans = XMeans(PyclusteringBIC(), kmax=6, random_state=0).fit(features)
    figure = plot_clusters(scenario, optimal, xmeans.labels_, Path(out) / "fig_clusters.png")
    return {
        "satisfied": float(optimal.satisfied.mean()),
        "median_control_cost": float(np.median(optimal.control_cost)),
        "n_clusters": int(xmeans.n_clusters_),
        "sizes": np.bincount(xmeans.labels_).tolist(),
        "figure": str(figure),
    }


if __name__ == "__main__":
    summary = main()
    print(f"{summary['satisfied']:.1%} of the optimal trajectories satisfy the specification")
    print(f"median control cost {summary['median_control_cost']:.1f}")
    print(f"{summary['n_clusters']} clusters of sizes {summary['sizes']}: {summary['figure']}")
