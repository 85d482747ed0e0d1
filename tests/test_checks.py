"""The contract checks (stlsynth.checks) pass on every built-in system, scenario, example and
controller kind, and catch a user's system, scenario or controller that breaks its contract
in one line naming the part; ``stlsynth check-scenario`` runs them from the command line."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import casadi
import numpy as np
import pytest
import torch
from torch import nn

from stlsynth.builtin_configs import config_names, config_path
from stlsynth.checks import check_controller, check_scenario, check_system
from stlsynth.cli import main
from stlsynth.config import load_config
from stlsynth.data import Instances
from stlsynth.errors import CheckError, StlsynthError
from stlsynth.models import KINDS, Controller
from stlsynth.scenarios import SYSTEMS, Scenario, build_scenario
from stlsynth.stl import Circle, FunctionPredicate, parse
from stlsynth.systems import DoubleIntegrator, System

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _one_line(info: pytest.ExceptionInfo) -> str:
    message = str(info.value)
    assert "\n" not in message
    assert isinstance(info.value, StlsynthError)
    return message


def _caught(check: Any, piece: Any, message: str) -> None:
    """``check(piece)`` raises a CheckError of one line that starts with ``message``."""
    with pytest.raises(CheckError) as info:
        check(piece)
    assert _one_line(info).startswith(message)


# ------------------------------------------------------------------ built-in pieces pass


@pytest.mark.parametrize("kind", sorted(SYSTEMS))
def test_every_built_in_system_passes(kind):
    lines = check_system(SYSTEMS[kind]())
    assert lines and all(SYSTEMS[kind].__name__ in line for line in lines)


@pytest.mark.parametrize("name", config_names())
def test_every_built_in_configuration_scenario_passes(name):
    scenario = build_scenario(load_config(config_path(name)).scenario)
    lines = check_scenario(scenario, samples=2)
    assert any("to_casadi agrees" in line for line in lines)


@pytest.mark.parametrize(
    ("module", "cls"), [("custom_scenario", "HovercraftWalls"), ("own_scenario", "ReachAvoid")]
)
def test_the_examples_pass(module, cls, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    scenario = getattr(importlib.import_module(module), cls)()
    lines = check_scenario(scenario, samples=2)
    assert lines[0].startswith(type(scenario.system).__name__)


BUILT_IN_CONTROLLERS = sorted(
    kind
    for kind, cls in KINDS.items()
    if issubclass(cls, Controller) and cls.__module__.startswith("stlsynth.")
)


def test_the_built_in_controllers_are_all_checked():
    assert {"RNNController", "ModeConditionedController"} <= set(BUILT_IN_CONTROLLERS)


@pytest.mark.parametrize("kind", BUILT_IN_CONTROLLERS)
def test_every_registered_controller_kind_passes(kind):
    lines = check_controller(KINDS[kind], samples=4)
    assert any("gradients reach" in line for line in lines)


# ------------------------------------------------------------------ a user's kinematic bicycle


@dataclass(frozen=True)
class Bicycle(System):
    """``x = [x, y, theta, v]``, ``u = [accel, steer]``, forward Euler; ``flipped`` turns
    the sign of the heading's update in the CasADi step (the bug to catch)."""

    dt: float = 0.1
    wheelbase: float = 1.0
    flipped: bool = False

    n_x = 4
    n_u = 2
    u_min = (-2.0, -0.5)
    u_max = (2.0, 0.5)
    state_names = ("x", "y", "theta", "v")
    heading_dim = 2

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        px, py, th, v = x.unbind(-1)
        a, steer = u.unbind(-1)
        turn = v / self.wheelbase * torch.tan(steer)
        return torch.stack(
            [
                px + self.dt * v * torch.cos(th),
                py + self.dt * v * torch.sin(th),
                th + self.dt * turn,
                v + self.dt * a,
            ],
            -1,
        )

    def step_casadi(self, x: Any, u: Any) -> Any:
        turn = x[3] / self.wheelbase * casadi.tan(u[1])
        sign = -1.0 if self.flipped else 1.0
        return casadi.vertcat(
            x[0] + self.dt * x[3] * casadi.cos(x[2]),
            x[1] + self.dt * x[3] * casadi.sin(x[2]),
            x[2] + sign * self.dt * turn,
            x[3] + self.dt * u[0],
        )


@dataclass(frozen=True)
class NamelessBicycle(Bicycle):
    state_names = ()


def test_a_correct_bicycle_passes():
    assert "Bicycle.step_casadi agrees" in check_system(Bicycle())[2]


def test_a_sign_error_in_the_casadi_heading_is_named_by_its_state_component():
    with pytest.raises(CheckError) as info:
        check_system(Bicycle(flipped=True))
    message = _one_line(info)
    assert message.startswith(
        "Bicycle.step_casadi disagrees with step in state component 2 (theta) by "
    )
    assert "at x=[" in message and "u=[" in message
    with pytest.raises(CheckError, match=r"in state component 2 by "):
        check_system(NamelessBicycle(flipped=True))


@dataclass(frozen=True)
class Flawed(Bicycle):
    """A bicycle with one flaw of the torch side, picked by ``flaw``."""

    flaw: str = ""

    @property
    def u_max(self) -> tuple[float, ...]:  # type: ignore[override]
        return (-3.0, 0.5) if self.flaw == "bounds" else (2.0, 0.5)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = super().step(x, u)
        if self.flaw == "float64":
            return out.double()
        if self.flaw == "shape":
            return out[:, :3]
        if self.flaw == "nan":
            return out / (x[:, :1] * 0)
        return out

    def clip(self, u: torch.Tensor) -> torch.Tensor:
        return u if self.flaw == "clip" else super().clip(u)


@pytest.mark.parametrize(
    ("flaw", "message"),
    [
        ("bounds", "Flawed: u_min < u_max fails in control component 0"),
        ("float64", "Flawed.step returned torch.float64 from torch.float32"),
        ("shape", "Flawed.step returned (16, 3) from states (16, 4)"),
        ("nan", "Flawed.step is not finite in state component 0 (x)"),
        ("clip", "Flawed.clip leaves the bounds in control component"),
    ],
)
def test_a_broken_system_is_caught_in_one_line(flaw, message):
    _caught(check_system, Flawed(flaw=flaw), message)


# ------------------------------------------------------------------ a user's scenario


@dataclass(frozen=True)
class LineGoal(Scenario):
    """Reach the band ``|p1 - 4| < 1`` within ``horizon`` steps, avoiding one disc; ``flaw``
    breaks one part of the contract."""

    horizon: int = 10
    gamma: float = 0.01
    flaw: str = ""
    system: DoubleIntegrator = field(default=DoubleIntegrator(2, 0.3))

    name: ClassVar[str] = "line_goal"

    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        if self.flaw == "sampler":
            raise ValueError("no instances today")
        draw = np.random.default_rng() if self.flaw == "random" else rng
        x0 = np.zeros((n, 4))
        x0[:, :2] = draw.uniform(-0.5, 0.5, (n, 2))
        centre = draw.uniform(1.5, 2.5, (n, 2))
        params = np.concatenate([centre, np.full((n, 1), 0.6)], 1)[:, None, :]
        return Instances(x0, params, np.arange(n, dtype=np.int64))

    def spec(self, params: Any) -> Any:
        offset = 0.5 if self.flaw == "casadi" else 0.0
        goal = FunctionPredicate(
            lambda s: 1.0 - (s[..., 0] - 4.0).abs(),
            name="goal",
            casadi_fn=lambda t: 1.0 + offset - casadi.fabs(t[:, 0] - 4.0),
            width=1,
        )
        if isinstance(params, (casadi.SX, casadi.MX, casadi.DM)):
            disc = Circle(params[0, 0:2].T, params[0, 2])
        else:  # (B, 1, 3) or (1, 3): the disc's row
            row = params[..., 0, :]
            disc = Circle(row[..., :2], row[..., 2])
        text = f"F[0,{self.horizon}] goal & G[0,{self.horizon}] !obs"
        return parse(text, predicates={"goal": goal, "obs": disc})

    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        return torch.sqrt((u * u).sum(-1) + eps)

    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        scale = 2.0 if self.flaw == "cost" else 1.0
        return scale * casadi.sqrt(casadi.sumsqr(u) + eps)

    def environment(self) -> Any:
        from stlsynth.environment import Environment

        return Environment.of_width(3, 2, 2 if self.flaw == "environment" else 1)


def test_a_correct_scenario_passes():
    lines = check_scenario(LineGoal())
    assert lines[3].startswith("LineGoal: 4 instances of x0 (4,) and params (1, 3)")


def test_a_predicate_whose_casadi_form_has_an_offset_is_caught_and_named():
    with pytest.raises(CheckError) as info:
        check_scenario(LineGoal(flaw="casadi"))
    message = _one_line(info)
    assert message.startswith("LineGoal.spec: to_casadi disagrees with robustness (exact) by 0.5")
    assert "first in predicate 'goal' at step" in message


@pytest.mark.parametrize(
    ("flaw", "message"),
    [
        ("sampler", "LineGoal.instances(0, 'check', range(4)) raised ValueError: no instances"),
        ("random", "LineGoal.sample is not reproducible"),
        ("environment", "LineGoal.environment() describes 2 rows of width 3"),
        ("cost", "LineGoal.control_cost_casadi disagrees with control_cost (eps=0) by"),
    ],
)
def test_a_broken_scenario_is_caught_in_one_line(flaw, message):
    _caught(check_scenario, LineGoal(flaw=flaw), message)


def test_a_class_where_an_instance_is_due_is_named():
    _caught(check_system, Bicycle, "Bicycle is a class (a subclass of System); pass an instance")
    _caught(check_scenario, Bicycle(), "Bicycle is not a stlsynth Scenario")
    with pytest.raises(ValueError, match="samples must be an integer >= 1"):
        check_scenario(LineGoal(), samples=0)


def test_a_scenario_checks_its_system_first():
    with pytest.raises(CheckError, match=r"^Bicycle\.step_casadi disagrees .* 2 \(theta\)"):
        check_scenario(LineGoal(system=Bicycle(flipped=True)))  # type: ignore[arg-type]


# ------------------------------------------------------------------ a user's controller


class ChecksUnbounded(Controller):
    """``u = W x``: a linear law that forgets the control bounds (the bug to catch)."""

    def __init__(self, n_x: int, n_u: int, bounded: bool = False):
        super().__init__()
        self.n_x, self.n_u, self.bounded = n_x, n_u, bounded
        self.lin = nn.Linear(n_x, n_u)

    @classmethod
    def for_system(cls, system, options, environment):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            return cls(system.n_x, system.n_u, bounded=options.hidden == 9)

    def initial_state(self, x0, params):
        return ()

    def step(self, x, params, state):
        u = self.lin(x)
        return (0.5 * torch.tanh(u) if self.bounded else u), state

    def architecture(self):
        return {"kind": self.kind, "n_x": self.n_x, "n_u": self.n_u, "bounded": self.bounded}


def test_a_controller_whose_controls_leave_the_bounds_is_caught():
    with pytest.raises(CheckError) as info:
        check_controller(ChecksUnbounded)
    message = _one_line(info)
    assert message.startswith("ChecksUnbounded.step gave control component ")
    assert "outside [-0.5, 0.5], at state x=[" in message


def test_the_same_controller_with_bounded_controls_passes():
    assert (
        "gradients reach its 2 parameter tensors" in check_controller(ChecksUnbounded, hidden=9)[2]
    )


def test_what_is_not_a_registered_controller_class_is_refused():
    with pytest.raises(CheckError, match=r"^int is not a stlsynth\.models\.Controller class"):
        check_controller(int)  # type: ignore[arg-type]
    with pytest.raises(CheckError, match=r"^Controller is abstract \(it does not define"):
        check_controller(Controller)


# ------------------------------------------------------------------ the command line

USER_MODULE = """
from dataclasses import dataclass

from own_scenario import ReachAvoid


@dataclass(frozen=True)
class Raises(ReachAvoid):
    def sample(self, n, rng):
        raise ValueError("no instances today")


class NotAScenario:
    pass
"""


@pytest.fixture
def user_path(tmp_path, monkeypatch):
    """A folder on the path with the user's module (a scenario whose sampler raises, a
    class that is not a scenario) and a module that fails as it is imported."""
    (tmp_path / "user_scenarios.py").write_text(USER_MODULE)
    (tmp_path / "broken_module.py").write_text("raise RuntimeError('it does not import')\n")
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def _stlsynth(*args: str, path: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": f"{path}:{EXAMPLES}:{ROOT / 'src'}", "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "stlsynth", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=300,
    )


def test_check_scenario_on_a_built_in_configuration_prints_what_it_checked(user_path):
    done = _stlsynth("check-scenario", "stlpy_reach_avoid", path=user_path)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "stlpy_reach_avoid: Task on DoubleIntegrator"
    assert any("DoubleIntegrator.step_casadi agrees with step" in line for line in lines)
    assert any("to_casadi agrees with robustness" in line for line in lines)
    assert lines[-1] == "every check passed" and len(lines) < 10


def test_check_scenario_whose_sampler_raises_is_one_line_with_status_2(user_path):
    done = _stlsynth("check-scenario", "user_scenarios:Raises", path=user_path)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.splitlines() == [
        "stlsynth: error: Raises.instances(0, 'check', range(4)) raised ValueError: "
        "no instances today"
    ]


def test_check_scenario_of_a_class_and_of_a_configuration_file(user_path, capsys):
    assert main(["check-scenario", "own_scenario:ReachAvoid", "--samples", "2"]) == 0
    assert capsys.readouterr().out.startswith("own_scenario:ReachAvoid: ReachAvoid on ")
    path = user_path / "mine.toml"
    path.write_text(config_path("stlpy_reach_avoid").read_text())
    assert main(["check-scenario", str(path), "--samples", "2"]) == 0
    assert "every check passed" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("user_scenarios:NotAScenario", "'user_scenarios:NotAScenario' is not a Scenario class"),
        ("user_scenarios:Nothing", "user_scenarios:Nothing: module 'user_scenarios' has no attr"),
        ("no_such_module_xyz:X", "no_such_module_xyz:X: cannot import module 'no_such_module_x"),
        ("broken_module:X", "broken_module:X: importing module 'broken_module' raised Runtime"),
        ("stlsynth.scenarios:Scenario", "'stlsynth.scenarios:Scenario' is abstract"),
        ("nonesuch", "'nonesuch' is neither a configuration file nor a built-in"),
    ],
)
def test_check_scenario_bad_input_is_one_line_with_status_2(user_path, capsys, target, message):
    assert main(["check-scenario", target]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"stlsynth: error: {message}")
    assert captured.err.count("\n") == 1
