"""The stages' cache keys: a hash of every field of a stage's sections and of the stages
before it, except those declared not to affect the results."""

from __future__ import annotations

import dataclasses
from typing import Any

from stlsynth.config.sections import ExperimentConfig
from stlsynth.hashing import stable_hash
from stlsynth.validation import (
    field_key_role,
)

__all__ = ["STAGES", "stage_key"]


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
