"""Data containers: :class:`Instances` and :class:`OptimalSet`.

Arrays are batch-first: ``x0`` (N, n_x), ``params`` (N, N_rows, width), ``X`` (N, T+1, n_x),
``U`` (N, T, n_u). An optimal set is stored as an ``.npz`` file (:mod:`stlsynth.io`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import StlsynthError
from stlsynth.io import load_npz, save_npz

__all__ = ["Instances", "OptimalSet"]


@dataclass(frozen=True)
class Instances:
    """Problem instances: initial states and environment parameters.

    Attributes
    ----------
    x0
        Initial states, shape (N, n_x).
    params
        Environment parameters, shape (N, N_rows, width): one row per object, laid out
        by the scenario's environment schema (``Scenario.environment``).
    index
        The instance numbers (which seed each was drawn from), shape (N,).
    """

    x0: np.ndarray
    params: np.ndarray
    index: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.x0)
        if self.x0.ndim != 2 or self.params.ndim != 3 or len(self.params) != n:
            raise StlsynthError(
                f"Instances need x0 (N, n_x) and params (N, N_rows, width); got {self.x0.shape} "
                f"and {self.params.shape}"
            )
        if self.index.shape != (n,):
            raise StlsynthError(f"Instances.index must have shape ({n},), got {self.index.shape}")

    def __len__(self) -> int:
        return len(self.x0)

    def __getitem__(self, item: Any) -> Instances:
        sel = np.arange(len(self))[item]
        sel = np.atleast_1d(sel)
        return Instances(self.x0[sel], self.params[sel], self.index[sel])

    @staticmethod
    def concatenate(parts: Sequence[Instances]) -> Instances:
        """Join instance sets in order."""
        return Instances(
            np.concatenate([p.x0 for p in parts]),
            np.concatenate([p.params for p in parts]),
            np.concatenate([p.index for p in parts]),
        )


@dataclass(frozen=True)
class OptimalSet:
    """Solutions of the optimal-control problem (paper eq. (12)), one row per instance.

    Attributes
    ----------
    index
        Instance numbers, shape (N,).
    x0, params
        The instances, shapes (N, n_x) and (N, N_rows, width).
    X, U
        States (N, T+1, n_x), the rollout of ``U`` from ``x0``; controls (N, T, n_u).
    robustness
        Exact robustness of ``X``, recomputed on the rollout (not the solver's smooth value).
    control_cost
        ``sum_k g(x_k, u_k)`` without any smoothing epsilon, shape (N,).
    objective
        ``-robustness + gamma * control_cost``, shape (N,).
    status
        The solver's status of the kept solution (e.g. ``Solve_Succeeded``), or
        ``error: <message>`` when every start failed; shape (N,), strings.
    failed
        True where no start produced a usable solution (X and U are then zeros/NaN-free
        placeholders and must not be used), shape (N,).
    iterations
        Solver iterations of the kept solution, shape (N,).
    solve_time
        Wall time spent on the instance, all starts, in seconds, shape (N,).
    method
        The solver that produced the kept solution, shape (N,), strings.
    start
        The initial guess the kept solution came from, shape (N,), strings.
    """

    index: np.ndarray
    x0: np.ndarray
    params: np.ndarray
    X: np.ndarray
    U: np.ndarray
    robustness: np.ndarray
    control_cost: np.ndarray
    objective: np.ndarray
    status: np.ndarray
    failed: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    method: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    @property
    def satisfied(self) -> np.ndarray:
        """Exact robustness > 0 and not failed, shape (N,)."""
        return (self.robustness > 0) & ~self.failed

    @property
    def instances(self) -> Instances:
        """The instances these solutions solve."""
        return Instances(self.x0, self.params, self.index)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fields as a dict of arrays (string fields as unicode arrays)."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> OptimalSet:
        """Inverse of :meth:`to_arrays`; raises when a field is missing."""
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in arrays]
        if missing:
            raise StlsynthError(f"optimal set is missing fields {missing}")
        return cls(**{n: arrays[n] for n in names})

    @classmethod
    def concatenate(cls, parts: Sequence[OptimalSet]) -> OptimalSet:
        """Join solution sets in order."""
        if not parts:
            raise StlsynthError("cannot concatenate an empty list of optimal sets")
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    def sorted(self) -> OptimalSet:
        """The same rows ordered by instance number."""
        order = np.argsort(self.index, kind="stable")
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name)[order] for f in fields(self)}
        )

    def save(self, path: str | Path) -> None:
        """Write to an ``.npz`` file atomically."""
        save_npz(Path(path), self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> OptimalSet:
        """Read a file written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise StlsynthError(f"optimal set file {str(path)!r} does not exist")
        return cls.from_arrays(load_npz(path))
