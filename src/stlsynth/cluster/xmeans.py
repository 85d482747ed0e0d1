"""X-means (Pelleg and Moore 2000) on scikit-learn's KMeans, with the paper's criteria.

X-means starts from ``k_init`` clusters and alternates k-means over all the data
("improve parameters") with trying to split every cluster in two by a local 2-means
("improve structure"); a split is kept when the information criterion of the two children
is lower than that of the parent on the parent's points. It stops when no split is kept or
``kmax`` is reached.

Why not PyClustering, which the paper used: it is unmaintained since 2020, its default
initialiser fails on numpy >= 1.24, ``random_state=0`` there means "seed from the clock", and
its BIC counts the model penalty once per cluster (see :class:`PyclusteringBIC`, kept for
fidelity with the paper).

All criteria follow the paper's sign convention: lower is better.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits

from stlsynth.errors import ConfigError, StlsynthError

__all__ = [
    "AIC",
    "BIC",
    "MIC",
    "Criterion",
    "PyclusteringBIC",
    "XMeans",
    "criterion_from_name",
    "log_likelihood",
    "n_parameters",
    "separability",
]

Split = tuple[np.ndarray, np.ndarray]
"""A clustering of some points: their labels (R,) and the cluster centres (k, M)."""


def _sse(X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
    return float(((X - centers[labels]) ** 2).sum())


def log_likelihood(
    X: np.ndarray, labels: np.ndarray, centers: np.ndarray, covariance: str = "spherical"
) -> float:
    """Log-likelihood of a mixture of Gaussians with one shared covariance.

    ``covariance="spherical"`` is Pelleg and Moore's model (their eq. 2):
    ``L = sum_j [R_j log R_j - R_j log R - R_j/2 log(2 pi) - R_j M/2 log(sigma^2)
    - (R_j - K)/2]`` with ``sigma^2 = SSE / (R - K)``. ``"diagonal"`` (an extension) gives each
    dimension ``d`` its own ``sigma_d^2 = SSE_d / (R - K)``, with ``-R_j/2 sum_d
    log(sigma_d^2)`` in place of the variance term, so that clusters elongated along a few
    dimensions are not mistaken for several.

    Parameters
    ----------
    X
        Points (R, M).
    labels
        Cluster of each point, values in ``0..K-1``.
    centers
        (K, M).
    covariance
        ``"spherical"`` or ``"diagonal"``.

    Returns
    -------
    float
        ``-inf`` when ``R <= K`` (the variance is undefined); ``+inf`` when it is zero.
    """
    R, dim = X.shape
    K = len(centers)
    if R <= K:
        return -math.inf
    resid = (X - centers[labels]) ** 2
    if covariance == "spherical":
        var = float(resid.sum()) / (R - K)
        if var <= 0:
            return math.inf
        log_var = dim * math.log(var)
    elif covariance == "diagonal":
        var_d = resid.sum(0) / (R - K)
        var_d = var_d[var_d > 0]
        if len(var_d) == 0:
            return math.inf
        log_var = float(np.log(var_d).sum())
    else:
        raise ConfigError(f"covariance must be 'spherical' or 'diagonal', got {covariance!r}")
    counts = np.bincount(labels, minlength=K).astype(np.float64)
    counts = counts[counts > 0]
    return float(
        np.sum(
            counts * np.log(counts)
            - counts * math.log(R)
            - counts * 0.5 * math.log(2 * math.pi)
            - counts * 0.5 * log_var
            - (counts - K) * 0.5
        )
    )


def n_parameters(K: int, dim: int, covariance: str = "spherical") -> int:
    """Free parameters of the model: ``K - 1`` weights, ``M K`` centroid coordinates, and one
    variance (spherical) or ``M`` (diagonal)."""
    return (K - 1) + dim * K + (dim if covariance == "diagonal" else 1)


def separability(X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
    """``gamma_c = V_b / (V_b + V_w)`` of the paper's appendix (0 for a single cluster)."""
    mu = X.mean(0)
    counts = np.bincount(labels, minlength=len(centers))
    v_w = _sse(X, labels, centers)
    v_b = float((counts * ((centers - mu) ** 2).sum(1)).sum())
    total = v_b + v_w
    return v_b / total if total > 0 else 0.0


class Criterion(ABC):
    """An information criterion for a clustering (abstract); lower is better."""

    @abstractmethod
    def score(self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
        """The criterion of ``X`` (R, M) clustered by ``labels`` around ``centers``."""

    def split_scores(self, X: np.ndarray, parent: Split, children: Split) -> tuple[float, float]:
        """Scores ``(parent, children)`` of a candidate split of the points ``X``."""
        return self.score(X, *parent), self.score(X, *children)


def _check_covariance(covariance: str) -> None:
    if covariance not in ("spherical", "diagonal"):
        raise ConfigError(f"covariance must be 'spherical' or 'diagonal', got {covariance!r}")


@dataclass(frozen=True)
class BIC(Criterion):
    """Pelleg and Moore's BIC, ``-L + p/2 log R``, the penalty counted once.

    Parameters
    ----------
    covariance
        ``"spherical"`` (Pelleg and Moore) or ``"diagonal"`` (see :func:`log_likelihood`).
    """

    covariance: str = "spherical"

    def __post_init__(self) -> None:
        _check_covariance(self.covariance)

    def score(self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
        p = n_parameters(len(centers), X.shape[1], self.covariance)
        ll = log_likelihood(X, labels, centers, self.covariance)
        return -ll + 0.5 * p * math.log(len(X))


@dataclass(frozen=True)
class AIC(Criterion):
    """The paper's AIC, ``-L + p``.

    Parameters
    ----------
    covariance
        ``"spherical"`` or ``"diagonal"`` (see :func:`log_likelihood`).
    """

    covariance: str = "spherical"

    def __post_init__(self) -> None:
        _check_covariance(self.covariance)

    def score(self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
        p = n_parameters(len(centers), X.shape[1], self.covariance)
        return -log_likelihood(X, labels, centers, self.covariance) + p


@dataclass(frozen=True)
class MIC(Criterion):
    """The paper's Mixed Information Criterion (appendix A).

    ``Psi = -L + gamma_c p/2 log R + (1 - gamma_c) p``: BIC at ``gamma_c = 1``, AIC at 0.

    Parameters
    ----------
    gamma
        A fixed ``gamma_c`` in ``[0, 1]``, or ``None`` (default) for the appendix's
        ``V_b / (V_b + V_w)`` of the candidate split, used for parent and children alike.
    covariance
        ``"spherical"`` or ``"diagonal"`` (see :func:`log_likelihood`).
    """

    gamma: float | None = None
    covariance: str = "spherical"

    def __post_init__(self) -> None:
        if self.gamma is not None and not 0 <= self.gamma <= 1:
            raise ConfigError(f"MIC.gamma must be in [0, 1], got {self.gamma!r}")
        _check_covariance(self.covariance)

    def score_with(
        self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray, gamma: float
    ) -> float:
        """The criterion for a given ``gamma_c``."""
        p = n_parameters(len(centers), X.shape[1], self.covariance)
        penalty = gamma * 0.5 * p * math.log(len(X)) + (1 - gamma) * p
        return -log_likelihood(X, labels, centers, self.covariance) + penalty

    def score(self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
        gamma = self.gamma if self.gamma is not None else separability(X, labels, centers)
        return self.score_with(X, labels, centers, gamma)

    def split_scores(self, X: np.ndarray, parent: Split, children: Split) -> tuple[float, float]:
        gamma = self.gamma if self.gamma is not None else separability(X, *children)
        return self.score_with(X, *parent, gamma), self.score_with(X, *children, gamma)


@dataclass(frozen=True)
class PyclusteringBIC(Criterion):
    """PyClustering 0.10.1.2's X-means BIC, negated so that lower is better.

    PyClustering adds ``L_j - p/2 log R`` for every cluster ``j``, so the penalty counts
    ``K`` times (three times too strong for a split of one cluster in two, compared with
    :class:`BIC`). Kept to reproduce the paper's clustering.
    """

    def score(self, X: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
        R, dim = X.shape
        K = len(centers)
        if R - K <= 0:
            return math.inf  # PyClustering leaves its scores at +inf (as "best")... negated
        var = _sse(X, labels, centers) / (R - K)
        p = n_parameters(K, dim)
        sigma_term = dim * 0.5 * math.log(var) if var > 0 else -math.inf
        total = 0.0
        for j in range(K):
            n = float(np.sum(labels == j))
            L = n * math.log(n) - n * math.log(R) - n * 0.5 * math.log(2 * math.pi)
            L = L - n * sigma_term - (n - K) * 0.5
            total += L - p * 0.5 * math.log(R)
        return -total


_CRITERIA = {"bic": BIC, "aic": AIC, "mic": MIC, "pyclustering_bic": PyclusteringBIC}


def criterion_from_name(name: str, covariance: str = "spherical") -> Criterion:
    """``"bic"``, ``"aic"``, ``"mic"`` or ``"pyclustering_bic"`` -> the criterion object
    (``covariance`` applies to the first three)."""
    try:
        cls = _CRITERIA[name]
    except KeyError:
        raise ConfigError(
            f"cluster.criterion: unknown criterion {name!r} (known: {', '.join(_CRITERIA)})"
        ) from None
    return cls() if cls is PyclusteringBIC else cls(covariance=covariance)


class XMeans:
    """X-means clustering with a choice of information criterion.

    Parameters
    ----------
    criterion
        :class:`BIC` (default), :class:`AIC`, :class:`MIC` or :class:`PyclusteringBIC`.
    kmax
        Largest number of clusters.
    k_init
        Clusters to start from.
    n_split_trials
        k-means++ restarts of each local 2-means (the best inertia is kept).
    random_state
        Seed of every k-means initialisation.
    n_threads
        OpenMP threads of scikit-learn's k-means (default 1: its spin-waiting threads made
        k-means about 70x slower on 2-core machines).
    max_iter
        Iterations of each k-means.
    max_samples
        If set and the data has more points, the number of clusters is chosen on a random
        subsample of this size, and the final k-means runs on all points from the centres
        found. Likelihood criteria grow more eager to split as N grows when clusters are not
        exactly Gaussian; a fixed sample size keeps the choice stable and the cost bounded.

    Attributes
    ----------
    labels_ : numpy.ndarray
        Cluster of each training point, shape (N,).
    cluster_centers_ : numpy.ndarray
        Shape (n_clusters_, M).
    n_clusters_ : int
        Number of clusters found.
    history_ : list of int
        Number of clusters after each improve-structure step.
    """

    def __init__(
        self,
        criterion: Criterion | None = None,
        kmax: int = 20,
        k_init: int = 1,
        n_split_trials: int = 10,
        random_state: int | None = 0,
        n_threads: int = 1,
        max_iter: int = 300,
        max_samples: int | None = None,
    ):
        self.criterion = criterion
        self.kmax = kmax
        self.k_init = k_init
        self.n_split_trials = n_split_trials
        self.random_state = random_state
        self.n_threads = n_threads
        self.max_iter = max_iter
        self.max_samples = max_samples

    def _check(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or len(X) == 0:
            raise StlsynthError(f"X must have shape (N, M) with N >= 1, got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise StlsynthError("X has non-finite values")
        for name in ("kmax", "k_init", "n_split_trials", "n_threads", "max_iter"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"XMeans.{name} must be an integer >= 1, got {value!r}")
        if self.max_samples is not None and self.max_samples < 2:
            raise ConfigError(f"XMeans.max_samples must be >= 2, got {self.max_samples!r}")
        if self.k_init > self.kmax:
            raise ConfigError(f"XMeans.k_init ({self.k_init}) exceeds kmax ({self.kmax})")
        return X

    def _kmeans(
        self, X: np.ndarray, k: int, rng: np.random.Generator, init=None, n_init=1
    ) -> KMeans:
        km = KMeans(
            n_clusters=k,
            init="k-means++" if init is None else init,
            n_init=n_init,
            max_iter=self.max_iter,
            random_state=int(rng.integers(2**31 - 1)),
        )
        return km.fit(X)

    def fit(self, X: np.ndarray) -> XMeans:
        """Cluster ``X`` (N, M); sets ``labels_``, ``cluster_centers_``, ``n_clusters_``."""
        X_all = self._check(X)
        criterion = self.criterion if self.criterion is not None else BIC()
        rng = np.random.default_rng(self.random_state)
        X = X_all
        if self.max_samples is not None and len(X_all) > self.max_samples:
            X = X_all[rng.choice(len(X_all), self.max_samples, replace=False)]
        n_distinct = len(np.unique(X, axis=0))
        history: list[int] = []
        with threadpool_limits(limits=self.n_threads, user_api="openmp"):
            k = min(self.k_init, n_distinct)
            km = self._kmeans(X, k, rng, n_init=self.n_split_trials)
            centers = km.cluster_centers_
            while True:
                labels = km.labels_
                new_centers: list[np.ndarray] = []
                free = self.kmax - len(centers)
                for j in range(len(centers)):
                    pts = X[labels == j]
                    split = None
                    if free > 0 and len(np.unique(pts, axis=0)) >= 2 and len(pts) > 2:
                        child = self._kmeans(pts, 2, rng, n_init=self.n_split_trials)
                        parent = (np.zeros(len(pts), dtype=np.int64), pts.mean(0, keepdims=True))
                        p_score, c_score = criterion.split_scores(
                            pts, parent, (child.labels_, child.cluster_centers_)
                        )
                        if c_score < p_score:
                            split = child.cluster_centers_
                    if split is not None:
                        new_centers.extend(split)
                        free -= 1
                    else:
                        new_centers.append(centers[j])
                history.append(len(new_centers))
                if len(new_centers) == len(centers):
                    break
                centers = np.array(new_centers)
                km = self._kmeans(X, len(centers), rng, init=centers)
                centers = km.cluster_centers_
            if X is not X_all:
                km = self._kmeans(X_all, len(centers), rng, init=centers)
        self.labels_ = km.labels_.astype(np.int64)
        self.cluster_centers_ = km.cluster_centers_
        self.n_clusters_ = len(km.cluster_centers_)
        self.history_ = history
        self.criterion_ = criterion
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Nearest fitted centre of each point of ``X`` (N, M) -> labels (N,)."""
        if not hasattr(self, "cluster_centers_"):
            raise StlsynthError("XMeans.predict called before fit")
        X = np.asarray(X, dtype=np.float64)
        d = ((X[:, None, :] - self.cluster_centers_[None]) ** 2).sum(-1)
        return np.argmin(d, axis=1)

    def fit_predict(self, X: np.ndarray) -> np.ndarray:
        """``fit(X)`` and return ``labels_``."""
        return self.fit(X).labels_
