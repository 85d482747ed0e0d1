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
from stlsynth.trajopt import IpoptOptions
from stlsynth.trajopt.gradient import BatchedOptions

__all__ = [
    "ExperimentConfig",
    "ScenarioConfig",
    "SolveConfig",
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
        Instances per task and per stored shard (the unit of resumption).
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
    shard_size: int = 10
    polish: int = 2
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)
    batched: BatchedOptions = field(default_factory=BatchedOptions)

    def __post_init__(self) -> None:
        for name in ("n", "shard_size", "polish"):
            if getattr(self, name) < 1:
                raise ConfigError(f"solve.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.workers < 0:
            raise ConfigError(f"solve.workers must be >= 0, got {self.workers!r}")

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)

    def results_hash(self, scenario: ScenarioConfig) -> str:
        """Hash of what determines the solutions (not ``n`` or where they are computed)."""
        d = dataclasses.asdict(self)
        for key in ("n", "executor", "workers", "ray_address"):
            d.pop(key)
        if self.solver == "ipopt":
            d.pop("batched")
        if self.solver != "hybrid":
            d.pop("polish")
        if self.solver == "batched":
            d.pop("ipopt")
        return stable_hash({"scenario": dataclasses.asdict(scenario), "solve": d})


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: one section per stage."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    solve: SolveConfig = field(default_factory=SolveConfig)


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
    return ExperimentConfig(scenario=scenario, solve=solve)


def config_to_dict(config: ExperimentConfig) -> dict[str, Any]:
    """The configuration as nested dicts (the inverse of :func:`config_from_dict`)."""
    solve = dataclasses.asdict(config.solve)
    scenario = {"name": config.scenario.name}
    scenario.update({k: _thaw(v) for k, v in config.scenario.options})
    return {"scenario": scenario, "solve": solve}


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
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
