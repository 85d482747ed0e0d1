"""The stages' cache keys: a hash of every field of a stage's sections and of the stages
before it, except those declared not to affect the results."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from stlsynth.config.sections import ExperimentConfig
from stlsynth.hashing import stable_hash
from stlsynth.validation import (
    field_key_role,
)

__all__ = ["KeyStep", "chained_key"]

KeyStep = tuple[str, tuple[str, ...]]
"""One link of the chain of cache keys: a name (a stage, or a part of one that is keyed on
its own, such as a shard of the solve stage) and the configuration sections whose fields
enter the chain there first."""


def chained_key(config: ExperimentConfig, steps: Sequence[KeyStep], step: str) -> str:
    """The cache key of ``step`` under ``config``: a hash of every field that determines
    its results, along the chain ``steps`` (in the order the stages run; the stages
    declare theirs, :func:`stlsynth.stages.keys.stage_key`).

    A field enters the key of the first step that names its section, or of its declared
    ``first_stage`` (see :class:`~stlsynth.validation.KeyRole`), and of every later step:
    each key after the first hashes the key before it. Fields that do not affect the
    results and options not in use (``used_if``) enter no key.

    Raises
    ------
    ValueError
        For a ``step`` that is not one of ``steps``, or a field whose ``first_stage``
        is not.
    """
    names = [name for name, _ in steps]
    if step not in names:
        raise ValueError(f"unknown stage {step!r} (known: {', '.join(names)})")
    key = None
    for name, _ in steps:
        fields = _step_fields(config, steps, name)
        key = stable_hash(fields if key is None else {"after": key, "stage": name, **fields})
        if name == step:
            return key
    raise AssertionError("unreachable")  # pragma: no cover


def _section_step(steps: Sequence[KeyStep], section: str) -> str:
    """The first step that reads ``section``."""
    return next(name for name, sections in steps if section in sections)


def _step_fields(config: ExperimentConfig, steps: Sequence[KeyStep], stage: str) -> dict[str, Any]:
    """The fields that enter the keys first at ``stage``, by section (nested as the
    options are); those of the first stage are those that solved shards were keyed by."""
    out = {}
    for f in dataclasses.fields(config):
        values = _counted(getattr(config, f.name), steps, stage, _section_step(steps, f.name))
        if values:
            out[f.name] = values
    return out


def _counted(options: Any, steps: Sequence[KeyStep], stage: str, first: str) -> dict[str, Any]:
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
        if entry not in [name for name, _ in steps]:
            raise ValueError(f"{type(options).__name__}.{f.name}: unknown stage {entry!r}")
        if dataclasses.is_dataclass(value):
            if inner := _counted(value, steps, stage, entry):
                out[f.name] = inner
        elif entry == stage:
            out[f.name] = value
    return out
