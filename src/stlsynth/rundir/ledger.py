"""The ledger of a run folder, ``artifacts.json``: the SHA-256 of every artifact and the
configuration hash it was computed for, written before the file and checked on every read
(see :mod:`stlsynth.rundir`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import StlsynthError
from stlsynth.hashing import content_hash
from stlsynth.io import atomic_write_bytes, load_npz_bytes, npz_bytes
from stlsynth.rundir.artifacts import stage_of

__all__ = [
    "LEDGER",
    "read_artifact",
    "read_json_artifact",
    "read_npz_artifact",
    "verify_artifact",
    "write_artifact",
    "write_json_artifact",
    "write_npz_artifact",
]

LEDGER = "artifacts.json"
"""The file of a run folder that records the hash of every artifact."""


def _parse_json(data: bytes) -> tuple[Any, str | None]:
    """The JSON value of ``data``, or why it is not JSON (a one-line reason)."""
    try:
        return json.loads(data.decode()), None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        return None, f"not valid JSON: {' '.join(str(exc).split())}"


def _read_ledger(run_dir: Path) -> dict[str, list[dict]]:
    """``name -> versions`` (each ``{"sha256", "key"}``, newest first) of ``run_dir``."""
    path = run_dir / LEDGER
    if not path.is_file():
        return {}
    raw, problem = _parse_json(path.read_bytes())
    problem = problem or _ledger_problem(raw)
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


def artifact_name(run_dir: Path, name: str | Path) -> str:
    """``name`` as the ledger spells it: a POSIX path relative to ``run_dir``."""
    path = Path(name)
    if path.is_absolute():
        path = path.relative_to(run_dir.absolute())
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
    run_dir, name = Path(run_dir), artifact_name(Path(run_dir), name)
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
    name = artifact_name(run_dir, name)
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
    return _verified(Path(run_dir), artifact_name(Path(run_dir), name))[1]


def _verified(run_dir: Path, name: str) -> tuple[bytes, str | None]:
    """The content of ``run_dir/name`` and its recorded key, once checked."""
    path, stage = run_dir / name, stage_of(name)
    if not path.is_file():
        what = "is not a file" if path.exists() else "does not exist"
        raise StlsynthError(f"{path} {what}: run the {stage} stage first")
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
    obj, problem = _parse_json(read_artifact(run_dir, name, key))
    if problem is None and not isinstance(obj, dict):
        problem = "not a JSON object"
    if problem is not None:
        raise StlsynthError(f"{Path(run_dir) / name} is {problem}")
    return obj


def read_npz_artifact(
    run_dir: str | Path, name: str | Path, key: str | None = None
) -> dict[str, np.ndarray]:
    """A verified ``.npz`` artifact's arrays (read without pickle); raises as
    :func:`read_artifact` does, or when the content is not an ``.npz`` archive."""
    return load_npz_bytes(read_artifact(run_dir, name, key), Path(run_dir) / name)
