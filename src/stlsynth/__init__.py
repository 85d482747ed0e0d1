"""stlsynth: neural-network controllers that satisfy Signal Temporal Logic specifications.

The STL toolkit lives in :mod:`stlsynth.stl`; the errors bad input raises in
:mod:`stlsynth.errors`.
"""

from stlsynth import stl
from stlsynth.errors import ConfigError, SignalError, SpecError, StlsynthError

__version__ = "0.1.0"

__all__ = ["ConfigError", "SignalError", "SpecError", "StlsynthError", "__version__", "stl"]
