"""An experiment's configuration checked against what the schema alone cannot know.

:func:`stlsynth.config.load_config` reads and checks a configuration without torch: every
key, type and range its sections declare. What depends on the scenario the configuration
names, on the plugins or on this machine is checked here, above the layers that know it,
where an experiment is loaded (the command line, :func:`stlsynth.stages.run`):
:func:`check_config` builds the scenario (its options, :func:`stlsynth.scenarios.build_scenario`),
compares the per-state-component lists with its state, asks a ``"signature"`` clustering for
a specification that makes a choice, imports ``train.controller_class`` and refuses a CUDA
device that torch does not see. :func:`load_experiment` is both steps at once.
"""

from __future__ import annotations

from pathlib import Path

from stlsynth.config import ExperimentConfig, load_config
from stlsynth.models import controller_class
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.training import check_device
from stlsynth.validation import FieldError

__all__ = ["check_config", "load_experiment"]


def check_config(config: ExperimentConfig) -> ExperimentConfig:
    """``config``, checked against its scenario, the plugins and this machine.

    Raises
    ------
    ConfigError
        One line naming ``section.key``: a scenario option the scenario class does not have
        or refuses, ``evaluate.noise_std`` or ``cluster.weights`` of a length that is not
        the scenario's state dimension, ``cluster.features = "signature"`` for a
        specification without a choice, ``train.pooling`` or ``classify.pooling`` ``"rows"``
        where an object set has no fixed number of rows, a ``train.controller_class`` that
        cannot be imported, ``device = "cuda"`` where torch sees no CUDA device.
    """
    scenario = build_scenario(config.scenario)
    n_x = scenario.system.n_x
    for section, key, values in (
        ("evaluate", "noise_std", config.evaluate.noise_std),
        ("cluster", "weights", config.cluster.weights),
    ):
        if len(values) not in (0, n_x):
            problem = (
                f"must have 0 or {n_x} entries (one per state component of the scenario), "
                f"got {len(values)}"
            )
            raise FieldError(key, problem, section)
    if config.cluster.features == "signature":
        _check_choice(scenario)
    for section, pooling in (
        ("train", config.train.controller.pooling),
        ("classify", config.classify.pooling),
    ):
        _check_rows(scenario, pooling, section)
    try:
        controller_class(config.train.controller.controller_class)
    except ValueError as exc:
        raise FieldError("controller_class", str(exc), "train", colon=True) from None
    check_device(config.train.controller.device, "train")
    check_device(config.evaluate.device, "evaluate")
    return config


def _check_rows(scenario: Scenario, pooling: str, section: str) -> None:
    """Refuse ``pooling = "rows"`` where an object set of the scenario has no fixed number
    of rows: a :class:`FieldError` naming ``section.pooling``."""
    unsized = [s.name for s in scenario.environment().sets if s.count == 0]
    if pooling == "rows" and unsized:
        problem = (
            f'is "rows", but the object set {unsized[0]!r} of the scenario has no fixed '
            "number of rows to read in order"
        )
        raise FieldError("pooling", problem, section)


def _check_choice(scenario: Scenario) -> None:
    """Refuse a specification that makes no choice for ``features = "signature"`` (on one
    sampled instance): a :class:`FieldError` naming ``cluster.features``."""
    from stlsynth.cluster import choice_points  # scikit-learn: slow import

    params = scenario.instances(0, "solve", [0]).params[0]
    if not choice_points(scenario.spec(params), scenario.horizon + 1):
        problem = (
            f'is "signature", but the specification {scenario.spec_text()!r} makes no '
            "choice: it has no disjunction (|) and no set of two or more objects that it "
            "requires outside a negation"
        )
        raise FieldError("features", problem, "cluster")


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Read a TOML configuration file (:func:`stlsynth.config.load_config`) and check it
    (:func:`check_config`).

    Raises
    ------
    ConfigError
        One line naming the file, the section or ``section.key`` that is wrong.
    """
    return check_config(load_config(path))
