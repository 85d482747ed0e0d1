"""Typed, validated configuration of an experiment; TOML in and out.

A configuration file has one table per stage (``[scenario]``, ``[solve]`` with
``[solve.ipopt]`` and ``[solve.batched]``, ``[cluster]``, ``[classify]``, ``[train]``,
``[refine]``, ``[evaluate]``). Every key is checked: an unknown key, a value of the wrong
type, not finite or out of range raises :class:`~stlsynth.errors.ConfigError` of one line
naming the key, e.g. ``solve.ipopt.max_iter must be >= 1, got 0``. The ranges are declared
on the fields of the option classes (see :mod:`stlsynth.validation`).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from stlsynth.data import stable_hash
from stlsynth.errors import ConfigError
from stlsynth.scenarios import SCENARIOS, Scenario, make_scenario
from stlsynth.train import ClassifierOptions, ControllerOptions
from stlsynth.trajopt import IpoptOptions
from stlsynth.trajopt.gradient import BatchedOptions
from stlsynth.validation import (
    FieldError,
    Interval,
    at_least,
    check_fields,
    each,
    option,
    positive,
    same_as,
    seed_option,
    show,
)

__all__ = [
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
]

SOLVERS = ("ipopt", "batched", "hybrid")
EXECUTORS = ("local", "ray")


def _freeze(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


@dataclass(frozen=True)
class ScenarioConfig:
    """Which scenario, and its options (any field of the scenario class).

    ``options`` is a sorted tuple of ``(key, value)`` pairs so the config stays hashable.
    The scenario is built (so its options are checked) when the config is made.
    """

    name: str = "reach_via_transit"
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_fields(self, "scenario")
        self.build()

    def build(self) -> Scenario:
        """The scenario object; raises ConfigError naming a bad option."""
        cls = SCENARIOS.get(self.name)
        known = sorted(f.name for f in dataclasses.fields(cls)) if cls else []
        unknown = sorted(k for k, _ in self.options if k not in known)
        if cls and unknown:
            raise ConfigError(
                f"scenario.{_key(unknown[0])}: unknown key (known: {', '.join(known)})"
            )
        try:
            return make_scenario(self.name, **dict(self.options))
        except FieldError as exc:
            raise exc.readdressed("scenario") from None
        except ConfigError as exc:
            raise ConfigError(
                str(exc) if str(exc).startswith("scenario") else f"scenario: {exc}"
            ) from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"scenario: {exc}") from None


@dataclass(frozen=True)
class SolveConfig:
    """The optimal-control stage (Algorithm 1, lines 1-4).

    Parameters
    ----------
    n
        Number of instances to solve.
    seed
        Seed of the instances and of the solvers' random starts.
    solver
        ``"ipopt"`` (multi-start), ``"batched"`` (PyTorch) or ``"hybrid"`` (batched, then
        IPOPT from the best candidates).
    executor
        ``"local"`` (a process pool) or ``"ray"`` (an existing or local Ray cluster).
    workers
        Local processes; 0 means one per CPU core.
    ray_address
        Address of a Ray cluster (``""``: start a local one).
    shard_size
        Instances per task and per stored shard (the unit of resumption); 0 (default)
        means 10 for IPOPT and 100 for the batched solvers, which need larger batches.
    polish
        Hybrid solver: how many batched candidates of each instance IPOPT starts from.
    ipopt, batched
        The solvers' options.
    """

    n: int = option(200, at_least(1))
    seed: int = seed_option()
    solver: Literal["ipopt", "batched", "hybrid"] = "ipopt"
    executor: Literal["local", "ray"] = "local"
    workers: int = option(0, at_least(0))
    ray_address: str = ""
    shard_size: int = option(0, at_least(0))
    polish: int = option(2, at_least(1))
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)
    batched: BatchedOptions = field(default_factory=BatchedOptions)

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

    def results_hash(self, scenario: ScenarioConfig) -> str:
        """Hash of what determines the solutions (not ``n`` or where they are computed)."""
        d = dataclasses.asdict(self)
        for key in ("n", "executor", "workers", "ray_address"):
            d.pop(key)
        d["shard_size"] = self.resolved_shard_size
        if self.solver == "ipopt":
            d.pop("batched")
        if self.solver != "hybrid":
            d.pop("polish")
        if self.solver == "batched":
            d.pop("ipopt")
        return stable_hash({"scenario": dataclasses.asdict(scenario), "solve": d})


@dataclass(frozen=True)
class ClusterConfig:
    """The clustering stage (Algorithm 1's features, then X-means).

    Parameters
    ----------
    features
        ``"landmark_mds"`` (default: an embedding of the Algorithm 1 distances through
        landmark trajectories) or ``"distance_rows"`` (the paper's rows of ``D``).
    criterion
        ``"pyclustering_bic"`` (default: the criterion the paper ran, and the one that found
        planted trajectory families reliably in our measurements), ``"bic"`` (Pelleg and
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
    """

    features: Literal["landmark_mds", "distance_rows"] = "landmark_mds"
    criterion: Literal["bic", "aic", "mic", "pyclustering_bic"] = "pyclustering_bic"
    covariance: Literal["spherical", "diagonal"] = "spherical"
    kmax: int = option(20, at_least(1))
    k_init: int = option(1, at_least(1))
    n_split_trials: int = option(10, at_least(1))
    seed: int = seed_option()
    n_landmarks: int = option(200, at_least(2))
    mds_dims: int = option(20, at_least(1))
    weights: tuple[float, ...] = option((), each(at_least(0)))
    max_samples: int = option(1000, Interval(lo=2, also=(0,)))

    def __post_init__(self) -> None:
        check_fields(self, "cluster")
        if self.k_init > self.kmax:
            raise FieldError(
                "k_init", f"must be <= kmax ({self.kmax}), got {self.k_init}", "cluster"
            )


@dataclass(frozen=True)
class TrainConfig:
    """The controller-training stage (Algorithms 3 and 4), and the single-RNN baseline.

    ``n_train`` new instances (seeded apart from the solve stage's) are split by the
    classifier's prediction; the other keys are :class:`~stlsynth.train.ControllerOptions`
    fields, with its defaults and ranges (paper Table III: lr 0.01, 30 epochs, batch 8, one
    layer of 32), except:

    init_from_single
        Beyond the paper: train the single controller first, then start every cluster's
        controller from it and fine-tune it on the cluster's instances for
        ``finetune_epochs`` at ``finetune_lr`` (smooth temperature fixed at
        ``temperature_end``), instead of training each from scratch.
    workers
        Controllers trained at the same time, each in its own process (0 = one per CPU
        core). It changes where they are trained, not what they learn.
    """

    n_train: int = option(2000, at_least(1))
    seed: int = same_as(ControllerOptions, "seed")
    lr: float = same_as(ControllerOptions, "lr")
    epochs: int = same_as(ControllerOptions, "epochs")
    batch_size: int = same_as(ControllerOptions, "batch_size")
    hidden: int = same_as(ControllerOptions, "hidden")
    cell: Literal["lstm", "gru", "rnn"] = "lstm"
    grad_clip: float = same_as(ControllerOptions, "grad_clip")
    temperature_start: float = same_as(ControllerOptions, "temperature_start")
    temperature_end: float = same_as(ControllerOptions, "temperature_end")
    control_eps: float = same_as(ControllerOptions, "control_eps")
    lr_schedule: Literal["constant", "cosine"] = "constant"
    warmup_epochs: float = same_as(ControllerOptions, "warmup_epochs")
    threads: int = same_as(ControllerOptions, "threads")
    init_from_single: bool = False
    finetune_epochs: int = option(10, at_least(1))
    finetune_lr: float = option(1e-3, positive())
    workers: int = option(0, at_least(0))

    def __post_init__(self) -> None:
        check_fields(self, "train")
        self.controller_options()  # the checks across fields (warmup_epochs <= epochs)

    def controller_options(self) -> ControllerOptions:
        """The options of :func:`~stlsynth.train.fit_controller` (training from scratch)."""
        d = dataclasses.asdict(self)
        for key in ("n_train", "init_from_single", "finetune_epochs", "finetune_lr", "workers"):
            d.pop(key)
        return ControllerOptions(**d)

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)

    def finetune_options(self) -> ControllerOptions:
        """The options of the fine-tuning of cluster controllers (``init_from_single``)."""
        return dataclasses.replace(
            self.controller_options(),
            epochs=self.finetune_epochs,
            lr=self.finetune_lr,
            lr_schedule="constant",
            warmup_epochs=0.0,
            temperature_start=self.temperature_end,
        )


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
    """

    n_test: int = option(200, at_least(1))
    seed: int = seed_option()
    cases: int = option(8, at_least(0))
    simulate: bool = True
    simulate_rule: Literal["objective", "robustness"] = "objective"
    simulate_pool: Literal["kept", "rounds"] = "kept"

    def __post_init__(self) -> None:
        check_fields(self, "evaluate")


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
    """

    enabled: bool = False
    rounds: int = option(2, at_least(0))
    epochs: int = option(10, at_least(1))
    lr: float = option(1e-3, positive())
    batch_size: int = option(64, at_least(1))
    classifier_epochs: int = option(100, at_least(1))
    classifier_batch_size: int = option(128, at_least(1))
    label: Literal["objective", "robustness"] = "objective"
    keep: Literal["best", "last"] = "best"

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
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)

    def __post_init__(self) -> None:
        check_fields(self, None)
        n_x = self.scenario.build().system.n_x
        weights = self.cluster.weights
        if len(weights) not in (0, n_x):
            raise FieldError(
                "weights",
                f"must have 0 or {n_x} entries (one per state component of the scenario), "
                f"got {len(weights)}",
                "cluster",
            )


# ------------------------------------------------------------------------------ parsing

#: Deepest nesting of tables and lists a configuration may have (the shipped ones use 5).
MAX_DEPTH = 16


def _key(key: Any) -> str:
    """A key as a message names it: short, on one line."""
    text = show(key)
    return text[1:-1] if isinstance(key, str) else text


def _build(cls: type, data: Any, where: str) -> Any:
    """The options ``cls`` of table ``data`` read at ``where``: unknown keys refused,
    nested tables built, every value checked by ``cls`` itself (naming ``where.key``)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table, got {show(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - fields, key=str)
    if unknown:
        raise ConfigError(
            f"{where}.{_key(unknown[0])}: unknown key (known: {', '.join(sorted(fields))})"
        )
    kwargs = {
        k: _build(hints[k], v, f"{where}.{k}") if dataclasses.is_dataclass(hints[k]) else v
        for k, v in data.items()
    }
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
            out[f.name] = _thaw(dataclasses.asdict(getattr(config, f.name)))
    return out


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_thaw(v) for v in value]
    if isinstance(value, dict):
        return {k: _thaw(v) for k, v in value.items()}
    return value


def read_config_dict(path: str | Path) -> dict[str, Any]:
    """The raw nested dicts of a TOML configuration file.

    Only the layout is checked (UTF-8 TOML, known sections, each a table); the values are
    checked by :func:`config_from_dict`.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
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


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a TOML configuration file."""
    return config_from_dict(read_config_dict(path))


def dump_config(config: ExperimentConfig) -> str:
    """The configuration as TOML text that :func:`load_config` reads back."""
    return tomli_w.dumps(config_to_dict(config))
