"""The run folder: :class:`RunDir` knows every path in it, and its integrity (recorded
content hashes of the artifacts, and the folder's lock).

Layout of a run folder, with the :class:`RunDir` member that names each path::

    config.toml                                 config
    artifacts.json                              ledger (the SHA-256 of every artifact)
    .lock                                       lock_file (while a stage runs: its pid)
    solve/                                      shards (and their manifest.json)
    optimal.npz                                 optimal (the OptimalSet)
    clusters.npz                                clusters (labels, index, features)
    clusters.json, classify.json, train.json,   summary(stage) (the stage's result,
    refine.json, evaluate.json                      see stlsynth.results)
    evaluate.npz                                rollouts (the test rollouts of every policy)
    fig_<name>.png                              figure(name)
    report.md                                   report
    flown.npz                                   flights (the episodes flown step by step)
    seeds.json, seeds.md                        seeds, seeds_table (over several seeds)
    seeds/seed-<s>/                             seed_folder(s) (the run of seed s >= 2)
    logs/<name>.jsonl                           log(name) (one JSON line per epoch)
    models/single.safetensors                   controller("single")
    models/conditioned.safetensors              controller("conditioned") (train.conditioned)
    models/cluster-<c>.safetensors              controller("clustered", c)
    models/classifier.safetensors               classifier("clustered")
    models/refined/cluster-<c>.safetensors      controller("refined", c)
    models/refined/round<r>-cluster-<c>.safetensors   controller("refined", c, round=r)
    models/refined/classifier.safetensors       classifier("refined")

Every artifact a stage writes (``optimal.npz``, ``clusters.npz``, the JSON summaries,
``evaluate.npz``, the epoch logs) is recorded in the folder's ``artifacts.json``: its
SHA-256 and, where given, the configuration hash it was computed for. A stage reads an
artifact only through :func:`read_artifact` (or its JSON and ``.npz`` forms, which the
methods of :class:`RunDir` call), which refuses, in one line naming the file, one whose
content is not what was recorded, one never recorded (a folder of an older version:
recompute the stage) and one computed for another configuration. Deleting a refused
file, or recomputing the stage that writes it, recovers.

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
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, TypeVar

import numpy as np

from stlsynth.errors import StlsynthError
from stlsynth.hashing import content_hash
from stlsynth.io import atomic_write_bytes, load_npz_bytes, npz_bytes

__all__ = [
    "ARRAYS",
    "LEDGER",
    "LOCK",
    "SUMMARIES",
    "RunDir",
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

SUMMARIES = MappingProxyType(
    {
        "cluster": "clusters.json",
        "classify": "classify.json",
        "train": "train.json",
        "refine": "refine.json",
        "ablation": "ablation.json",
        "evaluate": "evaluate.json",
    }
)
"""The JSON summary (the result, see :mod:`stlsynth.results`) each stage writes."""

ARRAYS = MappingProxyType(
    {"solve": "optimal.npz", "cluster": "clusters.npz", "evaluate": "evaluate.npz"}
)
"""The ``.npz`` artifact each stage that has one writes."""

_POLICY_FOLDERS = MappingProxyType(
    {
        "clustered": "models",
        "refined": "models/refined",
        "ensemble": "models/ensemble",
        "random": "models/random",
    }
)


@dataclass(frozen=True)
class RunDir:
    """A run folder: every path in it, and its verified reads, recorded writes and lock.

    A path-like object (``Path(rundir)`` and ``open`` accept it), equal to another of the
    same folder. Nothing is created until something is written.

    Parameters
    ----------
    path
        The folder (a ``RunDir`` is accepted too).
    """

    path: Path

    def __init__(self, path: str | os.PathLike[str]):
        # Absolute, so that its paths name the same files whatever the working directory and
        # the ledger (which spells names relative to the folder) can tell them apart.
        object.__setattr__(self, "path", Path(path).absolute())

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)

    # ------------------------------------------------------------------------ the layout

    @property
    def config(self) -> Path:
        """``config.toml``: the configuration the folder's stages ran with."""
        return self.path / "config.toml"

    @property
    def ledger(self) -> Path:
        """``artifacts.json``: the SHA-256 of every artifact."""
        return self.path / LEDGER

    @property
    def lock_file(self) -> Path:
        """``.lock``: present while a stage runs, holding its process id."""
        return self.path / LOCK

    @property
    def shards(self) -> Path:
        """``solve/``: the solve stage's shards and their manifest."""
        return self.path / "solve"

    @property
    def optimal(self) -> Path:
        """``optimal.npz``: the solve stage's :class:`~stlsynth.data.OptimalSet`."""
        return self.path / ARRAYS["solve"]

    @property
    def clusters(self) -> Path:
        """``clusters.npz``: cluster labels (N,), instance numbers (N,), features (N, d)."""
        return self.path / ARRAYS["cluster"]

    @property
    def rollouts(self) -> Path:
        """``evaluate.npz``: the test instances and every policy's rollouts on them."""
        return self.path / ARRAYS["evaluate"]

    @property
    def flights(self) -> Path:
        """``flown.npz``: the test episodes flown step by step (the monitor's interval at
        every step, the backup's switches), when the evaluation flies any."""
        return self.path / "flown.npz"

    @property
    def report(self) -> Path:
        """``report.md``."""
        return self.path / "report.md"

    @property
    def seeds(self) -> Path:
        """``seeds.json``: each policy's figures over several training seeds (a
        :class:`~stlsynth.results.SeedsResult`)."""
        return self.path / "seeds.json"

    @property
    def seeds_table(self) -> Path:
        """``seeds.md``: the table of :attr:`seeds`."""
        return self.path / "seeds.md"

    def seed_folder(self, seed: int) -> Path:
        """``seeds/seed-<seed>``: the run folder of the repetition ``seed`` >= 2 (the first
        is this folder)."""
        if _number(seed, "seed") < 2:
            raise ValueError(f"the first seed's run is the folder itself, not seed {seed}")
        return self.path / "seeds" / f"seed-{seed}"

    def summary(self, stage: str) -> Path:
        """The JSON summary of ``stage`` (``"cluster"``: ``clusters.json``, ...).

        Raises
        ------
        ValueError
            For a stage that writes no summary.
        """
        if stage not in SUMMARIES:
            raise ValueError(
                f"stage {stage!r} writes no summary (those that do: {', '.join(SUMMARIES)})"
            )
        return self.path / SUMMARIES[stage]

    def figure(self, name: str) -> Path:
        """``fig_<name>.png``: a figure of the report (``"clusters"``, ``"training"``...)."""
        return self.path / f"fig_{_plain(name, 'figure')}.png"

    def log(self, name: str) -> Path:
        """``logs/<name>.jsonl``: the epoch log of the network ``name``."""
        return self.path / "logs" / f"{_plain(name, 'log')}.jsonl"

    def logs(self) -> list[Path]:
        """The epoch logs in the folder, sorted by name."""
        return sorted((self.path / "logs").glob("*.jsonl"))

    def controller(
        self, policy: str, cluster: int | None = None, *, round: int | None = None
    ) -> Path:
        """The checkpoint of a controller.

        Parameters
        ----------
        policy
            ``"single"`` (the single-RNN baseline; no ``cluster``), ``"conditioned"`` (the
            train stage's mode-conditioned controller, ``train.conditioned``; no
            ``cluster``), ``"clustered"`` (the train stage's controller of a cluster),
            ``"refined"`` (the refine stage's),
            ``"ensemble"`` or ``"random"`` (the ablation stage's, see
            :class:`~stlsynth.config.AblationConfig`).
        cluster
            The 1-based cluster number (cluster 1 is the largest); for ``"ensemble"`` the
            member's number.
        round
            ``"refined"`` only: the controller after refinement round ``round`` >= 1
            rather than the one the refined policy keeps.

        Raises
        ------
        ValueError
            For another policy, a cluster number or round that is missing, not a positive
            integer or not wanted.
        """
        if policy in ("single", "conditioned"):
            if cluster is not None or round is not None:
                raise ValueError(f"the {policy} controller has no cluster and no round")
            return self.path / "models" / f"{policy}.safetensors"
        folder = self._policy_folder(policy)
        role = "member" if policy == "ensemble" else "cluster"
        name = f"{role}-{_number(cluster, role)}"
        if round is not None:
            if policy != "refined":
                raise ValueError(f"only refined controllers have rounds, not {policy!r} ones")
            name = f"round{_number(round, 'round')}-{name}"
        return folder / f"{name}.safetensors"

    def classifier(self, policy: str = "clustered", *, partial: bool = False) -> Path:
        """The checkpoint of a policy's classifier (``"clustered"``: Algorithm 2's;
        ``"refined"``: the refine stage's); ``partial``: the refined one while it trains."""
        folder = self._policy_folder(policy)
        if partial and policy != "refined":
            raise ValueError("only the refined classifier is trained to a partial file")
        return folder / ("classifier.partial.safetensors" if partial else "classifier.safetensors")

    def _policy_folder(self, policy: str) -> Path:
        if policy not in _POLICY_FOLDERS:
            known = ", ".join(("single", "conditioned", *_POLICY_FOLDERS))
            raise ValueError(f"unknown policy {policy!r} (known: {known})")
        return self.path / _POLICY_FOLDERS[policy]

    # ------------------------------------------------------------------------- integrity

    def name_of(self, path: str | os.PathLike[str]) -> str:
        """``path`` as the ledger names it: POSIX, relative to the folder."""
        return _name(self.path, path)

    def stage_of(self, path: str | os.PathLike[str]) -> str:
        """The stage that writes the artifact ``path`` (see :func:`stage_of`)."""
        return stage_of(self.name_of(path))

    def read(self, path: str | os.PathLike[str], key: str | None = None) -> bytes:
        """:func:`read_artifact` of ``path`` (absolute, or relative to the folder)."""
        return read_artifact(self.path, path, key)

    def read_json(self, path: str | os.PathLike[str], key: str | None = None) -> dict:
        """:func:`read_json_artifact` of ``path``."""
        return read_json_artifact(self.path, path, key)

    def read_npz(self, path: str | os.PathLike[str], key: str | None = None) -> dict:
        """:func:`read_npz_artifact` of ``path``."""
        return read_npz_artifact(self.path, path, key)

    def verify(self, path: str | os.PathLike[str]) -> str | None:
        """:func:`verify_artifact` of ``path``: its recorded configuration hash."""
        return verify_artifact(self.path, path)

    def write(self, path: str | os.PathLike[str], data: bytes, key: str | None = None) -> None:
        """:func:`write_artifact` of ``data`` to ``path``."""
        write_artifact(self.path, path, data, key)

    def write_json(self, path: str | os.PathLike[str], obj: dict, key: str | None = None) -> None:
        """:func:`write_json_artifact` of ``obj`` to ``path``."""
        write_json_artifact(self.path, path, obj, key)

    def write_npz(
        self, path: str | os.PathLike[str], arrays: dict[str, np.ndarray], key: str | None = None
    ) -> None:
        """:func:`write_npz_artifact` of ``arrays`` to ``path``."""
        write_npz_artifact(self.path, path, arrays, key)

    def lock(self, *, create: bool = False) -> AbstractContextManager[None]:
        """:func:`run_lock` of the folder, for a ``with`` block."""
        return run_lock(self.path, create=create)


def _plain(name: str, what: str) -> str:
    """``name`` if it is a plain file name stem (no folder, not empty)."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"a {what} name must be a plain file name, got {name!r}")
    return name


def _number(value: int | None, what: str) -> int:
    """``value`` if it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")
    return value


def stage_of(name: str) -> str:
    """The stage that writes the artifact ``name`` (a path relative to the run folder)."""
    for table in (SUMMARIES, ARRAYS):
        for stage, file in table.items():
            if name == file:
                return stage
    if name == "flown.npz":
        return "evaluate"
    if name == "seeds.json":
        return "seeds"
    if name == "logs/classifier.jsonl":
        return "classify"
    if name.startswith("logs/refine"):
        return "refine"
    if name.startswith(("logs/ensemble-", "logs/random-")):
        return "ablation"
    return "train" if name.startswith("logs/") else "solve"


# ----------------------------------------------------------------------------- the ledger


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


def _name(run_dir: Path, name: str | Path) -> str:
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
    created = create and not run_dir.exists()
    if create:
        run_dir.mkdir(parents=True, exist_ok=True)
    elif not run_dir.is_dir():
        raise StlsynthError(f"run folder {run_dir} does not exist: run the solve stage first")
    path = (run_dir / LOCK).resolve()
    if path.exists() and not path.is_file():
        raise StlsynthError(f"{path} is not a file but must become one: move or delete it")
    if path in _held:
        fd, depth = _held[path]
        _held[path] = (fd, depth + 1)
    else:
        _held[path] = (_acquire(path), 1)
    failed = False
    try:
        yield
    except BaseException:
        failed = True
        raise
    finally:
        fd, depth = _held.pop(path)
        if depth > 1:
            _held[path] = (fd, depth - 1)
        else:
            path.unlink(missing_ok=True)  # before unlocking: see _acquire
            os.close(fd)
            if created and failed and not any(run_dir.iterdir()):
                run_dir.rmdir()  # a refused command leaves no empty folder behind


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
