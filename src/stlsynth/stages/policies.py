"""The trained policies of a run folder, rebuilt from its checkpoints (without pickle).

Policy names: ``"single"`` (the single-RNN baseline), ``"clustered"`` (the
clustering-based policy of eq. (18): Algorithm 2's classifier and the train stage's
cluster controllers), ``"refined"`` (the refine stage's classifier and controllers),
``"refined_rounds"`` (every controller the refine stage went through, for simulate-select
only), the ablation stage's ``"ensemble"`` (the single RNN and the controllers
trained like it from other seeds, for simulate-select only), ``"random"`` (the
classifier of random labels and its part's controllers) and ``"random_refined"`` (those
controllers refined as the refine stage refines the clusters', with their classifier),
and ``"conditioned"`` (the train
stage's mode-conditioned controller, with ``train.conditioned``: its classifier picks the
mode, or simulate-select picks among its modes).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from stlsynth.config import ExperimentConfig
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import (
    ClassifierSwitch,
    Controller,
    DeepSetsClassifier,
    ModeConditionedController,
    Policy,
    SelectionRule,
    SimulateSelect,
    SinglePolicy,
    selection_rule,
)
from stlsynth.results import AblationResult, ClassifyResult, RefineResult, TrainResult
from stlsynth.rundir import RunDir
from stlsynth.stages.base import Folder
from stlsynth.stages.common import R, load_trained, previous_result, require
from stlsynth.stages.keys import stage_key

__all__ = [
    "POLICIES",
    "cluster_count",
    "load_controllers",
    "load_policy",
    "policy_keys",
    "round_controllers",
    "training_seconds",
]

POLICIES = (
    "single",
    "clustered",
    "refined",
    "refined_rounds",
    "ensemble",
    "random",
    "random_refined",
    "conditioned",
)
"""The names :func:`load_policy` knows."""


_WRITERS = {
    "clustered": "classify",
    "refined": "refine",
    "random": "ablation",
    "random_refined": "ablation",
}
"""The stage that writes the classifier of each policy that has one."""


def policy_keys(config: ExperimentConfig) -> dict[str, str]:
    """The keys, by stage, of the checkpoints of ``config``'s policies: the argument
    ``keys`` of :func:`load_policy`, :func:`cluster_count` and :func:`load_controllers`."""
    stages = ("classify", "train", "refine_round", "refine", "ablation")
    return {s: stage_key(config, s) for s in stages}


def _key(keys: Mapping[str, str] | None, *stages: str) -> set[str] | None:
    return None if keys is None else {keys[s] for s in stages}


def cluster_count(
    rundir: RunDir, policy: str = "clustered", keys: Mapping[str, str] | None = None
) -> int:
    """The number of clusters the classifier of ``policy`` tells apart (verified file;
    with ``keys`` (:func:`policy_keys`), written for that configuration)."""
    stage = _WRITERS[policy]
    path = rundir.classifier(policy)
    return load_trained(path, DeepSetsClassifier, _key(keys, stage), stage).n_classes


def load_controllers(
    paths: list[Path], keys: set[str] | None = None, stage: str = "train"
) -> list[Controller]:
    """The controllers of the checkpoints ``paths`` (any registered kind), verified; with
    ``keys``, each trained for one of them (else refused, naming ``stage``); each must hold
    the controller its file name says (``single``, ``cluster-<c>``, a round's)."""
    return [load_trained(p, Controller, keys, stage, _trained_as(p)) for p in paths]


def _trained_as(path: Path) -> str | None:
    """The names (a regular expression) the controller of file ``path`` was trained
    under: ``cluster-<c>`` by the train stage, ``refine<r>-cluster-<c>`` by round ``r``
    (a kept refined controller is either), ``ensemble-<j>``, ``random-cluster-<c>`` and
    ``random-refine<r>-cluster-<c>`` by the ablation stage."""
    if re.fullmatch(r"member-\d+", path.stem):
        return rf"ensemble-{path.stem.removeprefix('member-')}"
    match = re.fullmatch(r"(?:round(\d+)-)?(single|cluster-\d+)", path.stem)
    if match is None:
        return None
    number, role = match.groups()
    if path.parent.name == "random":
        return rf"random-{role}"
    random = "random-" if path.parent.parts[-2:] == ("random", "refined") else ""
    return rf"{random}refine{number}-{role}" if number else rf"{random}(?:refine\d+-)?{role}"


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
    keys: Mapping[str, str] | None = None,
) -> Policy:
    """Rebuild a trained policy from a run folder.

    Parameters
    ----------
    rundir
        The run folder.
    name
        One of :data:`POLICIES`. ``"single"`` is a
        :class:`~stlsynth.models.SinglePolicy`; ``"clustered"`` and ``"refined"`` a
        classifier and one controller per cluster; ``"refined_rounds"`` (with
        ``select="simulate"`` only) a library without a classifier, see
        :func:`round_controllers`; ``"conditioned"`` a
        :class:`~stlsynth.models.SinglePolicy` of the mode-conditioned controller (its
        classifier picks the mode) or, with ``select="simulate"``, a simulate-select over
        its modes (:meth:`~stlsynth.models.ModeConditionedController.with_mode`). The
        controllers may be of any registered kind.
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
    keys
        The keys of the configuration the checkpoints must have been trained for
        (:func:`policy_keys`); None: any configuration.

    Raises
    ------
    ConfigError
        For an unknown name or selection, or a combination that has no policy.
    StlsynthError
        When a checkpoint is missing, is not the one written, or (with ``keys``) was
        trained for another configuration.
    """
    name = _checked_name(name, select, rounds)
    if isinstance(rule, str):
        rule = selection_rule(rule, gamma, control_cost)
    return _build(RunDir(rundir), name, select, rounds, rule, keys)


def _checked_name(name: str, select: str, rounds: int | None) -> str:
    """The policy's name, once the arguments of :func:`load_policy` are known to fit it."""
    if select not in ("classifier", "simulate"):
        raise ConfigError(f"select must be 'classifier' or 'simulate', got {select!r}")
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
    if name in ("refined_rounds", "ensemble") and select != "simulate":
        raise ConfigError(f"policy {name!r} has no classifier: use select='simulate'")
    if name == "refined_rounds":
        if rounds is None or rounds < 0:
            raise ConfigError(f"policy 'refined_rounds' needs rounds >= 0, got {rounds!r}")
    return name


def _build(
    rundir: RunDir,
    name: str,
    select: str,
    rounds: int | None,
    rule: SelectionRule,
    keys: Mapping[str, str] | None,
) -> Policy:
    """The policy ``name`` of ``rundir`` (arguments checked by :func:`load_policy`)."""
    train = _key(keys, "train")
    if name == "single":
        return SinglePolicy(load_controllers([rundir.controller("single")], train)[0])
    if name == "conditioned":
        return _conditioned(rundir, select, rule, train)
    if name == "ensemble":
        n_c = cluster_count(rundir, "clustered", keys)
        members = [rundir.controller("ensemble", j) for j in range(2, n_c + 1)]
        controllers = load_controllers([rundir.controller("single")], train)
        controllers += load_controllers(members, _key(keys, "ablation"), "ablation")
        return SimulateSelect(controllers, rule)
    if name == "refined_rounds":
        n_c = cluster_count(rundir, "clustered", keys)
        paths = round_controllers(rundir, rounds or 0)
        controllers = load_controllers(paths[:n_c], train)
        controllers += load_controllers(paths[n_c:], _key(keys, "refine_round"), "refine")
        return SimulateSelect(controllers, rule)
    stage = _WRITERS[name]
    path = rundir.classifier(name)
    classifier = load_trained(path, DeepSetsClassifier, _key(keys, stage), stage)
    n_c = classifier.n_classes
    paths = [rundir.controller(name, c) for c in range(1, n_c + 1)]
    if name == "clustered":
        controllers = load_controllers(paths, train)
    elif name in ("random", "random_refined"):
        controllers = load_controllers(paths, _key(keys, "ablation"), "ablation")
    else:  # the refine stage copies a round's controllers, or the train stage's
        controllers = load_controllers(paths, _key(keys, "train", "refine_round"), "refine")
    if select == "simulate":
        return SimulateSelect(controllers, rule)
    return ClassifierSwitch(classifier, controllers)


def _conditioned(rundir: RunDir, select: str, rule: SelectionRule, keys: set[str] | None) -> Policy:
    """The policy of the mode-conditioned controller of ``rundir`` (trained for one of
    ``keys``, None: any): the controller alone, or a simulate-select over its modes."""
    path = rundir.controller("conditioned")
    if not path.is_file():
        raise StlsynthError(
            f"{path} does not exist: run the train stage with train.conditioned = true"
        )
    model = load_trained(path, ModeConditionedController, keys, "train", "conditioned")
    assert isinstance(model, ModeConditionedController)
    if select == "simulate":
        return SimulateSelect([model.with_mode(m) for m in range(model.n_modes)], rule)
    return SinglePolicy(model)


def training_seconds(rundir: RunDir, evaluated: str) -> float:
    """Wall seconds of the training behind a policy the evaluate stage reports.

    Parameters
    ----------
    rundir
        A run folder whose stages up to the evaluate stage are done.
    evaluated
        A policy's name in :attr:`stlsynth.results.EvaluateResult.metrics`.

    Returns
    -------
    float
        The single RNN's training for ``"single"``; the classifier's (Algorithm 2) and the
        cluster controllers' for ``"clustered"``, and the refine stage's besides for
        ``"clustered_refined"``; the classifier's and the conditioned controller's for
        ``"conditioned"``; the single RNN's and the ensemble's controllers' for the
        ensemble; the random parts' controllers' for the random partition (its classifier's
        seconds are not recorded), and their refinement's besides for the refined random
        partition. Simulate-select adds no training.
    """
    base = evaluated.removesuffix("_simulate")
    train = _summary(rundir, "train", TrainResult)
    controllers = train.controllers

    def trained(prefix: str, result: TrainResult | AblationResult) -> float:
        return sum(c.train_time_s for n, c in result.controllers.items() if n.startswith(prefix))

    if base == "single":
        return controllers["single"].train_time_s
    if base in ("ensemble", "random_partition", "random_partition_refined"):
        ablation = _summary(rundir, "ablation", AblationResult)
        if base == "random_partition":
            return trained("random-", ablation)
        if base == "random_partition_refined":
            if ablation.refined is None:
                raise ConfigError(f"no evaluated policy {evaluated!r}: the ablation refined none")
            return trained("random-", ablation) + ablation.refined.wall_time_s
        return controllers["single"].train_time_s + trained("ensemble-", ablation)
    classifier = _summary(rundir, "classify", ClassifyResult).wall_time_s
    if base == "conditioned":
        return classifier + controllers["conditioned"].train_time_s
    clustered = classifier + trained("cluster-", train)
    if base == "clustered":
        return clustered
    if base == "clustered_refined":
        return clustered + _summary(rundir, "refine", RefineResult).wall_time_s
    raise ConfigError(f"no evaluated policy {evaluated!r}")


def _summary(rundir: RunDir, stage: str, cls: type[R]) -> R:
    """The verified summary of ``stage`` in ``rundir``, read as a ``cls`` (refused if missing)."""
    require(rundir.summary(stage), stage)
    return previous_result(rundir, stage, cls, force=False)
