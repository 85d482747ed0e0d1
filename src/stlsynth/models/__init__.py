"""Neural networks of the method: the :class:`Controller` contract and its RNN controller,
the mode-conditioned controller (one network told the cluster), the classifier, the
policies built from controllers and their selection rules, and :func:`rollout`, which runs
a controller or a policy in closed loop on a system.

A new controller is a subclass of :class:`Controller` (registered by its class statement,
see :mod:`stlsynth.models.base`); every function here and in :mod:`stlsynth.training` and
:mod:`stlsynth.checkpoints` accepts it.
"""

from stlsynth.models.base import KINDS, Controller, Model, controller_class
from stlsynth.models.conditioned import ModeConditionedController
from stlsynth.models.controller import EnvironmentRNN, RNNController, rnn_arguments
from stlsynth.models.deepsets import DeepSetsClassifier, Normalizer
from stlsynth.models.policy import (
    ClassifierSwitch,
    Policy,
    SimulateSelect,
    SinglePolicy,
    rollout,
)
from stlsynth.models.selection import (
    Objective,
    Robustness,
    SelectionRule,
    best_controllers,
    selection_rule,
)

__all__ = [
    "KINDS",
    "ClassifierSwitch",
    "Controller",
    "DeepSetsClassifier",
    "EnvironmentRNN",
    "ModeConditionedController",
    "Model",
    "Normalizer",
    "Objective",
    "Policy",
    "RNNController",
    "Robustness",
    "SelectionRule",
    "SimulateSelect",
    "SinglePolicy",
    "best_controllers",
    "controller_class",
    "rnn_arguments",
    "rollout",
    "selection_rule",
]
