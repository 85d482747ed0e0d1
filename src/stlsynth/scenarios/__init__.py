"""Scenarios: families of optimal-control problems, named in configurations.

A configuration names a built-in scenario (:data:`SCENARIOS`) or a scenario class of the
user's, ``"package.module:Class"``: a concrete :class:`Scenario` that is a dataclass, whose
fields are the scenario's options (see :func:`scenario_class`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from stlsynth.errors import ConfigError
from stlsynth.plugins import concrete_class
from stlsynth.scenarios.base import Scenario
from stlsynth.scenarios.reach_via_transit import ReachViaTransit

__all__ = ["SCENARIOS", "ReachViaTransit", "Scenario", "make_scenario", "scenario_class"]

#: Built-in scenarios by name (read-only).
SCENARIOS: Mapping[str, type[Scenario]] = MappingProxyType({ReachViaTransit.name: ReachViaTransit})


def scenario_class(name: str) -> type[Scenario]:
    """The scenario class that ``name`` stands for.

    Parameters
    ----------
    name
        A built-in name (:data:`SCENARIOS`), or ``"package.module:Class"``: the module is
        imported and ``Class`` taken from it; it must be a concrete :class:`Scenario` and a
        dataclass (its fields are the options a configuration may set).

    Raises
    ------
    ConfigError
        One line naming ``scenario.name`` and what is wrong.
    """
    if ":" not in name:
        if name in SCENARIOS:
            return SCENARIOS[name]
        known = ", ".join(sorted(SCENARIOS))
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
