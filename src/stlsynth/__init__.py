"""stlsynth: neural-network controllers that satisfy Signal Temporal Logic specifications.

The STL toolkit lives in :mod:`stlsynth.stl`; the dynamics in :mod:`stlsynth.systems`; the
:class:`~stlsynth.models.Controller` contract, the controllers, the policies and their
closed-loop :func:`~stlsynth.models.rollout` in :mod:`stlsynth.models`; training in
:mod:`stlsynth.training`; the experiment's stages and :func:`run`, which runs them all, in
:mod:`stlsynth.stages`, their run folder in :mod:`stlsynth.rundir`; the errors bad input
raises in :mod:`stlsynth.errors`.
See ``docs/architecture.md`` for how the pieces fit.

Importing the package imports neither torch nor CasADi: :mod:`stlsynth.stl` and
:func:`run` are imported when first used, so that ``import stlsynth.config`` stays light.
"""

from typing import Any

from stlsynth.errors import ConfigError, SignalError, SpecError, StlsynthError
from stlsynth.version import __version__

__all__ = [
    "ConfigError",
    "SignalError",
    "SpecError",
    "StlsynthError",
    "__version__",
    "run",
    "stl",
]


def __getattr__(name: str) -> Any:
    """:mod:`stlsynth.stl` and :func:`stlsynth.run` (:func:`stlsynth.stages.run`), imported
    when first used."""
    if name == "stl":
        import stlsynth.stl as stl

        return stl
    if name == "run":
        from stlsynth.stages import run

        return run
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
