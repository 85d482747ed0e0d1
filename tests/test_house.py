"""House rules of the source tree that review alone does not keep: short functions, no
private name used across modules, and imports that point down the layers that
docs/architecture.md draws."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "stlsynth"
MAX_FUNCTION_LINES = 60
MAX_MODULE_LINES = 600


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


def _long_module(path: Path) -> str | None:
    """``"path (n lines)"`` for a module of more than the limit's lines, else None."""
    n = len(path.read_text(encoding="utf-8").splitlines())
    shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    return f"{shown} ({n} lines)" if n > MAX_MODULE_LINES else None


def test_no_module_in_the_library_is_longer_than_the_limit():
    assert [m for path in _python_files(SRC) if (m := _long_module(path))] == []


def test_the_module_length_rule_counts_lines(tmp_path):
    short, long = tmp_path / "short.py", tmp_path / "long.py"
    short.write_text("x = 1\n" * MAX_MODULE_LINES)
    long.write_text("x = 1\n" * (MAX_MODULE_LINES + 1))
    assert _long_module(short) is None
    assert _long_module(long) == f"{long} ({MAX_MODULE_LINES + 1} lines)"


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


# ------------------------------------------------------------------------------ layers

ARCHITECTURE = ROOT / "docs" / "architecture.md"


def documented_layers(text: str) -> dict[str, int]:
    """The layer table of docs/architecture.md: each listed module or package name to its
    layer number (0 the lowest)."""
    section = text.split("## The layers", 1)[1].split("\n## ", 1)[0]
    layers: dict[str, int] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].isdigit():
            continue
        for name in re.findall(r"`(stlsynth(?:\.\w+)*)`", cells[2]):
            assert name not in layers, f"{name} is listed twice"
            layers[name] = int(cells[0])
    return layers


def layer_of(module: str, layers: dict[str, int]) -> int | None:
    """The layer of ``module``: that of the longest listed name that is it or a package
    above it; the root ``stlsynth`` stands for its ``__init__`` and ``__main__`` alone."""
    if module in ("stlsynth", "stlsynth.__main__"):
        return layers.get("stlsynth")
    parts = module.split(".")
    for cut in range(len(parts), 1, -1):
        name = ".".join(parts[:cut])
        if name in layers:
            return layers[name]
    return None


def _is_module(name: str) -> bool:
    path = SRC.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports_of(path: Path) -> list[tuple[int, str]]:
    """Every ``stlsynth`` module that ``path`` imports, with the line: at module level, in
    functions and under ``TYPE_CHECKING`` alike (``from a import b`` imports ``a.b`` where
    that is a module, else ``a``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    own = _module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((node.lineno, sub if _is_module(sub) else base))
    return sorted((line, name) for line, name in found if name.split(".")[0] == "stlsynth")


def _source_modules() -> dict[str, Path]:
    return {_module_name(path): path for path in _python_files(SRC)}


def test_the_layer_table_lists_modules_that_exist_and_places_every_module():
    layers = documented_layers(ARCHITECTURE.read_text(encoding="utf-8"))
    assert len(set(layers.values())) >= 10  # the page does draw the layers
    assert [name for name in layers if not _is_module(name)] == []
    assert [m for m in _source_modules() if layer_of(m, layers) is None] == []


def upward_imports(layers: dict[str, int]) -> set[tuple[str, str]]:
    """``(importer, imported)`` for every import of a module of a higher layer."""
    found = set()
    for module, path in _source_modules().items():
        for _, target in imports_of(path):
            if layer_of(target, layers) > layer_of(module, layers):
                found.add((module, target))
    return found


def test_every_import_points_down_the_documented_layers():
    upward = upward_imports(documented_layers(ARCHITECTURE.read_text(encoding="utf-8")))
    assert sorted(upward) == []


def test_the_layer_rule_sees_imports_in_functions_and_under_type_checking():
    path = SRC / "_probe_layers.py"
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from stlsynth.training import fit_controller\n"
        "def f():\n    import stlsynth.stages.train\n    from stlsynth import stl\n"
        "from stlsynth.errors import ConfigError\n"
    )
    try:
        path.write_text(source)
        found = imports_of(path)
    finally:
        path.unlink(missing_ok=True)
    assert found == [
        (3, "stlsynth.training"),
        (5, "stlsynth.stages.train"),
        (6, "stlsynth.stl"),
        (7, "stlsynth.errors"),
    ]
    layers = {"stlsynth.errors": 0, "stlsynth.stl": 1, "stlsynth.stages": 10}
    assert layer_of("stlsynth.stages.train", layers) == 10
    assert layer_of("stlsynth.stlx", layers) is None


def test_reading_a_configuration_imports_neither_torch_nor_casadi():
    code = (
        "import sys\nimport stlsynth.config\n"
        "stlsynth.config.load_config(sys.argv[1])\n"
        "heavy = sorted({'torch', 'casadi', 'sklearn'} & set(sys.modules))\n"
        "mine = sorted(m for m in sys.modules if m.startswith('stlsynth.'))\n"
        "print(heavy, ' '.join(mine))\n"
    )
    config = SRC / "configs" / "quick.toml"
    env = {**os.environ, "PYTHONPATH": str(SRC.parent)}
    done = subprocess.run(
        [sys.executable, "-c", code, str(config)], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    heavy, _, mine = done.stdout.strip().partition(" ")
    assert heavy == "[]"
    # Every module of the package it loaded is of the foundation (layer 0 of the doc).
    layers = documented_layers(ARCHITECTURE.read_text(encoding="utf-8"))
    assert {m: layer_of(m, layers) for m in mine.split()} == dict.fromkeys(mine.split(), 0)
