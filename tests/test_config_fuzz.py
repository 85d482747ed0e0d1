"""Fuzzing of configuration files: whatever the bytes, :func:`load_config` returns a valid
configuration or raises a one-line :class:`ConfigError`; nothing else escapes."""

from __future__ import annotations

import dataclasses
import tempfile
import typing
from pathlib import Path

import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.config import (
    ExperimentConfig,
    ScenarioConfig,
    dump_config,
    load_config,
    table_keys,
)
from stlsynth.errors import ConfigError
from stlsynth.scenarios import SCENARIOS

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [p.read_text(encoding="utf-8") for p in sorted((ROOT / "configs").glob("*.toml"))]


def _section_keys() -> dict[str, list[str]]:
    """The keys of every table a configuration has, from the dataclasses."""
    hints = typing.get_type_hints(ExperimentConfig)
    scenario = [f.name for f in dataclasses.fields(SCENARIOS[ScenarioConfig.name])]
    out = {"scenario": ["name", *scenario]}
    for name in hints:
        if name != "scenario":
            out[name] = list(table_keys(hints[name]))
    return out


SECTIONS = _section_keys()

scalars = (
    st.integers()
    | st.integers(-3, 30)
    | st.floats()
    | st.booleans()
    | st.text(max_size=8)
    | st.sampled_from(["ipopt", "batched", "lstm", "cosine", "rounds", "best", "float64"])
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner),
    max_leaves=8,
)


@st.composite
def documents(draw: typing.Any) -> dict:
    """Tables of mostly known sections and keys, with values of any TOML type."""
    doc: dict = {}
    for _ in range(draw(st.integers(0, 4))):
        section = draw(st.sampled_from(sorted(SECTIONS)) | st.text(min_size=1, max_size=6))
        table = doc.setdefault(section, {})
        for _ in range(draw(st.integers(0, 4))):
            known = SECTIONS.get(section, ["x"])
            key = draw(st.sampled_from(known) | st.text(min_size=1, max_size=6))
            table[key] = draw(values)
    return doc


@st.composite
def mutated_shipped(draw: typing.Any) -> str:
    """A shipped configuration with a few spans replaced by random text."""
    text = draw(st.sampled_from(SHIPPED))
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(text)))
        j = draw(st.integers(i, min(len(text), i + 20)))
        insert = draw(st.text(max_size=10) | st.sampled_from(["nan", "-1", "inf", "[", "{"]))
        text = text[:i] + insert + text[j:]
    return text


def _load(data: bytes) -> ExperimentConfig | None:
    """``load_config`` of a file holding ``data``: the config, or ``None`` for a ConfigError
    (whose message must be one line)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        path.write_bytes(data)
        try:
            config = load_config(path)
        except ConfigError as exc:
            assert "\n" not in str(exc) and str(exc), repr(str(exc))
            return None
        again = Path(tmp) / "again.toml"
        again.write_text(dump_config(config), encoding="utf-8")
        assert load_config(again) == config
        return config


def _check_bytes(data: bytes) -> None:
    _load(data)


def _check_document(doc: dict) -> None:
    _load(tomli_w.dumps(doc).encode())


def _check_text(text: str) -> None:
    _load(text.encode())


FAST = settings(max_examples=150, deadline=None)
SLOW = settings(max_examples=3000, deadline=None)


@FAST
@given(st.binary(max_size=300))
def test_random_bytes_load_or_raise_config_error(data):
    _check_bytes(data)


@FAST
@given(st.text(max_size=300))
def test_random_text_loads_or_raises_config_error(text):
    _check_text(text)


@FAST
@given(documents())
def test_random_documents_of_known_sections_load_or_raise_config_error(doc):
    _check_document(doc)


@FAST
@given(mutated_shipped())
def test_mutated_shipped_configs_load_or_raise_config_error(text):
    _check_text(text)


@pytest.mark.slow
@SLOW
@given(st.binary(max_size=2000) | st.text(max_size=2000).map(str.encode))
def test_random_files_load_or_raise_config_error_long_run(data):
    _check_bytes(data)


@pytest.mark.slow
@SLOW
@given(documents())
def test_random_documents_load_or_raise_config_error_long_run(doc):
    _check_document(doc)


@pytest.mark.slow
@SLOW
@given(mutated_shipped())
def test_mutated_shipped_configs_load_or_raise_config_error_long_run(text):
    _check_text(text)
