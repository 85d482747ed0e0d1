"""docs/architecture.md stays true: every ``stlsynth...`` name it mentions in backticks
exists, every file of the repository it names exists, and its stage table lists the
pipeline's stages in order."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

import stlsynth.stages

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "architecture.md"


def _backticked(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", text)


def _dotted_names(text: str) -> list[str]:
    """The dotted ``stlsynth...`` names in backticks, less any call's arguments."""
    names = (re.match(r"stlsynth(\.\w+)+", t) for t in _backticked(text))
    return sorted({m.group(0) for m in names if m})


def resolve(name: str) -> object:
    """The object a dotted name denotes: its longest importable module, then attributes.

    Raises
    ------
    LookupError
        When no prefix imports or an attribute is missing.
    """
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for i, attr in enumerate(parts[cut:], start=cut):
            if not hasattr(obj, attr):
                raise LookupError(f"{'.'.join(parts[:i])} has no {attr!r}")
            obj = getattr(obj, attr)
        return obj
    raise LookupError(f"no module of {name!r} imports")


def test_every_stlsynth_name_on_the_page_exists():
    names = _dotted_names(PAGE.read_text(encoding="utf-8"))
    assert len(names) > 30  # the page does speak of the code
    missing = []
    for name in names:
        try:
            resolve(name)
        except LookupError as err:
            missing.append(f"{name}: {err}")
    assert missing == []


def test_every_repository_file_on_the_page_exists():
    text = PAGE.read_text(encoding="utf-8")
    paths = set(re.findall(r"\b((?:src|tests|docs)/[\w/.]+\w)", text))
    assert paths and sorted(p for p in paths if not (ROOT / p).exists()) == []


def test_the_stage_table_lists_the_pipeline_in_order():
    text = PAGE.read_text(encoding="utf-8")
    rows = re.findall(r"^\| (\w+) \| `stlsynth\.stages\.(\w+)` \|", text, flags=re.MULTILINE)
    assert rows == [(s.name, s.name) for s in stlsynth.stages.PIPELINE]


@pytest.mark.parametrize(
    ("text", "found"),
    [
        ("use `stlsynth.stages.run(config, out)` or `stlsynth run`", ["stlsynth.stages.run"]),
        ("`stlsynth.rundir.RunDir.read_json`, ...", ["stlsynth.rundir.RunDir.read_json"]),
        ("`src/stlsynth/x.py` and `tests`", []),
    ],
)
def test_names_are_read_from_backticks_without_their_arguments(text, found):
    assert _dotted_names(text) == found


@pytest.mark.parametrize(
    "name", ["stlsynth.stages.no_such", "stlsynth.nosuchmodule.x", "stlsynth.rundir.RunDir.nope"]
)
def test_a_name_that_does_not_exist_is_found_out(name):
    with pytest.raises(LookupError):
        resolve(name)
