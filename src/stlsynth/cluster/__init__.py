"""Trajectory features (paper Algorithm 1), X-means clustering with BIC, AIC and MIC, and
the signatures of trajectories under their specification.

The package exports the public names of its three modules, as each module's ``__all__``
lists them.
"""

from stlsynth.cluster import features, signatures, xmeans
from stlsynth.cluster.features import *  # noqa: F403 - the module's __all__, re-exported
from stlsynth.cluster.signatures import *  # noqa: F403 - the module's __all__, re-exported
from stlsynth.cluster.xmeans import *  # noqa: F403 - the module's __all__, re-exported

__all__ = [*features.__all__, *signatures.__all__, *xmeans.__all__]
