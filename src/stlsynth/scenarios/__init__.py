"""Scenarios: families of optimal-control problems, named in configurations.

A configuration names a scenario by:

- a built-in name (:data:`SCENARIOS`): ``"reach_via_transit"`` (the paper's) or ``"task"``
  (a whole task defined by data, :class:`Task`);
- a name registered with :func:`register_scenario` in an imported module;
- a name an installed package declares in the entry-point group ``stlsynth.scenarios``;
- or an import path, ``"package.module:Class"``.

Each is a concrete :class:`Scenario` that is a dataclass, whose fields are the scenario's
options (see :func:`scenario_class`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from importlib import metadata
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from stlsynth.errors import ConfigError
from stlsynth.plugins import concrete_class
from stlsynth.scenarios.base import SAMPLING_CHECK, Scenario, check_sampling
from stlsynth.scenarios.object_sampler import ObjectSampler
from stlsynth.scenarios.reach_via_transit import ReachViaTransit
from stlsynth.scenarios.task import Task
from stlsynth.scenarios.task_schema import SYSTEMS
from stlsynth.validation import FieldError, show

if TYPE_CHECKING:
    from stlsynth.config import ScenarioConfig

__all__ = [
    "SAMPLING_CHECK",
    "SCENARIOS",
    "SYSTEMS",
    "ObjectSampler",
    "ReachViaTransit",
    "Scenario",
    "Task",
    "build_scenario",
    "check_sampling",
    "make_scenario",
    "register_scenario",
    "scenario_class",
]

#: The entry-point group in which installed packages declare scenarios.
ENTRY_POINTS = "stlsynth.scenarios"

#: Built-in scenarios by name (read-only).
SCENARIOS: Mapping[str, type[Scenario]] = MappingProxyType(
    {ReachViaTransit.name: ReachViaTransit, Task.name: Task}
)

# Filled only by the decorator as scenario modules are imported, like the model kinds of
# stlsynth.models: a name then means one class for the whole process.
_registered: dict[str, type[Scenario]] = {}


def register_scenario(name: str) -> Callable[[type[Scenario]], type[Scenario]]:
    """A class decorator that makes a scenario class known by ``name`` to configurations.

    Raises
    ------
    ValueError
        For a name already taken (built-in or registered by another class), or a class
        that is not a concrete :class:`Scenario` dataclass.
    """

    def register(cls: type[Scenario]) -> type[Scenario]:
        problem = _not_usable(cls)
        if problem:
            raise ValueError(f"register_scenario({name!r}): {problem}")
        taken = SCENARIOS.get(name) or _registered.get(name)
        if taken is not None and taken is not cls:
            raise ValueError(f"register_scenario: the name {name!r} is taken by {taken.__name__}")
        _registered[name] = cls
        return cls

    return register


def _not_usable(cls: object) -> str:
    """What keeps ``cls`` from being a configurable scenario ('' when nothing)."""
    if not (isinstance(cls, type) and issubclass(cls, Scenario)):
        return f"{cls!r} is not a Scenario class"
    if getattr(cls, "__abstractmethods__", None):
        return f"{cls.__name__} is abstract ({', '.join(sorted(cls.__abstractmethods__))})"
    if not dataclasses.is_dataclass(cls):
        return f"{cls.__name__} must be a dataclass (its fields: options)"
    return ""


def _entry_point(name: str) -> type[Scenario] | None:
    """The scenario class an installed package declares as ``name``, or ``None``."""
    found = metadata.entry_points(group=ENTRY_POINTS, name=name)
    if not found:
        return None
    point = next(iter(found))
    try:
        cls = point.load()
    except Exception as exc:  # any import error of the user's package
        raise ConfigError(f"scenario.name: entry point {name!r} ({point.value}): {exc}") from None
    problem = _not_usable(cls)
    if problem:
        raise ConfigError(f"scenario.name: entry point {name!r} ({point.value}): {problem}")
    return cls


def scenario_class(name: str) -> type[Scenario]:
    """The scenario class that ``name`` stands for.

    Parameters
    ----------
    name
        A built-in name (:data:`SCENARIOS`), a name given to :func:`register_scenario`, a
        name in the entry-point group ``stlsynth.scenarios`` of an installed package, or
        ``"package.module:Class"``: the module is imported and ``Class`` taken from it. It
        must be a concrete :class:`Scenario` and a dataclass (its fields are the options a
        configuration may set).

    Raises
    ------
    ConfigError
        One line naming ``scenario.name`` and what is wrong.
    """
    if ":" not in name:
        found = SCENARIOS.get(name) or _registered.get(name) or _entry_point(name)
        if found is not None:
            return found
        names = set(SCENARIOS) | set(_registered)
        names |= {p.name for p in metadata.entry_points(group=ENTRY_POINTS)}
        known = ", ".join(sorted(names))
        raise ConfigError(
            f"scenario.name: unknown scenario {name!r} (known: {known}; or give "
            "'package.module:Class')"
        )
    try:
        target = concrete_class(name, Scenario)
    except ValueError as exc:
        raise ConfigError(f"scenario.name: {exc}") from None
    if not dataclasses.is_dataclass(target):
        raise ConfigError(f"scenario.name: {name!r} must be a dataclass (its fields: options)")
    return target


def make_scenario(name: str, **options: Any) -> Scenario:
    """Build a scenario from its name (see :func:`scenario_class`) and options.

    Raises
    ------
    ConfigError
        For an unknown name or an option the scenario does not have.
    """
    cls = scenario_class(name)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(
            f"scenario: unknown option(s) {', '.join(unknown)} for {name} "
            f"(known: {', '.join(sorted(known))})"
        )
    return cls(**options)


def build_scenario(section: ScenarioConfig) -> Scenario:
    """The scenario that a configuration's ``[scenario]`` table names, with its options.

    Parameters
    ----------
    section
        The table read (:class:`stlsynth.config.ScenarioConfig`): the scenario's name (see
        :func:`scenario_class`) and its options, fields of the scenario class.

    Raises
    ------
    ConfigError
        One line naming ``scenario.name``, the unknown key or the bad option.
    """
    cls = scenario_class(section.name)
    known = sorted(f.name for f in dataclasses.fields(cls))
    unknown = sorted(k for k, _ in section.options if k not in known)
    if unknown:
        key = show(unknown[0])[1:-1] if isinstance(unknown[0], str) else show(unknown[0])
        raise ConfigError(f"scenario.{key}: unknown key (known: {', '.join(known)})")
    try:
        return cls(**dict(section.options))
    except FieldError as exc:
        raise exc.readdressed("scenario") from None
    except ConfigError as exc:
        text = str(exc)
        raise ConfigError(text if text.startswith("scenario") else f"scenario: {text}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"scenario: {exc}") from None
