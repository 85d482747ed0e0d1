"""Data containers and their storage: :class:`Instances`, :class:`OptimalSet`, and a sharded
store with a manifest that makes long stages resumable and records each shard's SHA-256
and instance numbers.

Arrays are batch-first: ``x0`` (N, n_x), ``params`` (N, N_rows, width), ``X`` (N, T+1, n_x),
``U`` (N, T, n_u). Files are ``.npz`` written atomically (a temporary file, then
``os.replace``) with the permissions the umask allows, and read with ``allow_pickle=False``;
content that is not a readable archive raises a one-line error naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import numbers
import os
import secrets
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import ConfigError, StlsynthError

__all__ = [
    "SHARD_MANIFEST",
    "Instances",
    "OptimalSet",
    "ShardStore",
    "atomic_write_bytes",
    "atomic_write_text",
    "content_hash",
    "instance_rng",
    "load_npz",
    "load_npz_bytes",
    "npz_bytes",
    "save_npz",
    "stable_hash",
]

SHARD_MANIFEST = "manifest.json"
"""The file of a :class:`ShardStore`'s folder that records its shards."""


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


def content_hash(data: bytes) -> str:
    """The SHA-256 of ``data``, as 64 hexadecimal digits (what run folders record)."""
    return hashlib.sha256(data).hexdigest()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, whole.

    The file is created with mode ``0o666`` less the process's umask, as ``open`` would.
    """
    path = Path(path)
    _check_writable_place(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _new_temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _check_writable_place(path: Path) -> None:
    """Refuse, naming it, a folder (or other non-file) where the file ``path`` is to go."""
    if path.exists() and not path.is_file():
        raise StlsynthError(f"{path} is not a file but must become one: move or delete it")


def _new_temporary(path: Path) -> tuple[int, Path]:
    """A new, empty, hidden file next to ``path`` (unlike ``mkstemp``, the umask applies)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:  # pragma: no cover - 64 random bits collide
            continue


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The content of an ``.npz`` file holding ``arrays`` (readable without pickle)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays to an ``.npz`` file atomically (readable without pickle)."""
    atomic_write_bytes(Path(path), npz_bytes(arrays))


# What numpy and zipfile raise on damaged archives (found by fuzzing truncated, scribbled and
# random content; see tests/test_data.py).
_UNREADABLE = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    IndexError,
    TypeError,
    OverflowError,
    MemoryError,
    RuntimeError,  # zipfile: "encrypted, password required"; NotImplementedError is one
    SyntaxError,
    struct.error,
    tokenize.TokenError,
    zipfile.BadZipFile,
    zlib.error,
)


def load_npz_bytes(data: bytes, source: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file's content, read without pickle.

    Raises
    ------
    StlsynthError
        One line naming ``source`` when ``data`` is not a readable ``.npz`` archive.
    """
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError("it holds a single array, not named arrays")
        with loaded as npz:
            return {k: npz[k] for k in npz.files}
    except _UNREADABLE as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
    raise StlsynthError(f"{source} is not a readable .npz archive: {reason}")


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file (see :func:`load_npz_bytes`)."""
    return load_npz_bytes(Path(path).read_bytes(), path)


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


class ShardStore:
    """A folder of result shards with a JSON manifest, for resumable stages.

    Shard ``i`` holds items ``i * shard_size`` to ``(i + 1) * shard_size - 1``. The manifest
    records the configuration hash the shards were computed for and, for every shard, its
    file, the SHA-256 of its content and its item numbers. Opening the folder with another
    hash raises :class:`~stlsynth.errors.ConfigError` rather than mixing results; a shard
    whose content or items differ from the manifest is refused when read.

    Parameters
    ----------
    folder
        Where the shards and ``manifest.json`` live (created if missing).
    config_hash
        Hash of everything that determines the results (see :func:`stable_hash`).
    n_items, shard_size
        How many items the stage produces and how many go in one shard.

    Raises
    ------
    TypeError, ValueError
        When ``n_items`` or ``shard_size`` is not an integer, or not positive.
    ConfigError
        When the folder holds shards for another configuration hash or shard size.
    StlsynthError
        When the manifest is unreadable or malformed; the message names the file.
    """

    def __init__(self, folder: str | Path, config_hash: str, n_items: int, shard_size: int):
        for name, value in (("n_items", n_items), ("shard_size", shard_size)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise TypeError(f"{name} must be an integer, got {value!r}")
            if value <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.folder = Path(folder)
        self.config_hash = config_hash
        self.n_items = n_items
        self.shard_size = shard_size
        if self.folder.exists() and not self.folder.is_dir():
            raise StlsynthError(f"{self.folder} is not a folder but must be one: move or delete it")
        self.folder.mkdir(parents=True, exist_ok=True)
        manifest = self._read_manifest()
        if manifest is None:
            self._done: dict[int, dict] = {}
            self._write_manifest()
            return
        old = (manifest["config_hash"], manifest["shard_size"])
        if old != (config_hash, shard_size):
            raise ConfigError(
                f"{self.folder} holds shards for another configuration "
                f"(hash {old[0]}, shard size {old[1]}): use another folder, or recompute "
                "the stage, which deletes them"
            )
        self._done = manifest["shards"]

    @property
    def manifest_path(self) -> Path:
        """The manifest file."""
        return self.folder / SHARD_MANIFEST

    @property
    def n_shards(self) -> int:
        """Number of shards of the whole stage."""
        return -(-self.n_items // self.shard_size)

    def shard_items(self, shard: int) -> range:
        """The item numbers of ``shard``."""
        lo = shard * self.shard_size
        return range(lo, min(lo + self.shard_size, self.n_items))

    def done(self) -> set[int]:
        """Shards listed in the manifest whose files exist and hold every item of the shard.

        A shard written when ``n_items`` was smaller lacks items and counts as pending.
        """
        return {
            s
            for s, entry in self._done.items()
            if s < self.n_shards
            and len(entry["index"]) >= len(self.shard_items(s))
            and (self.folder / entry["file"]).is_file()
        }

    def pending(self) -> list[int]:
        """Shards still to compute, in order."""
        done = self.done()
        return [s for s in range(self.n_shards) if s not in done]

    def complete(self) -> bool:
        """Whether every shard is done."""
        return not self.pending()

    def write(self, shard: int, arrays: dict[str, np.ndarray]) -> None:
        """Store one shard atomically, then record its file, hash and items in the manifest.

        ``arrays["index"]`` must be the item numbers of ``shard``, in order.
        """
        items = list(self.shard_items(shard))
        if _index_list(arrays) != items:
            raise StlsynthError(
                f"shard {shard} must hold items {_describe(items)}, "
                f"got {_describe(_index_list(arrays))}"
            )
        name = _shard_name(shard)
        data = npz_bytes(arrays)
        atomic_write_bytes(self.folder / name, data)
        self._done[shard] = {"file": name, "sha256": content_hash(data), "index": items}
        self._write_manifest()

    def read(self, shard: int) -> dict[str, np.ndarray]:
        """The arrays of one finished shard, checked against the manifest.

        Raises
        ------
        StlsynthError
            Naming the file, when its SHA-256 or its item numbers differ from the manifest's.
        """
        entry = self._done[shard]
        path = self.folder / entry["file"]
        data = path.read_bytes()
        if content_hash(data) != entry["sha256"]:
            raise StlsynthError(
                f"{path} does not match the SHA-256 that {self.manifest_path.name} records "
                "for it (changed or damaged): recompute the stage or delete the file"
            )
        arrays = load_npz_bytes(data, path)
        if _index_list(arrays) != entry["index"]:
            raise StlsynthError(
                f"{path} holds items {_describe(_index_list(arrays))}, not the items "
                f"{_describe(entry['index'])} of shard {shard}: recompute the stage or "
                "delete the file"
            )
        return arrays

    def read_all(self, shards: Iterable[int] | None = None) -> list[dict[str, np.ndarray]]:
        """The arrays of the given (default: all done) shards, in shard order."""
        return [self.read(s) for s in sorted(self.done() if shards is None else shards)]

    def _read_manifest(self) -> dict | None:
        path = self.manifest_path
        _check_writable_place(path)
        if not path.is_file():
            return None
        try:
            raw = json.loads(path.read_bytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            problem = f"not valid JSON: {' '.join(str(exc).split())}"
        else:
            problem = _manifest_problem(raw)
        if problem is not None:
            raise StlsynthError(
                f"{path} is not a shard manifest ({problem}): recompute the stage or delete "
                "the file"
            )
        raw["shards"] = {int(k): v for k, v in raw.get("shards", {}).items()}
        return raw

    def _write_manifest(self) -> None:
        head = {"config_hash": self.config_hash, "n_items": self.n_items}
        head["shard_size"] = self.shard_size
        rows = ",\n".join(
            f" {json.dumps(str(k))}: {json.dumps(v)}" for k, v in sorted(self._done.items())
        )
        text = json.dumps(head)[:-1] + ', "shards": {\n' + rows + "\n}}\n"
        atomic_write_text(self.manifest_path, text)


def _shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.npz"


def _index_list(arrays: dict[str, np.ndarray]) -> list:
    """The ``index`` array of a shard as a list (empty when absent or not 1-D)."""
    index = arrays.get("index")
    if isinstance(index, np.ndarray) and index.ndim == 1:
        return index.tolist()
    return []


def _describe(items: Sequence) -> str:
    """Item numbers for a message: ``4-7`` for a run, else the first few."""
    if not items:
        return "none"
    if list(items) == list(range(items[0], items[0] + len(items))):
        return f"{items[0]}-{items[-1]}" if len(items) > 1 else str(items[0])
    return "[" + ", ".join(map(str, items[:6])) + (", ...]" if len(items) > 6 else "]")


def _index_problem(index: Any, shard: int, shard_size: int) -> str | None:
    """Why ``index`` is not a run of the items of ``shard`` (None when it is)."""
    lo = shard * shard_size
    if not isinstance(index, list) or not 1 <= len(index) <= shard_size:
        return f"index is not a list of 1 to {shard_size} item numbers"
    if any(type(i) is not int for i in index) or index != list(range(lo, lo + len(index))):
        return f"index is not a run of the items of shard {shard} from {lo}"
    return None


def _entry_problem(key: str, entry: Any, shard_size: int) -> str | None:
    """Why a manifest's entry for shard ``key`` is malformed (None when it is not)."""
    if not (key.isascii() and key.isdigit() and len(key) < 10):
        return "not a shard number"
    name = _shard_name(int(key))
    if not isinstance(entry, dict):
        return "not an object"
    if entry.get("file") != name:
        return f"file is not {name}"
    sha = entry.get("sha256")
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        return "sha256 is not 64 hexadecimal digits"
    return _index_problem(entry.get("index"), int(key), shard_size)


def _manifest_problem(raw: Any) -> str | None:
    """Why a parsed manifest is malformed (None when it is not)."""
    if not isinstance(raw, dict):
        return f"a JSON {type(raw).__name__}, not an object"
    if not isinstance(raw.get("config_hash"), str):
        return "config_hash is not a string"
    size = raw.get("shard_size")
    if type(size) is not int or size <= 0:
        return "shard_size is not a positive integer"
    shards = raw.get("shards", {})
    if not isinstance(shards, dict):
        return "shards is not an object"
    for key, entry in shards.items():
        problem = _entry_problem(key, entry, size)
        if problem is not None:
            return f"shard {key!r}: {problem}"
    return None
