"""Run-folder integrity: recorded content hashes of the artifacts, and the folder's lock.

Every artifact a stage writes (``optimal.npz``, ``clusters.npz``, the JSON summaries,
``evaluate.npz``, the epoch logs) is recorded in the folder's ``artifacts.json``: its
SHA-256 and, where given, the configuration hash it was computed for. A stage reads an
artifact only through :func:`read_artifact` (or its JSON and ``.npz`` forms), which
refuses, in one line naming the file, one whose content is not what was recorded, one
never recorded (a folder of an older version: recompute the stage) and one computed for
another configuration. Deleting a refused file, or recomputing the stage that writes it,
recovers.

A write records the new hash next to the current one before it replaces the file, and
drops the old one after, so an interrupted write leaves a file that is accepted: the old
content or the new.

Stages that write take the folder's lock, :func:`run_lock` (re-entrant within a process,
so that a stage can call others); a second process is refused with the holder's pid. The
lock is an advisory ``flock`` on ``.lock`` in the folder, which the system releases when
its holder dies: a lock file left by a killed process is taken over.
"""

from __future__ import annotations

import errno
import fcntl
import functools
import json
import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from stlsynth.data import atomic_write_bytes, content_hash, load_npz_bytes, npz_bytes
from stlsynth.errors import StlsynthError

__all__ = [
    "LEDGER",
    "LOCK",
    "locked",
    "read_artifact",
    "read_json_artifact",
    "read_npz_artifact",
    "run_lock",
    "stage_of",
    "verify_artifact",
    "write_artifact",
    "write_json_artifact",
    "write_npz_artifact",
]

log = logging.getLogger(__name__)

LEDGER = "artifacts.json"
"""The file of a run folder that records the hash of every artifact."""

LOCK = ".lock"
"""The lock file of a run folder."""

_STAGES = {
    "optimal.npz": "solve",
    "clusters.npz": "cluster",
    "clusters.json": "cluster",
    "classify.json": "classify",
    "logs/classifier.jsonl": "classify",
    "train.json": "train",
    "refine.json": "refine",
    "evaluate.json": "evaluate",
    "evaluate.npz": "evaluate",
}


def stage_of(name: str) -> str:
    """The stage that writes the artifact ``name`` (a path relative to the run folder)."""
    if name in _STAGES:
        return _STAGES[name]
    if name.startswith("logs/refine"):
        return "refine"
    return "train" if name.startswith("logs/") else "solve"


# ----------------------------------------------------------------------------- the ledger


def _read_ledger(run_dir: Path) -> dict[str, list[dict]]:
    """``name -> versions`` (each ``{"sha256", "key"}``, newest first) of ``run_dir``."""
    path = run_dir / LEDGER
    if not path.is_file():
        return {}
    try:
        raw = json.loads(path.read_bytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        problem = f"not valid JSON: {' '.join(str(exc).split())}"
    else:
        problem = _ledger_problem(raw)
    if problem is not None:
        raise StlsynthError(
            f"{path} is not a record of artifact hashes ({problem}): recompute the stages "
            "or delete the run folder"
        )
    return raw["files"]


def _ledger_problem(raw: Any) -> str | None:
    """Why a parsed ledger is malformed (None when it is not)."""
    if not isinstance(raw, dict) or not isinstance(raw.get("files"), dict):
        return "not an object with a files object"
    for name, versions in raw["files"].items():
        if not isinstance(versions, list) or not all(
            isinstance(v, dict)
            and isinstance(v.get("sha256"), str)
            and isinstance(v.get("key"), str | None)
            for v in versions
        ):
            return f"entry {name!r} is not a list of versions"
    return None


def _write_ledger(run_dir: Path, files: dict[str, list[dict]]) -> None:
    rows = ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in sorted(files.items()))
    atomic_write_bytes(run_dir / LEDGER, ('{"files": {\n' + rows + "\n}}\n").encode())


def _name(run_dir: Path, name: str | Path) -> str:
    """``name`` as the ledger spells it: a POSIX path relative to ``run_dir``."""
    path = Path(name)
    if path.is_absolute():
        path = path.relative_to(run_dir)
    return path.as_posix()


# -------------------------------------------------------------------------------- writing


def write_artifact(
    run_dir: str | Path, name: str | Path, data: bytes, key: str | None = None
) -> None:
    """Write ``data`` to ``run_dir/name`` atomically and record its SHA-256 (and ``key``).

    Call it holding :func:`run_lock`. Interrupted at any point, the file is left with
    content the ledger accepts (the old or the new).

    Parameters
    ----------
    run_dir
        The run folder.
    name
        The artifact, relative to ``run_dir`` (e.g. ``"clusters.json"``).
    data
        The file's content.
    key
        The configuration hash the content was computed for, checked by readers that
        pass one.
    """
    run_dir, name = Path(run_dir), _name(Path(run_dir), name)
    files = _read_ledger(run_dir)
    new = {"sha256": content_hash(data), "key": key}
    files[name] = [new, *(v for v in files.get(name, []) if v != new)]
    _write_ledger(run_dir, files)
    atomic_write_bytes(run_dir / name, data)
    files[name] = [new]
    _write_ledger(run_dir, files)


def write_json_artifact(
    run_dir: str | Path, name: str | Path, obj: dict, key: str | None = None
) -> None:
    """:func:`write_artifact` of ``obj`` as indented JSON."""
    write_artifact(run_dir, name, json.dumps(obj, indent=1).encode(), key)


def write_npz_artifact(
    run_dir: str | Path, name: str | Path, arrays: dict[str, np.ndarray], key: str | None = None
) -> None:
    """:func:`write_artifact` of ``arrays`` as an ``.npz`` file."""
    write_artifact(run_dir, name, npz_bytes(arrays), key)


# -------------------------------------------------------------------------------- reading


def read_artifact(run_dir: str | Path, name: str | Path, key: str | None = None) -> bytes:
    """The content of ``run_dir/name``, verified against the ledger.

    Parameters
    ----------
    run_dir, name
        The run folder and the artifact, relative to it.
    key
        When given, the configuration hash the artifact must have been computed for.

    Raises
    ------
    StlsynthError
        One line naming the file: it does not exist, it was never recorded, its content
        is not the recorded one, or it was computed for another configuration.
    """
    run_dir = Path(run_dir)
    name = _name(run_dir, name)
    data, recorded = _verified(run_dir, name)
    if key is not None and recorded != key:
        raise StlsynthError(
            f"{run_dir / name} was computed for another configuration: recompute the "
            f"{stage_of(name)} stage for this one"
        )
    return data


def verify_artifact(run_dir: str | Path, name: str | Path) -> str | None:
    """Raise as :func:`read_artifact` does unless ``run_dir/name`` is as recorded.

    Returns
    -------
    str or None
        The configuration hash recorded with the file's content.
    """
    return _verified(Path(run_dir), _name(Path(run_dir), name))[1]


def _verified(run_dir: Path, name: str) -> tuple[bytes, str | None]:
    """The content of ``run_dir/name`` and its recorded key, once checked."""
    path, stage = run_dir / name, stage_of(name)
    if not path.is_file():
        raise StlsynthError(f"{path} does not exist: run the {stage} stage first")
    data = path.read_bytes()
    versions = _read_ledger(run_dir).get(name)
    if not versions:
        raise StlsynthError(
            f"{path} has no recorded SHA-256 in {LEDGER} (written by an older version, or "
            f"by hand): recompute the {stage} stage or delete the file"
        )
    found = [v for v in versions if v["sha256"] == content_hash(data)]
    if not found:
        raise StlsynthError(
            f"{path} does not match the SHA-256 recorded when the {stage} stage wrote it "
            f"(changed or damaged): recompute the {stage} stage or delete the file"
        )
    return data, found[0]["key"]


def read_json_artifact(run_dir: str | Path, name: str | Path, key: str | None = None) -> dict:
    """A verified JSON artifact (an object), parsed.

    Raises
    ------
    StlsynthError
        As :func:`read_artifact`, or when the content is not a JSON object.
    """
    data = read_artifact(run_dir, name, key)
    try:
        obj = json.loads(data.decode())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise StlsynthError(f"{Path(run_dir) / name} is not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise StlsynthError(f"{Path(run_dir) / name} is not a JSON object")
    return obj


def read_npz_artifact(
    run_dir: str | Path, name: str | Path, key: str | None = None
) -> dict[str, np.ndarray]:
    """A verified ``.npz`` artifact's arrays (read without pickle); raises as
    :func:`read_artifact` does, or when the content is not an ``.npz`` archive."""
    return load_npz_bytes(read_artifact(run_dir, name, key), Path(run_dir) / name)


# -------------------------------------------------------------------------------- locking

_held: dict[Path, tuple[int, int]] = {}  # lock file -> (descriptor, depth) in this process

F = TypeVar("F", bound=Callable[..., Any])


@contextmanager
def run_lock(run_dir: str | Path, *, create: bool = False) -> Iterator[None]:
    """Hold the lock of ``run_dir`` for the ``with`` block (re-entrant in one process).

    Parameters
    ----------
    run_dir
        The run folder.
    create
        Create the folder if it does not exist (otherwise a missing folder is an error).

    Raises
    ------
    StlsynthError
        When another process holds the lock (the message gives its pid), or the folder
        does not exist and ``create`` is false.
    """
    run_dir = Path(run_dir)
    if create:
        run_dir.mkdir(parents=True, exist_ok=True)
    elif not run_dir.is_dir():
        raise StlsynthError(f"run folder {run_dir} does not exist: run the solve stage first")
    path = (run_dir / LOCK).resolve()
    if path in _held:
        fd, depth = _held[path]
        _held[path] = (fd, depth + 1)
    else:
        _held[path] = (_acquire(path), 1)
    try:
        yield
    finally:
        fd, depth = _held.pop(path)
        if depth > 1:
            _held[path] = (fd, depth - 1)
        else:
            path.unlink(missing_ok=True)  # before unlocking: see _acquire
            os.close(fd)


def locked(create: bool = False) -> Callable[[F], F]:
    """Decorate a stage ``f(config, run_dir, ...)`` to run holding :func:`run_lock`."""

    def decorate(stage: F) -> F:
        @functools.wraps(stage)
        def wrapper(config: Any, run_dir: str | Path, *args: Any, **kwargs: Any) -> Any:
            with run_lock(run_dir, create=create):
                return stage(config, run_dir, *args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def _acquire(path: Path) -> int:
    """Lock ``path`` for this process; its descriptor. The file then holds our pid.

    A holder deletes the file before it unlocks, so a lock taken on a file that is no
    longer at ``path`` is dropped and taken again on the new one.
    """
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            who = f"pid {holder}" if holder is not None else "another process"
            raise StlsynthError(
                f"run folder {path.parent} is in use by {who} (lock file {path.name}); wait "
                "for it to finish"
            ) from None
        if _is_at(fd, path):
            break
        os.close(fd)
    stale = _read_pid(fd)
    if stale is not None and stale != os.getpid():
        log.warning("run folder %s: taking over the lock of pid %d, gone", path.parent, stale)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _is_at(fd: int, path: Path) -> bool:
    """Whether the open file ``fd`` is still the file at ``path``."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def _read_pid(fd: int) -> int | None:
    """The pid a lock file holds, or None if it holds none."""
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isascii() and text.isdigit() else None
