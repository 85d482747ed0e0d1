"""Trajectory features for clustering (paper Algorithm 1) and a scalable embedding.

``D(n, m) = sum_k ||x_k^n - x_k^m||_M`` is the cumulative weighted distance between
trajectories ``n`` and ``m``; the paper's feature vector of trajectory ``n`` is row ``n`` of
``D``. For large ``N`` the full ``(N, N)`` matrix is expensive (1.5 GB at N = 20 000), so
:func:`landmark_mds` embeds the same distances through ``m`` landmark trajectories
(landmark MDS, de Silva and Tenenbaum 2004) into a few dimensions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stlsynth.errors import SignalError

__all__ = ["classical_mds", "distance_features", "landmark_mds", "weight_factor"]


def weight_factor(M: Any, n_x: int, position_dims: tuple[int, ...] = (0, 1)) -> np.ndarray:
    """A matrix ``L`` with ``L L^T = M``, so ``||v||_M = ||L^T v||``.

    Parameters
    ----------
    M
        Positive semi-definite (n_x, n_x) matrix, a vector of n_x diagonal weights, or
        ``None`` for the indicator of ``position_dims`` (distances between positions).

    Returns
    -------
    numpy.ndarray
        Shape (n_x, r) with ``r`` the rank of ``M``.
    """
    if M is None:
        M = np.zeros(n_x)
        M[list(position_dims)] = 1.0
    M = np.asarray(M, dtype=np.float64)
    if M.ndim == 1:
        M = np.diag(M)
    if M.shape != (n_x, n_x) or not np.allclose(M, M.T):
        raise SignalError(f"M must be a symmetric ({n_x}, {n_x}) matrix, got shape {M.shape}")
    vals, vecs = np.linalg.eigh(M)
    if vals.min() < -1e-10 * max(1.0, abs(vals).max()):
        raise SignalError(
            f"M must be positive semi-definite; its smallest eigenvalue is {vals.min()}"
        )
    keep = vals > 1e-12 * max(1.0, vals.max())
    return vecs[:, keep] * np.sqrt(vals[keep])


def _weighted(X: Any, M: Any, position_dims: tuple[int, ...]) -> torch.Tensor:
    X = torch.as_tensor(np.asarray(X, dtype=np.float64))
    if X.ndim != 3:
        raise SignalError(f"trajectories must have shape (N, T+1, n_x), got {tuple(X.shape)}")
    L = torch.as_tensor(weight_factor(M, X.shape[2], position_dims))
    return X @ L  # (N, T+1, r): ||x||_M = ||x L||


def _cumulative_distances(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``sum_k ||A[i, k] - B[j, k]||`` for A (a, T+1, r), B (b, T+1, r) -> (a, b)."""
    # The matmul form of cdist is off by up to 0.07 here and leaves a non-zero diagonal.
    d = torch.cdist(
        A.transpose(0, 1), B.transpose(0, 1), compute_mode="donot_use_mm_for_euclid_dist"
    )
    return d.sum(0)


def distance_features(
    X: Any,
    M: Any = None,
    *,
    position_dims: tuple[int, ...] = (0, 1),
    others: Any = None,
    block: int = 256,
    dtype: torch.dtype = torch.float32,
) -> np.ndarray:
    """The paper's feature vectors: ``D(n, m) = sum_{k=0}^{T} ||x_k^n - x_k^m||_M``.

    Computed in row blocks, so memory is ``O(block * N * T)`` besides the result; ``D`` is
    never built as an ``(N, N, T)`` tensor.

    Parameters
    ----------
    X
        Trajectories, shape (N, T+1, n_x).
    M
        Weight (see :func:`weight_factor`); default: the position components.
    position_dims
        Position components for the default ``M``.
    others
        Trajectories (K, T+1, n_x) to measure against instead of ``X`` itself (for example
        landmarks); default ``X``.
    block
        Rows computed at once.
    dtype
        Precision of the computation and of the result.

    Returns
    -------
    numpy.ndarray
        Shape (N, K) (``K = N`` by default); row ``n`` is the feature vector ``z^n``.
    """
    Y = _weighted(X, M, position_dims).to(dtype)
    Z = Y if others is None else _weighted(others, M, position_dims).to(dtype)
    if Z.shape[1:] != Y.shape[1:]:
        raise SignalError(f"others has shape {tuple(Z.shape)}, incompatible with {tuple(Y.shape)}")
    out = np.empty(
        (Y.shape[0], Z.shape[0]), dtype=np.float32 if dtype == torch.float32 else np.float64
    )
    with torch.no_grad():
        for lo in range(0, Y.shape[0], block):
            out[lo : lo + block] = _cumulative_distances(Y[lo : lo + block], Z).numpy()
    return out


def classical_mds(D: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Classical (Torgerson) MDS of a distance matrix.

    Parameters
    ----------
    D
        Symmetric distances, shape (m, m).
    dims
        Embedding dimension (at most the number of positive eigenvalues is used).

    Returns
    -------
    tuple
        Embedding (m, r) and the eigenvalues used (r,), largest first.
    """
    D = np.asarray(D, dtype=np.float64)
    sq = D**2
    J = np.eye(len(D)) - 1.0 / len(D)
    B = -0.5 * J @ sq @ J
    vals, vecs = np.linalg.eigh(B)
    order = np.argsort(vals)[::-1]
    vals, vecs = vals[order], vecs[:, order]
    r = int(min(dims, np.sum(vals > 1e-9 * max(vals[0], 1e-300))))
    r = max(r, 1)
    return vecs[:, :r] * np.sqrt(np.maximum(vals[:r], 0)), vals[:r]


def landmark_mds(
    X: Any,
    n_landmarks: int = 200,
    dims: int = 20,
    M: Any = None,
    *,
    position_dims: tuple[int, ...] = (0, 1),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Landmark MDS of the Algorithm 1 distances: an (N, r) embedding from (N, m) distances.

    Landmarks are chosen by farthest-point sampling from a random first trajectory, so that
    small families of trajectories are represented. With ``n_landmarks >= N`` this is
    classical MDS of the full matrix.

    Parameters
    ----------
    X
        Trajectories, shape (N, T+1, n_x).
    n_landmarks
        Number of landmark trajectories ``m``.
    dims
        Embedding dimension ``r`` (at most the number of positive eigenvalues).
    M, position_dims
        The weight of the distance, as in :func:`distance_features`.
    rng
        Chooses the first landmark (default: seeded with 0).

    Returns
    -------
    numpy.ndarray
        Shape (N, r), float64.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    Y = _weighted(X, M, position_dims)
    n = Y.shape[0]
    m = min(int(n_landmarks), n)
    if m < 2:
        raise SignalError(f"landmark MDS needs at least 2 trajectories, got {n}")
    chosen = [int(rng.integers(n))]
    with torch.no_grad():
        nearest = _cumulative_distances(Y[chosen], Y)[0]
        to_landmarks = [nearest]
        for _ in range(m - 1):
            nxt = int(torch.argmax(nearest))
            chosen.append(nxt)
            d = _cumulative_distances(Y[[nxt]], Y)[0]
            to_landmarks.append(d)
            nearest = torch.minimum(nearest, d)
    DL = torch.stack(to_landmarks, 1).numpy()  # (N, m) distances to the landmarks
    Dmm = DL[chosen]  # (m, m)
    Dmm = (Dmm + Dmm.T) / 2
    emb, vals = classical_mds(Dmm, dims)
    # Triangulate every point from its squared distances to the landmarks.
    pinv = emb / vals  # (m, r): rows v_i / sqrt(lambda_i)
    mean_sq = (Dmm**2).mean(0)
    return -0.5 * (DL**2 - mean_sq) @ pinv
