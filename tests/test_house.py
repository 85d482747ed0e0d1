"""House rules of the source tree that review alone does not keep: short functions and no
private name used across modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "stlsynth"
MAX_FUNCTION_LINES = 60


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _python_files(*folders: Path) -> list[Path]:
    return sorted(p for folder in folders for p in folder.rglob("*.py"))


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _private_uses(path: Path) -> list[str]:
    """``from stlsynth.x import _y`` and ``x._y`` on a name imported from stlsynth."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    own = _module_name(path) if path.is_relative_to(SRC) else None
    imported: set[str] = set()
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("stlsynth"):
            for alias in node.names:
                imported.add(alias.asname or alias.name)
                if _is_private(alias.name) and node.module != own:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("stlsynth"):
                    imported.add((alias.asname or alias.name).split(".")[0])
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and _is_private(node.attr)
            and isinstance(node.value, ast.Name)
            and node.value.id in imported
        ):
            found.append(f"{path.relative_to(ROOT)}:{node.lineno} uses {node.value.id}.{node.attr}")
    return found


def test_no_private_name_is_used_across_modules():
    files = _python_files(SRC, ROOT / "tests", ROOT / "benchmarks", ROOT / "examples")
    offenders = [use for path in files for use in _private_uses(path)]
    assert offenders == []


def _long_functions(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1})"
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]


def test_no_function_in_the_library_is_longer_than_the_limit():
    offenders = [f for path in _python_files(SRC) for f in _long_functions(path)]
    assert offenders == []


@pytest.mark.parametrize(
    "source, expected",
    [
        ("from stlsynth.models.policy import _rollout\n", ["imports _rollout"]),
        ("from stlsynth.training import loop\nloop._resume()\n", ["uses loop._resume"]),
        ("from stlsynth.models import Policy\nPolicy.__init__\n", []),
        ("import os\nos._exit\n", []),
    ],
)
def test_the_private_name_rule_sees_imports_and_attributes(tmp_path, source, expected):
    path = ROOT / "tests" / f"_probe_{tmp_path.name}.py"
    try:
        path.write_text(source)
        found = [use.split(" ", 1)[1] for use in _private_uses(path)]
    finally:
        path.unlink(missing_ok=True)
    assert found == expected


def test_the_length_rule_counts_lines(tmp_path):
    path = ROOT / "tests" / f"_probe_{tmp_path.name}.py"
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    try:
        path.write_text(f"def long():\n{body}\n\ndef short():\n    return 1\n")
        found = _long_functions(path)
    finally:
        path.unlink(missing_ok=True)
    assert [f.split(" ", 1)[1] for f in found] == [f"long ({MAX_FUNCTION_LINES + 1})"]
