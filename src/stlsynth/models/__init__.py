"""Neural networks of the method: the classifier, the RNN controller, and policies."""

from stlsynth.models.controller import RNNController
from stlsynth.models.deepsets import DeepSetsClassifier, Normalizer
from stlsynth.models.policy import (
    Policy,
    SinglePolicy,
    SwitchingPolicy,
    best_controllers,
    rollout,
)

__all__ = [
    "DeepSetsClassifier",
    "Normalizer",
    "Policy",
    "RNNController",
    "SinglePolicy",
    "SwitchingPolicy",
    "best_controllers",
    "rollout",
]
