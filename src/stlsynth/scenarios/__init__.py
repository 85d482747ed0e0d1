"""Scenarios: families of optimal-control problems, registered by name for configs."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from stlsynth.errors import ConfigError
from stlsynth.scenarios.base import Scenario
from stlsynth.scenarios.reach_via_transit import ReachViaTransit

__all__ = ["SCENARIOS", "ReachViaTransit", "Scenario", "make_scenario"]

#: Built-in scenarios by name (read-only).
SCENARIOS: Mapping[str, type[Scenario]] = MappingProxyType({ReachViaTransit.name: ReachViaTransit})


def make_scenario(name: str, **options: Any) -> Scenario:
    """Build a registered scenario from its name and options.

    Raises
    ------
    ConfigError
        For an unknown name or an option the scenario does not have.
    """
    try:
        cls = SCENARIOS[name]
    except KeyError:
        raise ConfigError(
            f"scenario.name: unknown scenario {name!r} (known: {', '.join(sorted(SCENARIOS))})"
        ) from None
    import dataclasses

    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(
            f"scenario: unknown option(s) {', '.join(unknown)} for {name} "
            f"(known: {', '.join(sorted(known))})"
        )
    return cls(**options)
