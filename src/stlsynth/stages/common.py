"""What several stages share: the verified artifacts of earlier stages, the results a
folder already holds, and checkpoints of another configuration."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import TypeVar

import numpy as np

from stlsynth.checkpoints import load_module
from stlsynth.config import ExperimentConfig
from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError
from stlsynth.models import Model
from stlsynth.results import ControllerTraining, StageResult
from stlsynth.rundir import RunDir
from stlsynth.stages.keys import stage_key
from stlsynth.training import Demonstrations, best_epoch_path

__all__ = [
    "cluster_demonstrations",
    "controller_lines",
    "current_result",
    "drop_stale",
    "is_current",
    "load_trained",
    "previous_result",
    "read_optimal",
    "require",
]

log = logging.getLogger(__name__)

R = TypeVar("R", bound=StageResult)


def read_optimal(config: ExperimentConfig, rundir: RunDir) -> OptimalSet:
    """The verified optimal set of ``rundir``, solved for ``config``."""
    return OptimalSet.from_arrays(rundir.read_npz(rundir.optimal, stage_key(config, "solve")))


def current_result(
    rundir: RunDir, stage: str, cls: type[R], key: str, *artifacts: Path
) -> R | None:
    """The result of ``stage`` in ``rundir`` if it and ``artifacts`` exist and match ``key``.

    None when any is missing or is for another configuration (as a stage interrupted
    between its files leaves them); a file whose content is not the one recorded, or a
    summary that is not a ``cls``, is refused with a :class:`StlsynthError`.
    """
    summary = rundir.summary(stage)
    if not all(p.is_file() for p in (summary, *artifacts)):
        return None
    data = rundir.read_json(summary)
    if data.get("config_hash") != key:
        return None
    if any(rundir.verify(other) != key for other in artifacts):
        return None
    return cls.from_json(data)


def previous_result(rundir: RunDir, stage: str, cls: type[R], *, force: bool) -> R | None:
    """The verified result of an earlier run of ``stage``, whatever its configuration, or
    None if there is none; with ``force`` one that fails verification is ignored too."""
    if not rundir.summary(stage).is_file():
        return None
    try:
        return cls.from_json(rundir.read_json(rundir.summary(stage)))
    except StlsynthError:
        if force:
            return None
        raise


def is_current(path: Path, key: str) -> bool:
    """Whether the checkpoint ``path`` exists and was written for ``key`` (verified)."""
    return path.is_file() and load_module(path)[1].get("config_hash") == key


def load_trained(
    path: Path,
    kind: type[Model],
    keys: str | Collection[str] | None,
    stage: str,
    name: str | None = None,
) -> Model:
    """The module of the checkpoint ``path`` (verified), which ``stage`` wrote for one of
    ``keys`` (None: any configuration), under a name that matches the regular expression
    ``name`` (None: any name; a checkpoint that records no name passes).

    Raises
    ------
    StlsynthError
        One line naming the file when it is missing, not the one written, was trained
        for another configuration, or holds another controller (one copied over it).
    """
    module, meta, _ = load_module(path, kind=kind)
    wanted = {keys} if isinstance(keys, str) else keys
    if wanted is not None and meta.get("config_hash") not in wanted:
        raise StlsynthError(
            f"{path} was trained for another configuration: recompute the {stage} stage "
            "or delete the file"
        )
    recorded = meta.get("name")
    if name is not None and recorded is not None and not re.fullmatch(name, str(recorded)):
        raise StlsynthError(
            f"{path} holds the controller trained as {recorded!r}, not this file's: "
            f"recompute the {stage} stage or delete the file"
        )
    return module


def drop_stale(path: Path, key: str, *, force: bool = False) -> None:
    """Delete the checkpoint ``path`` (and its best epoch's file, :func:`best_epoch_path`)
    if it was written for another configuration (it cannot be resumed), or in any case with
    ``force``."""
    if path.is_file() and not force and not is_current(path, key):
        log.warning("%s was trained with another configuration; retraining", path)
        force = True
    if force:
        path.unlink(missing_ok=True)
        best_epoch_path(path).unlink(missing_ok=True)


def require(path: Path, stage: str) -> None:
    """Refuse to go on without the file ``path``, which ``stage`` writes.

    Raises
    ------
    StlsynthError
        When ``path`` does not exist.
    """
    if not path.is_file():
        what = "is not a file" if path.exists() else "does not exist"
        raise StlsynthError(f"{path} {what}: run the {stage} stage first")


def cluster_demonstrations(
    optimal: OptimalSet, labels: np.ndarray
) -> Callable[[int | None], Demonstrations]:
    """``cluster -> Demonstrations``: the satisfied optimal trajectories labelled ``cluster``
    (numbered from 1), or every satisfied one for ``None`` (the single controller); each of
    the mode of its cluster (its label, from 0: a satisfied trajectory is never left out)."""

    def of(cluster: int | None) -> Demonstrations:
        rows = optimal.satisfied & ((labels == cluster - 1) if cluster else True)
        arrays = (optimal.params[rows], optimal.X[rows], optimal.U[rows], labels[rows])
        return Demonstrations.of(*arrays)

    return of


def controller_lines(controllers: Mapping[str, ControllerTraining]) -> list[str]:
    """One line per trained controller, as the command line says of a stage's result."""
    return [
        f"{name}: {row.n_instances} instances, {row.epochs} epochs, "
        f"{row.train_time_s:.1f} s, satisfied {row.final_satisfied:.3f} (training sample)"
        for name, row in controllers.items()
    ]
