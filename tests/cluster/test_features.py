"""Algorithm 1 distances against a naive double loop, and the landmark-MDS embedding."""

from __future__ import annotations

import numpy as np
import pytest

from stlsynth.cluster import classical_mds, distance_features, landmark_mds, weight_factor
from stlsynth.errors import SignalError


def naive_distances(X, M):
    n = len(X)
    D = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            for k in range(X.shape[1]):
                v = X[a, k] - X[b, k]
                D[a, b] += np.sqrt(v @ M @ v)
    return D


def test_distance_features_match_the_definition():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(13, 6, 5))
    M = np.diag([1.0, 1.0, 0.0, 0.0, 0.0])
    D = distance_features(X, dtype=__import__("torch").float64, block=4)
    np.testing.assert_allclose(D, naive_distances(X, M), atol=1e-10)
    assert np.all(np.diag(D) == 0)
    A = rng.normal(size=(5, 5))
    M2 = A @ A.T
    D2 = distance_features(X, M2, dtype=__import__("torch").float64)
    np.testing.assert_allclose(D2, naive_distances(X, M2), atol=1e-9)
    # float32 (the default) with the direct (not matmul) distance stays accurate.
    np.testing.assert_allclose(distance_features(X), naive_distances(X, M), atol=1e-4)


def test_permuting_trajectories_permutes_features():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(20, 4, 3))
    perm = rng.permutation(20)
    D = distance_features(X)
    np.testing.assert_allclose(distance_features(X[perm]), D[perm][:, perm], atol=1e-5)


def test_weight_factor_and_errors():
    L = weight_factor(None, 5)
    np.testing.assert_allclose(L @ L.T, np.diag([1.0, 1, 0, 0, 0]), atol=1e-12)
    with pytest.raises(SignalError, match="positive semi-definite"):
        weight_factor(np.diag([1.0, -1.0]), 2)
    with pytest.raises(SignalError, match="shape"):
        distance_features(np.zeros((3, 4)))


def test_classical_mds_is_exact_for_euclidean_points():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(30, 3))
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    emb, vals = classical_mds(D, 10)
    assert emb.shape == (30, 3) and np.all(vals > 0)
    De = np.linalg.norm(emb[:, None] - emb[None], axis=-1)
    np.testing.assert_allclose(De, D, atol=1e-9)


def test_landmark_mds_recovers_euclidean_geometry():
    # One-step "trajectories" are points: their Algorithm 1 distance is Euclidean, so the
    # landmark embedding must preserve all pairwise distances.
    rng = np.random.default_rng(3)
    P = rng.normal(size=(400, 1, 2)) * [3.0, 1.0]
    emb = landmark_mds(P, n_landmarks=12, dims=5)
    assert emb.shape == (400, 2)
    De = np.linalg.norm(emb[:, None] - emb[None], axis=-1)
    D = np.linalg.norm(P[:, None, 0] - P[None, :, 0], axis=-1)
    np.testing.assert_allclose(De, D, atol=1e-8)
