"""A configuration from TOML and back: the tables checked key by key, ``--set`` overrides
applied, every value read into the sections of :mod:`stlsynth.config.sections`."""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import tomli_w

from stlsynth.config.sections import ExperimentConfig, ScenarioConfig
from stlsynth.errors import ConfigError
from stlsynth.validation import (
    FieldError,
    frozen,
    is_inline,
    show,
)

__all__ = [
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "load_config",
    "read_config_dict",
    "table_keys",
    "with_overrides",
]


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
    stack = [(v, 1, _key(k)) for k, v in data.items()]
    while stack:
        value, depth, where = stack.pop()
        if depth > MAX_DEPTH:
            raise ConfigError(f"configuration is nested deeper than {MAX_DEPTH} levels")
        if isinstance(value, dict):
            stack.extend((v, depth + 1, f"{where}.{_key(k)}") for k, v in value.items())
        elif isinstance(value, list | tuple):
            stack.extend((v, depth + 1, f"{where}[{i}]") for i, v in enumerate(value))
        elif isinstance(value, float) and math.isnan(value):
            # a nan equals nothing, not even itself: no configuration (or its cache key) holds one
            raise ConfigError(f"{where} must be a finite number, got nan")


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
    options = tuple(sorted(((k, frozen(v)) for k, v in scen.items()), key=lambda kv: kv[0]))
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
