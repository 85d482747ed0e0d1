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

Every stage's cache key is derived from these classes by :func:`stage_key`: a stage's key
covers the fields of its own sections and those of the stages before it, except the fields
declared not to affect the results (where or how fast work runs: ``solve.executor``,
``solve.workers``, ``solve.ray_address``, ``train.workers``, ``train.executor``,
``train.ray_address``) and the options of a solver not in use. Thread counts do count:
torch's floating-point results depend on them.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from stlsynth.errors import ConfigError
from stlsynth.hashing import stable_hash
from stlsynth.options import (
    BatchedOptions,
    ClassifierOptions,
    ControllerOptions,
    ImitationOptions,
    IpoptOptions,
)
from stlsynth.validation import (
    FieldError,
    Interval,
    at_least,
    at_most,
    between,
    check_fields,
    each,
    field_key_role,
    frozen,
    is_inline,
    nested,
    option,
    positive,
    seed_option,
    show,
)

__all__ = [
    "STAGES",
    "AblationConfig",
    "ClusterConfig",
    "EvaluateConfig",
    "ExperimentConfig",
    "RefineConfig",
    "ScenarioConfig",
    "SolveConfig",
    "TrainConfig",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "load_config",
    "read_config_dict",
    "stage_key",
    "table_keys",
    "with_overrides",
]


def _freeze(value: Any) -> Any:
    return frozen(value)


@dataclass(frozen=True)
class ScenarioConfig:
    """Which scenario, and its options (any field of the scenario class).

    ``options`` is a sorted tuple of ``(key, value)`` pairs so the config stays hashable.
    The scenario class defines which options there are: the section is checked against it,
    and the scenario built, by :func:`stlsynth.scenarios.build_scenario` (which
    :func:`stlsynth.experiment.check_config` calls where an experiment is loaded).
    """

    name: str = "reach_via_transit"
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_fields(self, "scenario")


@dataclass(frozen=True)
class SolveConfig:
    """The optimal-control stage (Algorithm 1, lines 1-4).

    Parameters
    ----------
    n
        Number of instances to solve (it enters the keys of the solve stage's set, not
        those of its shards: more instances add shards).
    seed
        Seed of the instances and of the solvers' random starts.
    solver
        ``"ipopt"`` (multi-start), ``"batched"`` (PyTorch) or ``"hybrid"`` (batched, then
        IPOPT from the best candidates). The options of a solver not in use (``ipopt``,
        ``batched``, ``polish``) do not enter the cache keys.
    executor, workers, ray_address
        Where shards run, never what they hold: ``"local"`` (a process pool of
        ``workers`` processes, 0 for one per CPU core) or ``"ray"`` (the Ray cluster at
        ``ray_address``; ``""`` starts a local one).
    shard_size
        Instances per task and per stored shard (the unit of resumption); 0 (default)
        means 10 for IPOPT and 100 for the batched solvers, which need larger batches.
    polish
        Hybrid solver: how many batched candidates of each instance IPOPT starts from.
    ipopt, batched
        The solvers' options.
    """

    n: int = option(200, at_least(1), first_stage="solve")
    seed: int = seed_option()
    solver: Literal["ipopt", "batched", "hybrid"] = "ipopt"
    executor: Literal["local", "ray"] = option("local", affects_results=False)
    workers: int = option(0, at_least(0), at_most(1024), affects_results=False)
    ray_address: str = option("", affects_results=False)
    shard_size: int = option(0, at_least(0), effective="resolved_shard_size")
    polish: int = option(2, at_least(1), used_if=("solver", "hybrid"))
    ipopt: IpoptOptions = field(
        default_factory=IpoptOptions, metadata=nested(used_if=("solver", "ipopt", "hybrid"))
    )
    batched: BatchedOptions = field(
        default_factory=BatchedOptions, metadata=nested(used_if=("solver", "batched", "hybrid"))
    )

    def __post_init__(self) -> None:
        check_fields(self, "solve")

    @property
    def resolved_shard_size(self) -> int:
        """``shard_size``, with 0 resolved by solver (10 for IPOPT, 100 otherwise)."""
        if self.shard_size:
            return self.shard_size
        return 10 if self.solver == "ipopt" else 100

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)


@dataclass(frozen=True)
class ClusterConfig:
    """The clustering stage (Algorithm 1's features, then X-means).

    Parameters
    ----------
    features
        ``"landmark_mds"`` (default: an embedding of the Algorithm 1 distances through
        landmark trajectories), ``"distance_rows"`` (the paper's rows of ``D``) or
        ``"signature"`` (beyond the paper: no X-means; one cluster per frequent signature of
        the trajectories under the specification, which option of each disjunction and
        object set they satisfy first, :func:`stlsynth.cluster.cluster_signatures`). The
        X-means keys do not apply to it. It needs a specification that makes a choice
        (:func:`stlsynth.cluster.choice_points`).
    criterion
        ``"pyclustering_bic"`` (default: the criterion the paper ran), ``"bic"`` (Pelleg and
        Moore), ``"aic"`` or ``"mic"`` (the paper's appendix).
    covariance
        Likelihood model of the criterion: ``"spherical"`` (Pelleg and Moore) or
        ``"diagonal"``.
    kmax, k_init, n_split_trials
        X-means' largest and initial number of clusters and restarts of each local 2-means.
    seed
        Seed of the landmarks and of k-means.
    n_landmarks, mds_dims
        Landmark trajectories and embedding dimension of ``landmark_mds``.
    weights
        Diagonal of ``M`` in ``||x||_M``, one weight per state component; empty for the
        position components (the default).
    max_samples
        X-means chooses the number of clusters on at most this many trajectories (then
        k-means labels all of them); 0 for no limit.
    min_share, signature_order
        ``"signature"``: the smallest share of the trajectories whose signature makes a
        cluster of its own (rarer ones join the nearest such one; so at most
        ``1 / min_share`` clusters), and whether the order in which the choice points are
        satisfied tells signatures apart too.
    """

    features: Literal["landmark_mds", "distance_rows", "signature"] = "landmark_mds"
    criterion: Literal["bic", "aic", "mic", "pyclustering_bic"] = "pyclustering_bic"
    covariance: Literal["spherical", "diagonal"] = "spherical"
    kmax: int = option(20, at_least(1))
    k_init: int = option(1, at_least(1))
    n_split_trials: int = option(10, at_least(1))
    seed: int = seed_option()
    n_landmarks: int = option(200, at_least(2))
    mds_dims: int = option(20, at_least(1))
    weights: tuple[float, ...] = option((), each(at_least(0), at_most(1e6)))
    max_samples: int = option(1000, Interval(lo=2, also=(0,)))
    min_share: float = option(0.02, between(0, 1), used_if=("features", "signature"))
    signature_order: bool = option(False, used_if=("features", "signature"))

    def __post_init__(self) -> None:
        check_fields(self, "cluster")
        if self.weights and not any(self.weights):
            problem = f"must be weights with a positive entry, got {show(list(self.weights))}"
            raise FieldError("weights", problem, "cluster")
        if self.k_init > self.kmax:
            raise FieldError(
                "k_init", f"must be <= kmax ({self.kmax}), got {self.k_init}", "cluster"
            )


@dataclass(frozen=True)
class TrainConfig:
    """The controller-training stage (Algorithms 3 and 4), and the single-RNN baseline.

    A configuration file writes the keys of ``controller`` in the ``[train]`` table, beside
    those below.

    Parameters
    ----------
    n_train
        New instances (seeded apart from the solve stage's, by ``controller.seed``), split
        by the classifier's prediction.
    controller
        How every controller is trained (paper Table III: lr 0.01, 30 epochs, batch 8, one
        layer of 32).
    init_from_single
        Beyond the paper: train the single controller first, then start every cluster's
        controller from it and fine-tune it on the cluster's instances for
        ``finetune_epochs`` at ``finetune_lr`` (smooth temperature fixed at
        ``controller.temperature_end``), instead of training each from scratch.
    finetune_epochs, finetune_lr
        The fine-tuning of ``init_from_single``.
    conditioned
        Beyond the paper: also train one mode-conditioned controller
        (:class:`~stlsynth.models.ModeConditionedController`, ``"conditioned"``) on all
        ``n_train`` instances, told each instance's cluster by the classify stage's
        classifier, which it holds; the evaluation reports it beside the paper's policies.
        It enters the keys from the evaluate stage on: turning it on trains this controller
        alone and keeps the others.
    workers
        Controllers trained at the same time, each in its own process (0 = one per CPU
        core). It changes where they are trained, not what they learn.
    executor, ray_address
        Where the controllers of the train, refine and ablation stages train, never what
        they learn: ``"local"`` (``workers`` processes) or ``"ray"`` (one Ray task each on
        the cluster at ``ray_address``; ``""`` starts a local one of ``workers`` CPUs).
    """

    n_train: int = option(2000, at_least(1))
    controller: ControllerOptions = field(
        default_factory=ControllerOptions, metadata=nested(inline=True)
    )
    init_from_single: bool = False
    finetune_epochs: int = option(10, at_least(1))
    finetune_lr: float = option(1e-3, positive(), at_most(1e6))
    conditioned: bool = option(False, first_stage="evaluate", omit_default=True)
    workers: int = option(0, at_least(0), at_most(1024), affects_results=False)
    executor: Literal["local", "ray"] = option("local", affects_results=False)
    ray_address: str = option("", affects_results=False)

    def __post_init__(self) -> None:
        check_fields(self, "train")

    @property
    def seed(self) -> int:
        """The stage's seed: of its instances and of the controllers' initial weights."""
        return self.controller.seed

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)

    def finetune_options(self) -> ControllerOptions:
        """The options of the fine-tuning of cluster controllers (``init_from_single``):
        from a trained controller, without imitation."""
        return dataclasses.replace(
            self.controller,
            imitation=ImitationOptions(),
            epochs=self.finetune_epochs,
            lr=self.finetune_lr,
            lr_schedule="constant",
            warmup_epochs=0.0,
            temperature_start=self.controller.temperature_end,
        )


@dataclass(frozen=True)
class AblationConfig:
    """Beyond the paper: is it the clustering, or only having several controllers?

    With ``enabled``, the ablation stage trains, beside the paper's policies and with the
    train stage's options, as many controllers as there are clusters two other ways: (a)
    an ensemble, each trained on all the training instances from another seed (the
    single RNN and ``K - 1`` more, seeds ``train.seed + 1 ..``), picked by simulate-select;
    (b) a random partition: the optimal instances get random labels (as many of each as
    the clusters have), a classifier of the ``[classify]`` options learns them, and one
    controller is trained on each part of the training instances it sends there. The
    evaluation reports both beside the paper's and the refined policies, on the same test
    instances.
    """

    enabled: bool = option(False, omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "ablation")


@dataclass(frozen=True)
class EvaluateConfig:
    """The evaluation stage (paper section V.C).

    Parameters
    ----------
    n_test
        Test instances (the paper: 200), drawn from seeds of their own stage.
    seed
        Seed of the test instances.
    cases
        How many test instances get a per-case row (Table VI) and a panel in the figure.
    simulate
        Also evaluate the switching policies with ``select="simulate"`` (beyond the paper):
        the paper's controllers and, with ``refine.enabled``, the refined ones.
    simulate_rule
        How simulate-select picks: ``"objective"`` (default), among the controllers that
        satisfy the instance, the lowest paper objective (12); ``"robustness"``, the most
        robust (see :func:`stlsynth.models.best_controllers`).
    simulate_pool
        The controllers the refined simulate-select policy picks from: ``"kept"`` (default)
        the refined policy's, one per cluster; ``"rounds"`` every controller the refine
        stage went through (the train stage's and every round's, ``refine.rounds + 1`` per
        cluster at most), since a later round can lose instances an earlier one served.
    flown
        Beyond the paper: the first ``flown`` test instances are also flown step by step
        through :class:`~stlsynth.runtime.Runtime` (the single, clustered and refined
        policies), with the live monitor; 0: none.
    backup, backup_margin, backup_solve_seconds
        Also fly the clustered and refined policies with a
        :class:`~stlsynth.runtime.Backup` of that margin; with ``backup_solve_seconds``
        positive, the backup also solves the rest of the horizon with IPOPT within that
        wall time per step, and the single policy is flown with it too.
    noise_std
        Process noise on the flown plant, per state component (empty: none), seeded by
        ``seed``: the disturbed world where an open-loop plan fails and feedback with a
        backup should not.
    control_noise
        An imprecise actuator: the plant receives each control plus Gaussian noise of this
        standard deviation as a fraction of the control's range, kept inside the bounds
        (:class:`~stlsynth.runtime.ControlNoise`); 0: none.
    moving_speed, moving_start
        Obstacles that move: from step ``moving_start`` on, every disc and box of the
        environment drifts ``moving_speed`` per step in a direction drawn per instance
        (:class:`~stlsynth.runtime.MovingObstacles`); 0: they stay. In a disturbed world
        (noise of either kind or moving obstacles) each flown policy's undisturbed controls are also
        replayed open loop (the ``_open_loop`` rows).
    device
        Where the policies are rolled out on the test instances: ``"cpu"``, ``"cuda"``
        (refused where torch sees no CUDA device) or ``"auto"``; scored on the CPU in
        float64 either way.
    """

    n_test: int = option(200, at_least(1))
    seed: int = seed_option()
    cases: int = option(8, at_least(0))
    simulate: bool = True
    simulate_rule: Literal["objective", "robustness"] = "objective"
    simulate_pool: Literal["kept", "rounds"] = "kept"
    flown: int = option(0, at_least(0), omit_default=True)
    backup: bool = option(False, omit_default=True)
    backup_margin: float = option(0.0, between(-1e6, 1e6), omit_default=True)
    backup_solve_seconds: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    noise_std: tuple[float, ...] = option((), each(at_least(0), at_most(1e6)), omit_default=True)
    control_noise: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    moving_speed: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    moving_start: int = option(1, at_least(1), omit_default=True)
    device: Literal["cpu", "cuda", "auto"] = option("cpu", omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "evaluate")
        if self.flown > self.n_test:
            problem = f"must be <= n_test ({self.n_test}), got {self.flown}"
            raise FieldError("flown", problem, "evaluate")


@dataclass(frozen=True)
class RefineConfig:
    """Beyond the paper: refine the switching policy on its own controllers' results.

    The classifier of Algorithm 2 learns the clusters of the optimal trajectories, which
    says little about which trained controller will satisfy the specification on an
    instance. With ``enabled``, every training instance (the train stage's ``n_train``) is
    labelled with the cluster controller that reaches the highest exact robustness on it;
    for ``rounds`` rounds every controller is fine-tuned on the instances so labelled
    (``epochs``, ``lr``, ``batch_size``, the smooth temperature at ``train.temperature_end``)
    and the instances are labelled again; then a classifier of the ``[classify]``
    architecture is trained on the final labels (``classifier_epochs``,
    ``classifier_batch_size``). The evaluation reports the refined switching policy beside
    the paper's. A hard-assignment alternation, like k-means over controllers.

    The rounds widen what the controllers cover; ``label`` sets the final labels, those the
    classifier learns: ``"objective"`` (default) picks, among the controllers that satisfy
    the specification on the instance, the one of lowest paper objective (12)
    ``-robustness + gamma * control cost`` (the most robust one where none satisfies);
    ``"robustness"`` the most robust one, as in the rounds. ``keep``: ``"best"`` (default)
    keeps the controllers of the round (0 = the train stage's) whose best controller
    satisfies the most training instances, ``"last"`` those of the last round.

    A round's controllers depend on the train stage and on ``epochs``, ``lr`` and
    ``batch_size``, not on the fields used after the rounds (``rounds``, ``classifier_*``,
    ``label``, ``keep``): those enter the key of the whole stage only (``first_stage``), so
    raising ``rounds`` keeps the rounds already trained.
    """

    enabled: bool = False
    rounds: int = option(2, at_least(0), first_stage="refine")
    epochs: int = option(10, at_least(1))
    lr: float = option(1e-3, positive(), at_most(1e6))
    batch_size: int = option(64, at_least(1))
    classifier_epochs: int = option(100, at_least(1), first_stage="refine")
    classifier_batch_size: int = option(128, at_least(1), first_stage="refine")
    label: Literal["objective", "robustness"] = option("objective", first_stage="refine")
    keep: Literal["best", "last"] = option("best", first_stage="refine")

    def __post_init__(self) -> None:
        check_fields(self, "refine")


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: one section per stage."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    solve: SolveConfig = field(default_factory=SolveConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    classify: ClassifierOptions = field(default_factory=ClassifierOptions)
    train: TrainConfig = field(default_factory=TrainConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)

    def __post_init__(self) -> None:
        check_fields(self, None)


# ------------------------------------------------------------------------------ parsing

#: Deepest nesting of tables and lists a configuration may have (the shipped ones use 5).
MAX_DEPTH = 16


def _key(key: Any) -> str:
    """A key as a message names it: short, on one line."""
    text = show(key)
    return text[1:-1] if isinstance(key, str) else text


@functools.cache
def table_keys(cls: type) -> tuple[str, ...]:
    """The keys of the table that options ``cls`` are read from, sorted: its fields, with
    those of its inline nested options (see :func:`~stlsynth.validation.nested`) in place
    of the field that holds them.

    Raises
    ------
    TypeError
        If an inline field's key is also a key of ``cls`` (the table would be ambiguous).
    """
    hints = typing.get_type_hints(cls)
    keys: list[str] = []
    for f in (f for f in dataclasses.fields(cls) if f.init):
        keys += table_keys(hints[f.name]) if is_inline(f) else [f.name]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise TypeError(f"{cls.__name__}: keys {', '.join(twice)} appear twice in its table")
    return tuple(sorted(keys))


def _build(cls: type, data: Any, where: str) -> Any:
    """The options ``cls`` of table ``data`` read at ``where``: unknown keys refused,
    nested tables built, every value checked by ``cls`` itself (naming ``where.key``)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table, got {show(data)}")
    known = table_keys(cls)
    unknown = sorted(set(data) - set(known), key=str)
    if unknown:
        raise ConfigError(f"{where}.{_key(unknown[0])}: unknown key (known: {', '.join(known)})")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in (f for f in dataclasses.fields(cls) if f.init):
        tp = hints[f.name]
        if is_inline(f):
            kwargs[f.name] = _build(tp, {k: data[k] for k in table_keys(tp) if k in data}, where)
        elif f.name in data:
            value = data[f.name]
            nested_table = dataclasses.is_dataclass(tp)
            kwargs[f.name] = _build(tp, value, f"{where}.{f.name}") if nested_table else value
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise exc.readdressed(where) from None
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _check_layout(data: Any) -> None:
    """Refuse what is not a table of known sections, each a table, nested at most
    :data:`MAX_DEPTH` deep."""
    if not isinstance(data, dict):
        raise ConfigError(f"configuration must be a table, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(ExperimentConfig)}
    unknown = sorted(set(data) - known, key=str)
    if unknown:
        known_list = ", ".join(sorted(known))
        raise ConfigError(f"{_key(unknown[0])}: unknown section (known: {known_list})")
    for name, section in data.items():
        if not isinstance(section, dict):
            raise ConfigError(f"{name} must be a table, got {show(section)}")
    stack = [(v, 1) for v in data.values()]
    while stack:
        value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ConfigError(f"configuration is nested deeper than {MAX_DEPTH} levels")
        if isinstance(value, dict):
            stack.extend((v, depth + 1) for v in value.values())
        elif isinstance(value, list | tuple):
            stack.extend((v, depth + 1) for v in value)


def config_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Build and validate a configuration from nested dicts (as read from TOML).

    Raises
    ------
    ConfigError
        Naming the first section or ``section.key`` that is unknown, of the wrong type,
        not finite or out of range.
    """
    _check_layout(data)
    scen = dict(data.get("scenario", {}))
    scenario_name = scen.pop("name", ScenarioConfig.name)
    options = tuple(sorted(((k, _freeze(v)) for k, v in scen.items()), key=lambda kv: kv[0]))
    hints = typing.get_type_hints(ExperimentConfig)
    sections = {
        name: _build(hints[name], data.get(name, {}), name) for name in hints if name != "scenario"
    }
    return ExperimentConfig(scenario=ScenarioConfig(scenario_name, options), **sections)


def config_to_dict(config: ExperimentConfig) -> dict[str, Any]:
    """The configuration as nested dicts (the inverse of :func:`config_from_dict`)."""
    scenario = {"name": config.scenario.name}
    scenario.update({k: _thaw(v) for k, v in config.scenario.options})
    out = {"scenario": scenario}
    for f in dataclasses.fields(config):
        if f.name != "scenario":
            out[f.name] = _table(getattr(config, f.name))
    return out


def _table(options: Any) -> dict[str, Any]:
    """``options`` as the table a configuration file writes (inline options merged)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        if is_inline(f):
            out.update(_table(value))
        else:
            out[f.name] = _table(value) if dataclasses.is_dataclass(value) else _thaw(value)
    return out


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_thaw(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    return value


def read_config_dict(path: str | Path) -> dict[str, Any]:
    """The raw nested dicts of a TOML configuration file.

    Only the layout is checked (UTF-8 TOML, known sections, each a table); the values are
    checked by :func:`config_from_dict`.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "does not exist"
        raise ConfigError(f"config file {str(path)!r} {what}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (invalid byte at offset {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested deeper than {MAX_DEPTH} levels") from None
    _check_layout(data)
    return data


def with_overrides(data: dict[str, Any], assignments: Sequence[str]) -> dict[str, Any]:
    """``data`` (the nested dicts of a configuration) with ``key=value`` assignments applied.

    Parameters
    ----------
    data
        As :func:`read_config_dict` returns it; not changed.
    assignments
        Each ``section.key=value`` (``solve.n=20``, ``solve.ipopt.max_iter=100``,
        ``train.hidden_a=[16, 16]``): the key is a dotted path through the tables, the
        value a TOML value, or, where it is not one, the text itself (``scenario.name=x``).

    Returns
    -------
    dict
        A new nested dict; its values are checked by :func:`config_from_dict`.

    Raises
    ------
    ConfigError
        For an assignment without ``=`` or a dotted key, or one whose path passes through
        a value that is not a table.
    """
    out = copy.deepcopy(data)
    for text in assignments:
        key, sep, raw = text.partition("=")
        path = [part.strip() for part in key.split(".")]
        if not sep or len(path) < 2 or not all(path):
            raise ConfigError(f"override {text!r} must be section.key=value")
        table = out
        for depth, part in enumerate(path[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                where = ".".join(path[: depth + 1])
                raise ConfigError(f"override {text!r}: {where} is not a table")
        table[path[-1]] = _toml_value(raw.strip())
    _check_layout(out)
    return out


def _toml_value(text: str) -> Any:
    """The TOML value ``text`` stands for, else ``text`` itself (a bare word is a string)."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except (tomllib.TOMLDecodeError, RecursionError):
        return text


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a TOML configuration file."""
    return config_from_dict(read_config_dict(path))


def dump_config(config: ExperimentConfig) -> str:
    """The configuration as TOML text that :func:`load_config` reads back."""
    return tomli_w.dumps(config_to_dict(config))


# --------------------------------------------------------------------------- cache keys

#: The stages in order, each with the sections it is the first to read. ``solve_shard`` is
#: one shard of the solve stage (its instances' solutions, whatever ``solve.n``),
#: ``refine_round`` one round of the refine stage (see :class:`RefineConfig`).
STAGES: dict[str, tuple[str, ...]] = {
    "solve_shard": ("scenario", "solve"),
    "solve": (),
    "cluster": ("cluster",),
    "classify": ("classify",),
    "train": ("train",),
    "refine_round": ("refine",),
    "refine": (),
    "ablation": ("ablation",),
    "evaluate": ("evaluate",),
}


def stage_key(config: ExperimentConfig, stage: str) -> str:
    """The cache key of ``stage``'s results under ``config``: a hash of every field that
    determines them.

    A field enters the key of the first stage that reads its section, or of its declared
    ``first_stage`` (see :class:`~stlsynth.validation.KeyRole`), and of every later stage:
    each key after the first hashes the key before it. Fields that do not affect the
    results and options not in use (``used_if``) enter no key.

    Parameters
    ----------
    config
        The configuration.
    stage
        One of :data:`STAGES`.

    Raises
    ------
    ValueError
        For a stage that is not one of :data:`STAGES`.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r} (known: {', '.join(STAGES)})")
    key = None
    for name in STAGES:
        fields = _stage_fields(config, name)
        key = stable_hash(fields if key is None else {"after": key, "stage": name, **fields})
        if name == stage:
            return key
    raise AssertionError("unreachable")  # pragma: no cover


def _section_stage(section: str) -> str:
    """The first stage that reads ``section``."""
    return next(stage for stage, sections in STAGES.items() if section in sections)


def _stage_fields(config: ExperimentConfig, stage: str) -> dict[str, Any]:
    """The fields that enter the keys first at ``stage``, by section (nested as the
    options are); those of the first stage are those that solved shards were keyed by."""
    out = {}
    for f in dataclasses.fields(config):
        values = _counted(getattr(config, f.name), stage, _section_stage(f.name))
        if values:
            out[f.name] = values
    return out


def _counted(options: Any, stage: str, first: str) -> dict[str, Any]:
    """The fields of ``options`` that enter the keys first at ``stage`` (``first``: where
    a field with no ``first_stage`` of its own enters)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(options):
        role = field_key_role(f)
        if not role.counts(options):
            continue
        value = getattr(options, role.effective or f.name)
        if role.omit_default and value == f.default:
            continue
        entry = role.first_stage or first
        if entry not in STAGES:
            raise ValueError(f"{type(options).__name__}.{f.name}: unknown stage {entry!r}")
        if dataclasses.is_dataclass(value):
            if inner := _counted(value, stage, entry):
                out[f.name] = inner
        elif entry == stage:
            out[f.name] = value
    return out
