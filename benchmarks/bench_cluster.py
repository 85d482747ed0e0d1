"""Time and peak memory of features plus X-means at N = 1 000, 5 000 and 20 000.

Trajectories are four planted families of planar paths with noise (T = 25), so the number
of clusters found is reported too. Each size runs in its own process so that its peak
resident memory (``ru_maxrss``) is its own. At N = 1 000 the paper's full distance rows are
timed beside landmark MDS (the default); at larger N only landmark MDS is (the full matrix
alone would be 1.6 GB at N = 20 000).

Run: ``python benchmarks/bench_cluster.py [--sizes 1000 5000 20000]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def families(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` paths (n, 26, 5) from four families, and their family labels."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, 26)
    fam = rng.integers(0, 4, size=n)
    side = np.array([-1, 1, -1, 1])[fam][:, None]
    goal = np.array([-4, -4, 4, 4])[fam][:, None]
    x = goal * s + side * 3 * np.sin(np.pi * s)
    p = np.stack([x, np.broadcast_to(12 * s, x.shape)], -1) + rng.normal(0, 0.3, (n, 26, 2))
    return np.concatenate([p, np.zeros((n, 26, 3))], -1), fam


def one(n: int, features: str) -> dict:
    from sklearn.metrics import adjusted_rand_score

    from stlsynth.cluster import PyclusteringBIC, XMeans, distance_features, landmark_mds

    X, truth = families(n)
    t0 = time.perf_counter()
    F = distance_features(X) if features == "distance_rows" else landmark_mds(X, 200, 20)
    t1 = time.perf_counter()
    xm = XMeans(PyclusteringBIC(), random_state=0, max_samples=1000).fit(F)
    t2 = time.perf_counter()
    return {
        "bench": "cluster",
        "n": n,
        "features": features,
        "features_s": round(t1 - t0, 3),
        "xmeans_s": round(t2 - t1, 3),
        "total_s": round(t2 - t0, 3),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "n_clusters": int(xm.n_clusters_),
        "ari_vs_planted": round(float(adjusted_rand_score(truth, xm.labels_)), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20_000])
    parser.add_argument("--one", nargs=2, metavar=("N", "FEATURES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(int(args.one[0]), args.one[1])), flush=True)
        return
    for n in args.sizes:
        kinds = ["distance_rows", "landmark_mds"] if n <= 1000 else ["landmark_mds"]
        for kind in kinds:
            out = subprocess.run(
                [sys.executable, __file__, "--one", str(n), kind],
                capture_output=True,
                text=True,
                check=True,
            )
            print(out.stdout.strip(), flush=True)


if __name__ == "__main__":
    main()
