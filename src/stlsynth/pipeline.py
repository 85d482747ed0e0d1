"""Deprecated: the stages are the package :mod:`stlsynth.stages` (one module per stage).

Kept for one release: ``stlsynth.pipeline`` is that package under its former name, and
its former stage functions (``solve_stage``, ``cluster_stage``...) are the stages' ``run``
functions, which return the typed results of :mod:`stlsynth.results`.
"""

import sys
import warnings

from stlsynth import stages

warnings.warn(
    "stlsynth.pipeline is deprecated: use stlsynth.stages", DeprecationWarning, stacklevel=2
)
sys.modules[__name__] = stages
