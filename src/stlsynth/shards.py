"""A sharded store with a manifest that makes long stages resumable and records each
shard's SHA-256 and item numbers."""

from __future__ import annotations

import json
import numbers
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.hashing import content_hash
from stlsynth.io import (
    atomic_write_bytes,
    atomic_write_text,
    check_writable_place,
    load_npz_bytes,
    npz_bytes,
)

__all__ = ["SHARD_MANIFEST", "ShardStore"]

SHARD_MANIFEST = "manifest.json"
"""The file of a :class:`ShardStore`'s folder that records its shards."""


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
        Hash of everything that determines the results (see :func:`stlsynth.hashing.stable_hash`).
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
        check_writable_place(path)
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
