"""Every example runs at a tiny size and gives consistent numbers."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stl_basics():
    out = _load("stl_basics").main(batch=3, horizon=12)
    assert out["exact"] == pytest.approx(out["casadi_exact"], abs=1e-5)
    assert all((e > 0) == s for e, s in zip(out["exact"], out["satisfied"]))
    assert all(g > 0 for g in out["grad_norm"])


def test_solve_and_cluster(tmp_path):
    out = _load("solve_and_cluster").main(n=12, iterations=30, out=str(tmp_path))
    assert 0.0 <= out["satisfied"] <= 1.0
    assert sum(out["sizes"]) == 12 and len(out["sizes"]) == out["n_clusters"]
    assert (tmp_path / "fig_clusters.png").stat().st_size > 10_000
