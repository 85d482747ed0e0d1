"""Typed, validated configuration of an experiment; TOML in and out; the stages' cache keys.

A configuration file has one table per stage (``[scenario]``, ``[solve]`` with
``[solve.ipopt]`` and ``[solve.batched]``, ``[cluster]``, ``[classify]``, ``[train]``,
``[refine]``, ``[evaluate]``). Every key is checked: an unknown key, a value of the wrong
type, not finite or out of range raises :class:`~stlsynth.errors.ConfigError` of one line
naming the key, e.g. ``solve.ipopt.max_iter must be >= 1, got 0``. The ranges are declared
on the fields of the option classes (see :mod:`stlsynth.validation`), torch-free schemas of
:mod:`stlsynth.options`: reading a configuration imports neither torch nor the scenarios.
What depends on the scenario named, the plugins or the machine is checked by
:func:`stlsynth.experiment.check_config` where an experiment is loaded.

``[train]`` holds the keys of :class:`TrainConfig` and, beside them, those of its
``controller`` (:class:`~stlsynth.options.ControllerOptions`: ``epochs``, ``lr``, ``hidden``,
...): the options are nested in Python (``config.train.controller.epochs``) and flat in the
file (``[train] epochs = 30``), as the field declares (``nested(inline=True)``, see
:func:`~stlsynth.validation.nested`).

Every stage's cache key is derived from these classes by :func:`chained_key`, along the
sections each stage declares (:func:`stlsynth.stages.keys.stage_key`): a stage's key
covers the fields of its own sections and those of the stages before it, except the fields
declared not to affect the results (where or how fast work runs: ``solve.executor``,
``solve.workers``, ``solve.ray_address``, ``train.workers``, ``train.executor``,
``train.ray_address``) and the options of a solver not in use. Thread counts do count:
torch's floating-point results depend on them.
"""

from stlsynth.config.files import (
    config_from_dict,
    config_to_dict,
    dump_config,
    load_config,
    read_config_dict,
    table_keys,
    with_overrides,
)
from stlsynth.config.keys import KeyStep, chained_key
from stlsynth.config.sections import (
    AblationConfig,
    ClusterConfig,
    EvaluateConfig,
    ExperimentConfig,
    RefineConfig,
    ScenarioConfig,
    SolveConfig,
    TrainConfig,
)

__all__ = [
    "AblationConfig",
    "ClusterConfig",
    "EvaluateConfig",
    "ExperimentConfig",
    "KeyStep",
    "RefineConfig",
    "ScenarioConfig",
    "SolveConfig",
    "TrainConfig",
    "chained_key",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "load_config",
    "read_config_dict",
    "table_keys",
    "with_overrides",
]
