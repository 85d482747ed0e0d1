"""Every example runs at a tiny size and gives consistent numbers."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import numpy as np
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


def test_own_scenario_runs_every_stage_reports_and_exports(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    accuracy = importlib.import_module("own_scenario").main(out=str(tmp_path / "run"))
    assert set(accuracy) == {"single", "clustered"}
    assert all(0.0 <= a <= 1.0 for a in accuracy.values())
    report = (tmp_path / "run" / "report.md").read_text()
    assert "F[0,15] goal & G[0,15] !obs" in report
    pytest.importorskip("onnxruntime")
    from stlsynth.export import read_metadata
    from stlsynth.stages.export import export_run

    path = export_run(tmp_path / "run", "clustered")
    assert read_metadata(path)["scenario"] == "own_scenario:ReachAvoid"  # as the config names it


@pytest.mark.parametrize(
    ("scenario", "message"),
    [
        ({"name": "own_scenario:ReachAvoid", "goal_size": 99}, "scenario.goal_size must be <="),
        ({"name": "own_scenario:ReachAvoid", "nope": 1}, "scenario.nope: unknown key"),
        ({"name": "no_such_module_abc:X"}, "scenario.name: cannot import module"),
        ({"name": "own_scenario:TINY"}, "scenario.name: 'own_scenario:TINY' is not a Scenario"),
        ({"name": "stlsynth.scenarios:Scenario"}, "is abstract"),
        ({"name": "nonesuch"}, "scenario.name: unknown scenario 'nonesuch'"),
    ],
)
def test_a_scenario_named_by_import_path_is_checked_in_one_line(monkeypatch, scenario, message):
    from stlsynth.config import config_from_dict
    from stlsynth.errors import ConfigError
    from stlsynth.experiment import check_config

    monkeypatch.syspath_prepend(str(EXAMPLES))
    with pytest.raises(ConfigError) as info:
        check_config(config_from_dict({"scenario": scenario}))
    assert str(info.value).startswith(message) or message in str(info.value)
    assert "\n" not in str(info.value)


def test_custom_scenario_defines_a_system_and_a_scenario_and_runs_every_stage(
    tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    module = importlib.import_module("custom_scenario")
    accuracy = module.main(out=str(tmp_path / "run"))
    assert set(accuracy) == {"single", "clustered"}
    assert all(0.0 <= a <= 1.0 for a in accuracy.values())
    report = (tmp_path / "run" / "report.md").read_text()
    assert "F[0,20] goal & G[0,20] !walls" in report
    # Neither discs nor the vehicle: two box walls and two points, pooled set by set.
    from stlsynth.stages import load_policy

    policy = load_policy(tmp_path / "run", "clustered")
    assert [s.kind for s in policy.classifier.environment.sets] == ["box", "point"]
    pytest.importorskip("onnxruntime")
    from stlsynth.export import read_metadata
    from stlsynth.stages.export import export_run

    path = export_run(tmp_path / "run", "clustered")
    assert read_metadata(path)["scenario"] == "hovercraft_walls"
    import dataclasses

    from stlsynth.errors import StlsynthError
    from stlsynth.runtime import OnnxRuntime

    scenario = module.HovercraftWalls()
    params = scenario.sample(1, np.random.default_rng(0)).params[0]
    OnnxRuntime(path, scenario, params)  # its own scenario: accepted
    other = dataclasses.replace(scenario, gamma=0.5)  # same text, sizes and sets
    with pytest.raises(StlsynthError, match=r"another scenario \(scenario_fingerprint"):
        OnnxRuntime(path, other, params)
