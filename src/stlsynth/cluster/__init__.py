"""Trajectory features (paper Algorithm 1) and X-means clustering with BIC, AIC and MIC.

The package exports the public names of its two modules, as each module's ``__all__``
lists them.
"""

from stlsynth.cluster import features, xmeans
from stlsynth.cluster.features import *  # noqa: F403 - the module's __all__, re-exported
from stlsynth.cluster.xmeans import *  # noqa: F403 - the module's __all__, re-exported

__all__ = [*features.__all__, *xmeans.__all__]
