"""The contract of a stage module, and the progress bars stages open.

A stage is a module of :mod:`stlsynth.stages` that defines ``run`` and declares itself in
a :class:`Stage` named ``STAGE``::

    def run(config, rundir, *, force=False, progress=None, **options) -> Result
    STAGE = Stage(name="...", help="...", run=run, describe=describe, ...)

``run`` reads the artifacts of the stages before it from the run folder (a
:class:`~stlsynth.rundir.RunDir`, or a path), writes its own, returns its result (a
frozen dataclass, mostly those of :mod:`stlsynth.results`) and, unless ``force``, returns
the result already in the folder when it was computed for the same configuration.
``progress`` makes the progress bars: ``progress(name, unit) -> Progress`` (a
:class:`~stlsynth.progress.TqdmProgress` class fits), or None for none.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from stlsynth.config import KeyStep
from stlsynth.experiment import check_config
from stlsynth.progress import NullProgress, Progress
from stlsynth.rundir import RunDir

__all__ = ["Argument", "Bars", "Folder", "Stage", "epoch_callback", "progress_bar"]

Bars = Callable[[str, str], Progress]
"""What makes a stage's progress bars: ``progress(name, unit)`` is a new bar for ``name``
counting ``unit``."""

Folder = RunDir | str | os.PathLike[str]
"""A run folder, as a :class:`~stlsynth.rundir.RunDir` or a path."""


@dataclass(frozen=True)
class Argument:
    """An option of a stage's sub-command of the command line beyond those every stage has.

    Parameters
    ----------
    flag
        The option, e.g. ``"--controllers"``; its value is ``dest``.
    help
        What it does.
    type
        Converts the text given (None: kept as text).
    choices
        The values allowed (None: any).
    default
        The value when the option is not given.
    overrides
        ``"section.key"``: the option replaces that key of the configuration file (e.g.
        ``"solve.n"``) when given. Empty: the option is passed to the stage's ``run`` as
        the keyword ``dest``.
    """

    flag: str
    help: str
    type: Callable[[str], Any] | None = None
    choices: tuple[str, ...] | None = None
    default: Any = None
    overrides: str = ""

    @property
    def dest(self) -> str:
        """The option's name as a keyword: ``"--ray-address"`` -> ``"ray_address"``."""
        return self.flag.lstrip("-").replace("-", "_")


@dataclass(frozen=True)
class Stage:
    """What the pipeline and the command line know of a stage.

    Parameters
    ----------
    name
        The stage's name: its sub-command, its key in the results of
        :func:`stlsynth.stages.run`.
    help
        One line on what it does.
    run
        ``run(config, rundir, *, force=False, progress=None, **options) -> result``.
    describe
        ``describe(result, config, rundir) -> str``: the lines the command line prints
        after the stage ran.
    description
        A paragraph for the sub-command's help (default: ``help``).
    folder_help
        What the run folder given to the sub-command must hold.
    force_help
        The help of its ``--force`` option; None for a stage without one.
    arguments
        Its further options.
    creates_folder
        Whether the stage starts a run folder (the first stage): its sub-command takes
        the folder as ``--out`` and a configuration file, not the folder's own.
    sections
        The configuration's sections that the stage reads first: their fields enter the
        cache keys from this stage on (:func:`stlsynth.stages.keys.stage_key`).
    part
        The name of a part of the stage keyed on its own before the stage (a shard of
        the solve stage, a round of the refine stage): the ``sections`` enter the keys
        there, and the stage's key follows it. None: no such part.
    result
        The type of the stage's result, a :class:`~stlsynth.results.StageResult` whose
        ``artifact`` is the summary it writes (see :meth:`stlsynth.rundir.RunDir.summary`);
        None for a stage that writes none.
    """

    name: str
    help: str
    run: Callable[..., Any]
    describe: Callable[[Any, Any, Any], str]
    description: str = ""
    folder_help: str = "run folder"
    force_help: str | None = "recompute even if up to date"
    arguments: tuple[Argument, ...] = ()
    creates_folder: bool = False
    sections: tuple[str, ...] = ()
    part: str | None = None
    result: type | None = None

    def __post_init__(self) -> None:
        stage = getattr(self.result, "stage", self.name)
        if stage != self.name:
            raise ValueError(f"stage {self.name!r} declares the result of stage {stage!r}")

    def key_steps(self) -> tuple[KeyStep, ...]:
        """The links of the chain of cache keys that this stage adds, in order."""
        if self.part is None:
            return ((self.name, self.sections),)
        return ((self.part, self.sections), (self.name, ()))


def checked(run: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a stage's ``run(config, rundir, ...)`` to check ``config`` first
    (:func:`stlsynth.experiment.check_config`: its scenario's options, the plugins it
    names, this machine), so that a stage called from Python refuses what the command
    line refuses, before it touches the run folder."""

    @functools.wraps(run)
    def wrapper(config: Any, rundir: Any, *args: Any, **kwargs: Any) -> Any:
        check_config(config)
        return run(config, rundir, *args, **kwargs)

    return wrapper


@contextmanager
def progress_bar(progress: Bars | None, name: str, unit: str) -> Iterator[Progress]:
    """A bar of ``progress`` for the ``with`` block (a :class:`NullProgress` when None),
    closed at its end if it has a ``close`` method."""
    bar = NullProgress() if progress is None else progress(name, unit)
    try:
        yield bar
    finally:
        close = getattr(bar, "close", None)
        if callable(close):
            close()


def epoch_callback(bar: Progress) -> Callable[[int, int, dict], None]:
    """``progress(epoch, epochs, info)`` for the fit functions, moving ``bar``."""
    return lambda epoch, epochs, info: bar.update(epoch, epochs, **info)
