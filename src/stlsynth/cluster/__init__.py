"""Trajectory features (paper Algorithm 1) and X-means clustering with BIC, AIC and MIC."""

from stlsynth.cluster.features import (
    classical_mds,
    distance_features,
    landmark_mds,
    weight_factor,
)
from stlsynth.cluster.xmeans import (
    AIC,
    BIC,
    MIC,
    Criterion,
    PyclusteringBIC,
    XMeans,
    criterion_from_name,
    log_likelihood,
    separability,
)

__all__ = [
    "AIC",
    "BIC",
    "MIC",
    "Criterion",
    "PyclusteringBIC",
    "XMeans",
    "classical_mds",
    "criterion_from_name",
    "distance_features",
    "landmark_mds",
    "log_likelihood",
    "separability",
    "weight_factor",
]
