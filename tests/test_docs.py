"""The API reference covers the public API: every public module is on the page, and every
public class and function has a docstring to render."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import json
import pkgutil
import re
from pathlib import Path

import numpy as np

import stlsynth

ROOT = Path(__file__).resolve().parents[1]
API_PAGE = ROOT / "docs" / "api.md"


def _public_modules() -> list[str]:
    """``stlsynth`` and every module below it whose dotted name has no private part."""
    names = ["stlsynth"]
    for info in pkgutil.walk_packages(stlsynth.__path__, "stlsynth."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(names)


def _documented_modules() -> set[str]:
    return set(re.findall(r"^::: (stlsynth[\w.]*)", API_PAGE.read_text(), re.MULTILINE))


def _owner(name: str, documented: set[str]) -> str | None:
    """The documented module or package that renders ``name`` (itself or a parent)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in documented:
            return ".".join(parts[:i])
    return None


def test_every_public_module_is_on_the_api_page():
    documented = _documented_modules()
    missing = []
    for name in _public_modules():
        module = importlib.import_module(name)
        exported = getattr(module, "__all__", None)
        # A module is covered by its own entry, or by a package entry that re-exports it all.
        if name in documented:
            continue
        parent = _owner(name, documented)
        if parent is None or not exported:
            if exported:
                missing.append(name)
            continue
        reexported = set(getattr(importlib.import_module(parent), "__all__", ()))
        if not set(exported) <= reexported:
            missing.append(f"{name} ({sorted(set(exported) - reexported)} not in {parent})")
    assert missing == []


def test_every_public_class_and_function_has_a_docstring():
    undocumented = []
    for name in _public_modules():
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", ()):
            obj = getattr(module, attr)
            if (inspect.isclass(obj) or inspect.isfunction(obj)) and not (
                obj.__doc__ and obj.__doc__.strip()
            ):
                undocumented.append(f"{name}.{attr}")
    assert undocumented == []


def test_the_api_page_names_only_modules_that_exist():
    for name in _documented_modules():
        importlib.import_module(name)


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_recorded_run_renders_its_own_metrics_on_the_results_page():
    hooks = _hooks()
    records = hooks.records()
    assert "quick" in records
    page = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert hooks.MARKER in page
    rendered = hooks.on_page_markdown(page, _Page("results.md"), None, None)
    for record in records.values():
        for name, row in record["evaluate"]["metrics"].items():
            assert f"{row['accuracy']:.3f} [{row['accuracy_ci_low']:.3f}" in rendered, name
        assert record["command"] in rendered and record["commit"] in rendered
        if "optimal_satisfied" in record:
            assert f", {record['optimal_satisfied']:.3f} of them satisfied, in " in rendered
        for name, seeds in record.get("seeds", {}).get("accuracy", {}).items():
            each = " / ".join(f"{a:.3f}" for a in seeds)
            assert (
                f"| {np.mean(seeds):.3f} | [{min(seeds):.3f}, {max(seeds):.3f}] | {each} |"
                in rendered
            ), name
    assert hooks.on_page_markdown(page, _Page("index.md"), None, None) == page


class _Page:
    def __init__(self, src_path):
        self.file = type("File", (), {"src_path": src_path})()


def _readme_prose() -> str:
    """The README with its line breaks as spaces, so that a phrase may wrap."""
    return " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())


def _rendered_results(hooks) -> str:
    page = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    return hooks.on_page_markdown(page, _Page("results.md"), None, None)


def test_the_readme_headline_table_is_the_recorded_quick_run():
    hooks = _hooks()
    record = hooks.records()["quick"]
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert hooks.metrics_table(record) in readme
    for how in ("command", "wall", "machine"):
        assert " ".join(record[how].split()) in _readme_prose(), how
    # The commit that produced it is on the results page, not on the front page.
    assert record["commit"] not in readme
    assert record["commit"] in _rendered_results(hooks)


def test_the_readme_scenario_table_is_the_recorded_bench_of_every_built_in_scenario():
    hooks = _hooks()
    spec = importlib.util.spec_from_file_location("bench_scenarios", hooks.BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    record = json.loads(bench.RECORD.read_text(encoding="utf-8"))
    assert [row["scenario"] for row in record["rows"]] == bench.scenario_names()
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert bench.table(record) in readme and record["commit"] not in readme
    for how in ("command", "machine"):
        assert " ".join(record[how].split()) in _readme_prose(), how
    rendered = hooks.on_page_markdown("<!-- scenario table -->", _Page("results.md"), None, None)
    assert bench.table(record, detail=True) in rendered and record["commit"] in rendered


def test_the_readme_is_a_front_page():
    """At most 150 lines, no commit hashes, and no install of a package that is not published."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 150
    words = re.findall(r"\b[0-9a-f]{7,40}\b", readme)
    hashes = [w for w in words if re.search(r"[a-f]", w) and re.search(r"[0-9]", w)]
    assert hashes == []
    assert re.search(r"pip install\s+['\"]?stlsynth\b", readme) is None
