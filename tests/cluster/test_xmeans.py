"""X-means and its criteria: hand computations, blobs, one Gaussian, trajectory families."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from stlsynth.cluster import (
    AIC,
    BIC,
    MIC,
    PyclusteringBIC,
    XMeans,
    distance_features,
    landmark_mds,
    log_likelihood,
    separability,
)
from stlsynth.errors import ConfigError, StlsynthError

# Tiny data by hand: points 0, 1 | 10, 11 in one dimension.
X4 = np.array([[0.0], [1.0], [10.0], [11.0]])
LAB = np.array([0, 0, 1, 1])
CEN = np.array([[0.5], [10.5]])
# R = 4, M = 1, K = 2, SSE = 4 * 0.25 = 1, sigma^2 = 1 / (4 - 2) = 0.5, p = 1 + 2 + 1 = 4.
L_HAND = 2 * (2 * math.log(2) - 2 * math.log(4) - math.log(2 * math.pi) - math.log(0.5) - 0.0)


def test_log_likelihood_by_hand():
    assert log_likelihood(X4, LAB, CEN) == pytest.approx(L_HAND)


def test_criteria_by_hand():
    assert BIC().score(X4, LAB, CEN) == pytest.approx(-L_HAND + 0.5 * 4 * math.log(4))
    assert AIC().score(X4, LAB, CEN) == pytest.approx(-L_HAND + 4)
    # gamma_c = V_b / (V_b + V_w): V_w = 1, V_b = 2 * 5^2 + 2 * 5^2 = 100.
    assert separability(X4, LAB, CEN) == pytest.approx(100 / 101)
    g = 100 / 101
    assert MIC().score(X4, LAB, CEN) == pytest.approx(
        -L_HAND + g * 0.5 * 4 * math.log(4) + (1 - g) * 4
    )
    assert MIC(gamma=1.0).score(X4, LAB, CEN) == pytest.approx(BIC().score(X4, LAB, CEN))
    assert MIC(gamma=0.0).score(X4, LAB, CEN) == pytest.approx(AIC().score(X4, LAB, CEN))
    # PyClustering subtracts the penalty once per cluster (K = 2 times here).
    assert PyclusteringBIC().score(X4, LAB, CEN) == pytest.approx(
        -(L_HAND - 2 * 0.5 * 4 * math.log(4))
    )


def test_mic_split_uses_the_childrens_gamma_for_both_models():
    parent = (np.zeros(4, dtype=np.int64), X4.mean(0, keepdims=True))
    p, c = MIC().split_scores(X4, parent, (LAB, CEN))
    g = 100 / 101
    assert p == pytest.approx(MIC(gamma=g).score(X4, *parent))
    assert c == pytest.approx(MIC(gamma=g).score(X4, LAB, CEN))
    assert c < p


CRITERIA = [BIC(), AIC(), MIC(), PyclusteringBIC()]


def _blobs(dim, n_per=150, seed=0, spread=10.0):
    rng = np.random.default_rng(seed)
    if dim == 2:  # well separated unit Gaussians in an irregular layout
        centers = np.array([[0.0, 0.0], [2.0, 0.3], [0.7, 2.5], [3.0, 2.8]]) * spread
    else:
        centers = rng.normal(size=(4, dim)) * spread
    X = np.concatenate([c + rng.normal(size=(n_per, dim)) for c in centers])
    return X, np.repeat(np.arange(4), n_per)


@pytest.mark.parametrize("dim", [2, 1000])
@pytest.mark.parametrize("criterion", CRITERIA, ids=lambda c: type(c).__name__)
def test_four_separated_blobs(dim, criterion):
    X, truth = _blobs(dim, spread=10.0 if dim == 2 else 3.0)
    xm = XMeans(criterion, kmax=20, random_state=0).fit(X)
    assert xm.n_clusters_ == 4
    assert adjusted_rand_score(truth, xm.labels_) == 1.0
    assert np.array_equal(xm.predict(X), xm.labels_)


@pytest.mark.parametrize(
    "criterion", [BIC(), MIC(), PyclusteringBIC()], ids=lambda c: type(c).__name__
)
def test_one_gaussian_stays_one_cluster(criterion):
    X = np.random.default_rng(4).normal(size=(2000, 3))
    assert XMeans(criterion, k_init=1, random_state=0).fit(X).n_clusters_ == 1


def test_same_random_state_same_labels():
    X, _ = _blobs(5, seed=6, spread=2.0)
    a = XMeans(BIC(), random_state=3).fit(X).labels_
    b = XMeans(BIC(), random_state=3).fit(X).labels_
    assert np.array_equal(a, b)


def _path_families(n_per=60, seed=0):
    """Four families of planar paths (left or right around an obstacle, to one of two
    goals), with independent noise at every step; 26 steps each."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, 26)
    paths, labels = [], []
    for fam, (side, goal) in enumerate([(-1, -4), (1, -4), (-1, 4), (1, 4)]):
        for _ in range(n_per):
            x = goal * s + side * 3 * np.sin(np.pi * s)
            p = np.stack([x, 12 * s], -1) + rng.normal(0, 0.3, size=(26, 2))
            paths.append(np.concatenate([p, np.zeros((26, 3))], -1))
            labels.append(fam)
    return np.array(paths), np.array(labels)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_four_path_families_through_distances_and_embedding(seed):
    # The pipeline's defaults: landmark MDS (200 landmarks, 20 dims), PyClustering's BIC.
    X, truth = _path_families(seed=seed)
    emb = landmark_mds(X, n_landmarks=200, dims=20)
    xm = XMeans(PyclusteringBIC(), random_state=0).fit(emb)
    assert xm.n_clusters_ == 4
    assert adjusted_rand_score(truth, xm.labels_) == 1.0
    # The paper's raw distance rows of the same paths over-split under the same criterion
    # (as measured while planning): the reason landmark_mds is the default features.
    assert XMeans(PyclusteringBIC(), random_state=0).fit(distance_features(X)).n_clusters_ > 4


def test_contract_and_errors():
    with pytest.raises(StlsynthError, match="before fit"):
        XMeans().predict(X4)
    with pytest.raises(ConfigError, match="k_init"):
        XMeans(k_init=5, kmax=2).fit(X4)
    with pytest.raises(ConfigError, match="kmax"):
        XMeans(kmax=0).fit(X4)
    with pytest.raises(StlsynthError, match="non-finite"):
        XMeans().fit(np.array([[0.0], [np.nan]]))
    assert XMeans(kmax=1).fit(X4).n_clusters_ == 1


def test_max_samples_keeps_the_choice_stable_at_large_n():
    X, truth = _path_families(n_per=1500, seed=3)
    emb = landmark_mds(X, n_landmarks=200, dims=20)
    xm = XMeans(PyclusteringBIC(), random_state=0, max_samples=800).fit(emb)
    assert xm.n_clusters_ == 4 and len(xm.labels_) == len(X)
    assert adjusted_rand_score(truth, xm.labels_) == 1.0
