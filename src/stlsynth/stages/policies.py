"""The trained policies of a run folder, rebuilt from its checkpoints (without pickle).

Policy names: ``"single"`` (the single-RNN baseline), ``"clustered"`` (the
clustering-based policy of eq. (18): Algorithm 2's classifier and the train stage's
cluster controllers), ``"refined"`` (the refine stage's classifier and controllers) and
``"refined_rounds"`` (every controller the refine stage went through, for simulate-select
only).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import torch

from stlsynth.checkpoints import load_module
from stlsynth.errors import ConfigError
from stlsynth.models import (
    ClassifierSwitch,
    Controller,
    DeepSetsClassifier,
    Policy,
    SelectionRule,
    SimulateSelect,
    SinglePolicy,
    selection_rule,
)
from stlsynth.rundir import RunDir
from stlsynth.stages.base import Folder

__all__ = ["POLICIES", "cluster_count", "load_controllers", "load_policy", "round_controllers"]

POLICIES = ("single", "clustered", "refined", "refined_rounds")
"""The names :func:`load_policy` knows."""


def cluster_count(rundir: RunDir, policy: str = "clustered") -> int:
    """The number of clusters the classifier of ``policy`` tells apart (verified file)."""
    path = rundir.classifier(policy)
    return load_module(path, kind=DeepSetsClassifier)[0].n_classes


def load_controllers(paths: list[Path]) -> list[Controller]:
    """The controllers of the checkpoints ``paths`` (any registered kind), verified."""
    return [load_module(p, kind=Controller)[0] for p in paths]


def round_controllers(rundir: RunDir, rounds: int) -> list[Path]:
    """The checkpoints of the train stage's cluster controllers, then those of refine
    rounds ``1..rounds`` (the controllers a round did not retrain are absent: skipped)."""
    n_c = cluster_count(rundir)
    paths = [rundir.controller("clustered", c) for c in range(1, n_c + 1)]
    for r in range(1, rounds + 1):
        retrained = (rundir.controller("refined", c, round=r) for c in range(1, n_c + 1))
        paths += [p for p in retrained if p.is_file()]
    return paths


def load_policy(
    rundir: Folder,
    name: str,
    select: str = "classifier",
    rounds: int | None = None,
    *,
    rule: SelectionRule | str = "robustness",
    control_cost: Callable[[torch.Tensor], torch.Tensor] | None = None,
    gamma: float = 0.0,
) -> Policy:
    """Rebuild a trained policy from a run folder.

    Parameters
    ----------
    rundir
        The run folder.
    name
        One of :data:`POLICIES` (``"switching"``, the former name of ``"clustered"``, is
        accepted with a :class:`DeprecationWarning`). ``"single"`` is a
        :class:`~stlsynth.models.SinglePolicy`; ``"clustered"`` and ``"refined"`` a
        classifier and one controller per cluster; ``"refined_rounds"`` (with
        ``select="simulate"`` only) a library without a classifier, see
        :func:`round_controllers`. The controllers may be of any registered kind.
    select
        ``"classifier"``: the classifier picks a controller
        (:class:`~stlsynth.models.ClassifierSwitch`); ``"simulate"``: simulation does
        (:class:`~stlsynth.models.SimulateSelect`, by ``rule``).
    rounds
        ``"refined_rounds"``: the refine stage's rounds, >= 0.
    rule
        A :class:`~stlsynth.models.Robustness` or :class:`~stlsynth.models.Objective`, or
        the name of one, built by :func:`~stlsynth.models.selection_rule` with ``gamma``
        and ``control_cost``.

    Raises
    ------
    ConfigError
        For an unknown name or selection, or a combination that has no policy.
    StlsynthError
        When a checkpoint is missing or is not the one written.
    """
    if select not in ("classifier", "simulate"):
        raise ConfigError(f"select must be 'classifier' or 'simulate', got {select!r}")
    if name == "switching":
        warnings.warn(
            "policy 'switching' is deprecated: it is named 'clustered'",
            DeprecationWarning,
            stacklevel=2,
        )
        name = "clustered"
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
    if isinstance(rule, str):
        rule = selection_rule(rule, gamma, control_cost)
    if name == "refined_rounds":
        if select != "simulate":
            raise ConfigError("policy 'refined_rounds' has no classifier: use select='simulate'")
        if rounds is None or rounds < 0:
            raise ConfigError(f"policy 'refined_rounds' needs rounds >= 0, got {rounds!r}")
    return _build(RunDir(rundir), name, select, rounds, rule)


def _build(
    rundir: RunDir, name: str, select: str, rounds: int | None, rule: SelectionRule
) -> Policy:
    """The policy ``name`` of ``rundir`` (arguments checked by :func:`load_policy`)."""
    if name == "single":
        return SinglePolicy(load_controllers([rundir.controller("single")])[0])
    if name == "refined_rounds":
        return SimulateSelect(load_controllers(round_controllers(rundir, rounds or 0)), rule)
    classifier = load_module(rundir.classifier(name), kind=DeepSetsClassifier)[0]
    n_c = classifier.n_classes
    controllers = load_controllers([rundir.controller(name, c) for c in range(1, n_c + 1)])
    if select == "simulate":
        return SimulateSelect(controllers, rule)
    return ClassifierSwitch(classifier, controllers)
