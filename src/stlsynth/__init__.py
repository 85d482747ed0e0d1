"""stlsynth: neural-network controllers that satisfy Signal Temporal Logic specifications.

The STL toolkit lives in :mod:`stlsynth.stl`; the dynamics in :mod:`stlsynth.systems`; the
:class:`~stlsynth.models.Controller` contract, the controllers, the policies and their
closed-loop :func:`~stlsynth.models.rollout` in :mod:`stlsynth.models`; training in
:mod:`stlsynth.train`; the errors bad input raises in :mod:`stlsynth.errors`.
"""

from stlsynth import stl
from stlsynth.errors import ConfigError, SignalError, SpecError, StlsynthError

__version__ = "0.1.0"

__all__ = ["ConfigError", "SignalError", "SpecError", "StlsynthError", "__version__", "stl"]
