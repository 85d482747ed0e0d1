"""Typed, validated configuration of an experiment; TOML in and out.

A configuration file has one table per stage (so far ``[scenario]`` and ``[solve]``, with
``[solve.ipopt]`` and ``[solve.batched]``). Every key is checked: an unknown key, a value of
the wrong type or out of range raises :class:`~stlsynth.errors.ConfigError` naming the key,
e.g. ``solve.ipopt.max_iter``.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from stlsynth.data import stable_hash
from stlsynth.errors import ConfigError
from stlsynth.scenarios import Scenario, make_scenario
from stlsynth.train import ClassifierOptions, ControllerOptions
from stlsynth.trajopt import IpoptOptions
from stlsynth.trajopt.gradient import BatchedOptions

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
    """

    name: str = "reach_via_transit"
    options: tuple[tuple[str, Any], ...] = ()

    def build(self) -> Scenario:
        """The scenario object; raises ConfigError naming a bad option."""
        try:
            return make_scenario(self.name, **dict(self.options))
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

    n: int = 200
    seed: int = 0
    solver: Literal["ipopt", "batched", "hybrid"] = "ipopt"
    executor: Literal["local", "ray"] = "local"
    workers: int = 0
    ray_address: str = ""
    shard_size: int = 0
    polish: int = 2
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)
    batched: BatchedOptions = field(default_factory=BatchedOptions)

    def __post_init__(self) -> None:
        for name in ("n", "polish"):
            if getattr(self, name) < 1:
                raise ConfigError(f"solve.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.shard_size < 0:
            raise ConfigError(f"solve.shard_size must be >= 0, got {self.shard_size!r}")
        if self.workers < 0:
            raise ConfigError(f"solve.workers must be >= 0, got {self.workers!r}")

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
    kmax: int = 20
    k_init: int = 1
    n_split_trials: int = 10
    seed: int = 0
    n_landmarks: int = 200
    mds_dims: int = 20
    weights: tuple[float, ...] = ()
    max_samples: int = 1000

    def __post_init__(self) -> None:
        if self.max_samples < 0 or self.max_samples == 1:
            raise ConfigError(f"cluster.max_samples must be 0 or >= 2, got {self.max_samples!r}")
        for name in ("kmax", "k_init", "n_split_trials", "mds_dims"):
            if getattr(self, name) < 1:
                raise ConfigError(f"cluster.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.n_landmarks < 2:
            raise ConfigError(f"cluster.n_landmarks must be >= 2, got {self.n_landmarks!r}")
        if self.k_init > self.kmax:
            raise ConfigError(f"cluster.k_init ({self.k_init}) exceeds cluster.kmax ({self.kmax})")
        if any(w < 0 for w in self.weights):
            raise ConfigError(f"cluster.weights must be >= 0, got {self.weights!r}")


@dataclass(frozen=True)
class TrainConfig:
    """The controller-training stage (Algorithms 3 and 4), and the single-RNN baseline.

    ``n_train`` new instances (seeded apart from the solve stage's) are split by the
    classifier's prediction; the other keys are :class:`~stlsynth.train.ControllerOptions`
    fields (paper Table III: lr 0.01, 30 epochs, batch 8, one layer of 32), except:

    init_from_single
        Beyond the paper: train the single controller first, then start every cluster's
        controller from it and fine-tune it on the cluster's instances for
        ``finetune_epochs`` at ``finetune_lr`` (smooth temperature fixed at
        ``temperature_end``), instead of training each from scratch.
    workers
        Controllers trained at the same time, each in its own process (0 = one per CPU
        core). It changes where they are trained, not what they learn.
    """

    n_train: int = 2000
    seed: int = 0
    lr: float = 1e-2
    epochs: int = 30
    batch_size: int = 8
    hidden: int = 32
    cell: Literal["lstm", "gru", "rnn"] = "lstm"
    grad_clip: float = 1.0
    temperature_start: float = 5.0
    temperature_end: float = 20.0
    control_eps: float = 1e-4
    lr_schedule: Literal["constant", "cosine"] = "constant"
    warmup_epochs: float = 0.0
    threads: int = 1
    init_from_single: bool = False
    finetune_epochs: int = 10
    finetune_lr: float = 1e-3
    workers: int = 0

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ConfigError(f"train.workers must be >= 0, got {self.workers!r}")
        if self.n_train < 1:
            raise ConfigError(f"train.n_train must be >= 1, got {self.n_train!r}")
        if self.finetune_epochs < 1 or self.finetune_lr <= 0:
            raise ConfigError(
                f"train.finetune_epochs and finetune_lr must be positive, got "
                f"{self.finetune_epochs!r}, {self.finetune_lr!r}"
            )
        self.controller_options()  # validates the rest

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

    n_test: int = 200
    seed: int = 0
    cases: int = 8
    simulate: bool = True
    simulate_rule: str = "objective"
    simulate_pool: str = "kept"

    def __post_init__(self) -> None:
        if self.n_test < 1 or self.cases < 0:
            raise ConfigError(f"evaluate: need n_test >= 1 and cases >= 0, got {self}")
        if self.simulate_rule not in ("objective", "robustness"):
            raise ConfigError(
                "evaluate.simulate_rule must be objective or robustness, "
                f"got {self.simulate_rule!r}"
            )
        if self.simulate_pool not in ("kept", "rounds"):
            raise ConfigError(
                f"evaluate.simulate_pool must be kept or rounds, got {self.simulate_pool!r}"
            )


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
    rounds: int = 2
    epochs: int = 10
    lr: float = 1e-3
    batch_size: int = 64
    classifier_epochs: int = 100
    classifier_batch_size: int = 128
    label: str = "objective"
    keep: str = "best"

    def __post_init__(self) -> None:
        if self.label not in ("objective", "robustness"):
            raise ConfigError(f"refine.label must be objective or robustness, got {self.label!r}")
        if self.keep not in ("best", "last"):
            raise ConfigError(f"refine.keep must be best or last, got {self.keep!r}")
        if self.rounds < 0:
            raise ConfigError(f"refine.rounds must be >= 0, got {self.rounds!r}")
        for name in ("epochs", "lr", "batch_size", "classifier_epochs", "classifier_batch_size"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"refine.{name} must be > 0, got {getattr(self, name)!r}")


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


# ------------------------------------------------------------------------------ parsing


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(
                f"{where}: must be one of {', '.join(map(str, choices))}, got {value!r}"
            )
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(value, args[0], where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: must be a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: must be a table, got {value!r}")
        return _build(tp, value, where)
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        for prefix in ("ipopt.", "batched.", "solve."):
            if msg.startswith(prefix) and where.endswith(prefix.rstrip(".")):
                raise ConfigError(f"{where}{msg[len(prefix) - 1 :]}") from None
        raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def config_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Build and validate a configuration from nested dicts (as read from TOML)."""
    if not isinstance(data, dict):
        raise ConfigError(f"configuration must be a table, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(ExperimentConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (known: {', '.join(sorted(known))})")
    scen = dict(data.get("scenario", {}))
    if not isinstance(scen, dict):
        raise ConfigError("scenario: must be a table")
    name = scen.pop("name", ScenarioConfig.name)
    if not isinstance(name, str):
        raise ConfigError(f"scenario.name: must be a string, got {name!r}")
    scenario = ScenarioConfig(name, tuple(sorted((k, _freeze(v)) for k, v in scen.items())))
    scenario.build()  # validate now, naming the key
    solve = _build(SolveConfig, dict(data.get("solve", {})), "solve")
    cluster = _build(ClusterConfig, dict(data.get("cluster", {})), "cluster")
    classify = _build(ClassifierOptions, dict(data.get("classify", {})), "classify")
    train = _build(TrainConfig, dict(data.get("train", {})), "train")
    refine = _build(RefineConfig, dict(data.get("refine", {})), "refine")
    evaluate = _build(EvaluateConfig, dict(data.get("evaluate", {})), "evaluate")
    return ExperimentConfig(
        scenario=scenario,
        solve=solve,
        cluster=cluster,
        classify=classify,
        train=train,
        refine=refine,
        evaluate=evaluate,
    )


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
    """The raw nested dicts of a TOML configuration file (not yet validated)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a TOML configuration file."""
    return config_from_dict(read_config_dict(path))


def dump_config(config: ExperimentConfig) -> str:
    """The configuration as TOML text that :func:`load_config` reads back."""
    return tomli_w.dumps(config_to_dict(config))
