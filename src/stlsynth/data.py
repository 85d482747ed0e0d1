"""Data containers and their storage: :class:`Instances`, :class:`OptimalSet`, and a sharded
store with a manifest that makes long stages resumable.

Arrays are batch-first: ``x0`` (N, n_x), ``params`` (N, N_obs, 3), ``X`` (N, T+1, n_x),
``U`` (N, T, n_u). Files are ``.npz`` written atomically (a temporary file, then
``os.replace``) and read with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import ConfigError, StlsynthError

__all__ = [
    "Instances",
    "OptimalSet",
    "ShardStore",
    "atomic_write_bytes",
    "atomic_write_text",
    "instance_rng",
    "save_npz",
    "stable_hash",
]


def instance_rng(seed: int, stage: str, index: int) -> np.random.Generator:
    """The random generator of item ``index`` of ``stage``, derived from the run's ``seed``.

    A resumed or parallel run draws exactly what a serial one draws, because no item's
    randomness depends on the order in which items are processed.
    """
    return np.random.default_rng([int(seed), zlib.crc32(stage.encode()), int(index)])


def stable_hash(obj: Any) -> str:
    """A short hash of a JSON-serialisable object, stable across processes and runs."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays to an ``.npz`` file atomically (readable without pickle)."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@dataclass(frozen=True)
class Instances:
    """Problem instances: initial states and environment parameters.

    Attributes
    ----------
    x0
        Initial states, shape (N, n_x).
    params
        Environment parameters, shape (N, N_obs, 3): one row ``[c1, c2, r]`` per obstacle.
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
                f"Instances need x0 (N, n_x) and params (N, N_obs, 3); got {self.x0.shape} "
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
        The instances, shapes (N, n_x) and (N, N_obs, 3).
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
        return cls.from_arrays(_load_npz(path))


class ShardStore:
    """A folder of result shards with a JSON manifest, for resumable stages.

    Shard ``i`` holds items ``i * shard_size`` to ``(i + 1) * shard_size - 1``. The manifest
    records the configuration hash the shards were computed for; opening the folder with
    another hash raises :class:`~stlsynth.errors.ConfigError` rather than mixing results.

    Parameters
    ----------
    folder
        Where the shards and ``manifest.json`` live (created if missing).
    config_hash
        Hash of everything that determines the results (see :func:`stable_hash`).
    n_items, shard_size
        How many items the stage produces and how many go in one shard.
    """

    def __init__(self, folder: str | Path, config_hash: str, n_items: int, shard_size: int):
        if n_items <= 0:
            raise ConfigError(f"n must be > 0, got {n_items}")
        if shard_size <= 0:
            raise ConfigError(f"shard_size must be > 0, got {shard_size}")
        self.folder = Path(folder)
        self.config_hash = config_hash
        self.n_items = n_items
        self.shard_size = shard_size
        self.folder.mkdir(parents=True, exist_ok=True)
        manifest = self._read_manifest()
        if manifest is not None:
            old = (manifest.get("config_hash"), manifest.get("shard_size"))
            if old != (config_hash, shard_size):
                raise ConfigError(
                    f"{self.folder} holds shards for another configuration "
                    f"(hash {old[0]}, shard size {old[1]}); use a new folder or --force"
                )
            self._done = {int(k): v for k, v in manifest.get("shards", {}).items()}
        else:
            self._done = {}
            self._write_manifest()

    @property
    def n_shards(self) -> int:
        """Number of shards of the whole stage."""
        return -(-self.n_items // self.shard_size)

    def shard_items(self, shard: int) -> range:
        """The item numbers of ``shard``."""
        lo = shard * self.shard_size
        return range(lo, min(lo + self.shard_size, self.n_items))

    def done(self) -> set[int]:
        """Shards whose files exist and are listed in the manifest."""
        return {s for s, name in self._done.items() if (self.folder / name).is_file()}

    def pending(self) -> list[int]:
        """Shards still to compute, in order."""
        done = self.done()
        return [s for s in range(self.n_shards) if s not in done]

    def complete(self) -> bool:
        """Whether every shard is done."""
        return not self.pending()

    def write(self, shard: int, arrays: dict[str, np.ndarray]) -> None:
        """Store one shard atomically, then record it in the manifest."""
        name = f"shard-{shard:05d}.npz"
        save_npz(self.folder / name, arrays)
        self._done[shard] = name
        self._write_manifest()

    def read(self, shard: int) -> dict[str, np.ndarray]:
        """The arrays of one finished shard."""
        return _load_npz(self.folder / self._done[shard])

    def read_all(self, shards: Iterable[int] | None = None) -> list[dict[str, np.ndarray]]:
        """The arrays of the given (default: all done) shards, in shard order."""
        return [self.read(s) for s in sorted(self.done() if shards is None else shards)]

    def _read_manifest(self) -> dict | None:
        path = self.folder / "manifest.json"
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise StlsynthError(f"{path} is not valid JSON: {exc}") from None

    def _write_manifest(self) -> None:
        manifest = {
            "config_hash": self.config_hash,
            "n_items": self.n_items,
            "shard_size": self.shard_size,
            "shards": {str(k): v for k, v in sorted(self._done.items())},
        }
        atomic_write_text(self.folder / "manifest.json", json.dumps(manifest, indent=1))
