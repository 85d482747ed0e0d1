"""Scenarios found by name: built in, registered by a decorator, or declared by an installed
package's entry point."""

from __future__ import annotations

import dataclasses
import textwrap

import pytest

from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError
from stlsynth.scenarios import SCENARIOS, Task, build_scenario, register_scenario, scenario_class

SPEC = "F[0,10] x[0] > 1.0"


@dataclasses.dataclass(frozen=True)
class _Corridor(Task):
    specification: str = SPEC
    horizon: int = 10


def test_a_registered_scenario_is_found_by_its_name_and_a_taken_name_is_refused():
    register_scenario("test_corridor")(_Corridor)
    assert scenario_class("test_corridor") is _Corridor
    config = config_from_dict({"scenario": {"name": "test_corridor", "horizon": 12}})
    assert build_scenario(config.scenario).horizon == 12
    with pytest.raises(ValueError, match="taken by Task"):
        register_scenario("task")(_Corridor)
    with pytest.raises(ValueError, match="not a Scenario class"):
        register_scenario("test_not_one")(dict)
    assert "test_corridor" not in SCENARIOS  # the built-ins stay as they are


def test_a_scenario_of_an_installed_package_is_found_through_its_entry_point(tmp_path, monkeypatch):
    (tmp_path / "corridor_pkg.py").write_text(
        textwrap.dedent(
            f"""
            import dataclasses
            from stlsynth.scenarios import Task

            @dataclasses.dataclass(frozen=True)
            class Corridor(Task):
                specification: str = {SPEC!r}
                horizon: int = 10

            NOT_A_SCENARIO = 3
            """
        )
    )
    info = tmp_path / "corridor_pkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: corridor-pkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[stlsynth.scenarios]\ncorridor = corridor_pkg:Corridor\n"
        "broken = corridor_pkg:NOT_A_SCENARIO\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cls = scenario_class("corridor")
    assert cls.__name__ == "Corridor" and cls().spec_text() == SPEC
    with pytest.raises(ConfigError, match=r"^scenario\.name: entry point 'broken'.*not a Scenario"):
        scenario_class("broken")
    with pytest.raises(ConfigError, match=r"known: .*corridor.*reach_via_transit"):
        scenario_class("nonesuch")
