"""The experiment's stages, each reading the artifacts of the ones before from a run
folder (:class:`~stlsynth.rundir.RunDir`) and writing its own.

The stages, in order (:data:`PIPELINE`): solve (Algorithm 1, lines 1-4), cluster
(Algorithm 1, X-means), classify (Algorithm 2), train (Algorithms 3 and 4), refine and
ablation (beyond the paper), evaluate (section V), report. Each is a module of this package with
``run(config, rundir, *, force=False, progress=None) -> result`` and a
:class:`~stlsynth.stages.base.Stage` named ``STAGE``; :func:`run` and the command line
only compose them. A new stage is a module that declares its ``STAGE``, and its name in
:data:`ORDER`.

Shared pieces: :mod:`~stlsynth.stages.training` (a set of controllers trained, in worker
processes or not), :mod:`~stlsynth.stages.robustness` (every controller on every
instance), :mod:`~stlsynth.stages.policies` (:func:`load_policy`,
:func:`training_seconds`),
:mod:`~stlsynth.stages.common` (artifacts and results of earlier stages),
:mod:`~stlsynth.stages.seeds` (:func:`run_seeds`: the experiment over several training
seeds).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from stlsynth.config import ExperimentConfig
from stlsynth.rundir import RunDir, locked
from stlsynth.stages.base import Argument, Bars, Folder, Stage, checked
from stlsynth.stages.policies import POLICIES, load_policy, training_seconds
from stlsynth.stages.seeds import run_seeds

__all__ = [
    "ORDER",
    "PIPELINE",
    "POLICIES",
    "Argument",
    "Stage",
    "load_policy",
    "run",
    "run_seeds",
    "stage",
    "training_seconds",
]

ORDER = ("solve", "cluster", "classify", "train", "refine", "ablation", "evaluate", "report")
"""The stage modules of this package, in the order they run."""

PIPELINE: tuple[Stage, ...] = tuple(
    importlib.import_module(f"{__name__}.{name}").STAGE for name in ORDER
)
"""The stages, in the order they run."""


def stage(name: str) -> Stage:
    """The stage of :data:`PIPELINE` named ``name``.

    Raises
    ------
    ValueError
        For a name that is not one of them.
    """
    for s in PIPELINE:
        if s.name == name:
            return s
    raise ValueError(f"unknown stage {name!r} (known: {', '.join(s.name for s in PIPELINE)})")


@checked
@locked(create=True)
def run(
    config: ExperimentConfig, out: Folder, *, force: bool = False, progress: Bars | None = None
) -> Mapping[str, Any]:
    """Every stage of :data:`PIPELINE` in order, each skipped when its artifacts match the
    configuration; interrupted at any point, running it again continues where it stopped.

    Parameters
    ----------
    config
        The experiment, checked first (:func:`stlsynth.experiment.check_config`).
    out
        The run folder, created if it does not exist.
    force
        Recompute every stage.
    progress
        Makes the progress bars, ``progress(name, unit)``.

    Returns
    -------
    Mapping
        Stage name to its result, in order (``"report"``: the report's path).
    """
    rundir = RunDir(out)
    results = {s.name: s.run(config, rundir, force=force, progress=progress) for s in PIPELINE}
    return MappingProxyType(results)
