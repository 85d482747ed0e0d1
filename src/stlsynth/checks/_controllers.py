""":func:`check_controller`: the :class:`~stlsynth.models.Controller` contract."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stlsynth.checkpoints import load_module, save_module
from stlsynth.checks._common import call, calling, fail, shape_of, show, worst
from stlsynth.models import KINDS, Controller, rollout
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.systems import System

__all__ = ["DEFAULT_TASK", "check_controller"]

#: The built-in configuration whose scenario a controller is checked on by default.
DEFAULT_TASK = "stlpy_reach_avoid"


def check_controller(
    cls: type[Controller],
    scenario: Scenario | None = None,
    *,
    samples: int = 8,
    seed: int = 0,
    hidden: int = 8,
) -> list[str]:
    """Check that a controller class keeps the :class:`~stlsynth.models.Controller` contract.

    One is built by ``cls.for_system(scenario.system, options, scenario.environment())``,
    as the train stage builds one, and tried on instances and on far-away states.

    Parameters
    ----------
    cls
        The controller class (not an instance).
    scenario
        The scenario to build it for; by default that of the built-in configuration
        :data:`DEFAULT_TASK` (a double integrator avoiding a box).
    samples, seed
        How many instances (and far-away states) to try, and their seed (and the weights').
    hidden
        The controller's size (``ControllerOptions.hidden``), small to be quick.

    Returns
    -------
    list of str
        What was checked, one line each.

    Raises
    ------
    CheckError
        One line naming the class, the method and the part that fails: not a registered
        concrete controller, a shape, controls outside the bounds (naming the component and
        the state), an architecture that is not JSON with its ``kind``, a save and load that
        changes the controls, or a parameter no gradient of a rollout reaches.
    """
    name = getattr(cls, "__name__", repr(cls))
    _check_class(cls, name)
    scenario, system = _with_system(scenario)
    model = _build(cls, name, scenario, hidden, seed)
    x0, params = _inputs(model, name, scenario, samples, seed)
    _check_steps(model, name, system, x0, params)
    rng = np.random.default_rng(seed)
    for scale in (1e2, 1e6):
        far = torch.as_tensor(scale * rng.standard_normal(tuple(x0.shape)), dtype=x0.dtype)
        _check_steps(model, name, system, far, params)
    arch = _check_architecture(model, name)
    _check_roundtrip(model, name, system, x0, params, scenario.horizon)
    n_params = _check_gradients(model, name, system, x0, params, scenario.horizon)
    return [
        f"{name}: registered as {cls.kind!r}; for_system builds one for "
        f"{type(scenario).__name__} ({type(system).__name__})",
        f"{name}.initial_state and step: shapes for {samples} instances; controls inside "
        "the bounds, also from states of size 1e2 and 1e6",
        f"{name}.architecture() is JSON ({len(arch)} keys); save_module/load_module keeps "
        f"the controls; gradients reach its {n_params} parameter tensors through rollout",
    ]


def _check_class(cls: Any, name: str) -> None:
    """A concrete Controller class, registered under its kind."""
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        fail(f"{name} is not a stlsynth.models.Controller class")
    missing = sorted(getattr(cls, "__abstractmethods__", ()))
    if missing:
        fail(f"{name} is abstract (it does not define {', '.join(missing)})")
    if KINDS.get(cls.kind) is not cls:
        fail(f"{name} is not registered in stlsynth.models.KINDS under its kind {cls.kind!r}")


def _with_system(scenario: Scenario | None) -> tuple[Scenario, System]:
    """The scenario (by default :data:`DEFAULT_TASK`'s) and its system."""
    from stlsynth.builtin_configs import config_path
    from stlsynth.config import load_config

    if scenario is None:
        scenario = build_scenario(load_config(config_path(DEFAULT_TASK)).scenario)
    return scenario, scenario.system


def _build(cls: type[Controller], name: str, scenario: Scenario, hidden: int, seed: int) -> Any:
    """``cls.for_system`` with small options; an instance of ``cls``."""
    from stlsynth.options import ControllerOptions

    options = ControllerOptions(hidden=hidden, seed=seed)
    what = f"{name}.for_system"
    model = call(what, cls.for_system, scenario.system, options, scenario.environment())
    if not isinstance(model, cls):
        fail(f"{what} returned {shape_of(model)}; expected a {name}")
    model.eval()
    return model


def _inputs(
    model: Controller, name: str, scenario: Scenario, samples: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``samples`` instances of ``scenario`` as tensors of the model's dtype; the model's
    normalisation fitted on them."""
    inst = scenario.instances(seed, "check", range(samples))
    like = next(iter(model.parameters()), torch.zeros((), dtype=torch.float32))
    x0 = torch.as_tensor(inst.x0, dtype=like.dtype)
    params = torch.as_tensor(inst.params, dtype=like.dtype)
    call(f"{name}.fit_normalization", model.fit_normalization, x0, params)
    return x0, params


def _check_state(name: str, what: str, state: Any, B: int) -> None:
    if not isinstance(state, tuple) or not all(isinstance(s, torch.Tensor) for s in state):
        fail(f"{name}.{what} returned {shape_of(state)}; expected a tuple of tensors")
    for j, s in enumerate(state):
        if s.ndim == 0 or s.shape[0] != B:
            fail(f"{name}.{what}: recurrent state {j} has shape {tuple(s.shape)}, not {B} rows")


def _check_steps(
    model: Controller, name: str, system: System, x: torch.Tensor, params: torch.Tensor
) -> None:
    """``initial_state`` then two ``step`` calls: shapes, finite controls in the bounds."""
    B = len(x)
    with torch.no_grad():
        state = call(f"{name}.initial_state", model.initial_state, x, params)
        _check_state(name, "initial_state", state, B)
        for _ in range(2):
            out = call(f"{name}.step", model.step, x, params, state)
            if not (isinstance(out, tuple) and len(out) == 2):
                fail(f"{name}.step returned {shape_of(out)}; expected (controls, state)")
            u, state = out
            if not isinstance(u, torch.Tensor) or tuple(u.shape) != (B, system.n_u):
                fail(f"{name}.step gave controls {shape_of(u)}; expected ({B}, {system.n_u})")
            _check_state(name, "step", state, B)
            _check_bounds(name, system, x, u)


def _check_bounds(name: str, system: System, x: torch.Tensor, u: torch.Tensor) -> None:
    lo, hi = (b.to(torch.float64) for b in system.u_bounds(u))
    got = u.to(torch.float64)
    slack = 1e-5 * (hi - lo)
    outside = ~((got >= lo - slack) & (got <= hi + slack))
    if outside.any():
        b, i = worst(outside.numpy())
        fail(
            f"{name}.step gave control component {i} = {got[b, i]:.6g}, outside "
            f"[{lo[i]:.6g}, {hi[i]:.6g}], at state x={show(x[b])}"
        )


def _check_architecture(model: Controller, name: str) -> dict:
    arch = call(f"{name}.architecture", model.architecture)
    if not isinstance(arch, dict) or arch.get("kind") != model.kind:
        fail(f"{name}.architecture() must be a dict with 'kind': {model.kind!r}, got {arch!r}")
    try:
        json.dumps(arch, allow_nan=False)
    except (TypeError, ValueError) as exc:
        fail(f"{name}.architecture() is not JSON-serialisable: {exc}")
    return arch


def _check_roundtrip(
    model: Controller, name: str, system: System, x0: torch.Tensor, params: torch.Tensor, T: int
) -> None:
    """Saved and loaded, the controller gives the same closed-loop controls, bit for bit."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "controller.safetensors"
        call(f"save_module of a {name}", save_module, path, model, {"check": True})
        loaded, _, _ = call(f"load_module of a {name}", load_module, path, Controller)
    if type(loaded) is not type(model):
        fail(f"load_module of a {name} gave a {type(loaded).__name__}")
    loaded.eval()
    with torch.no_grad(), calling(f"rollout of a {name}"):
        _, ours = rollout(model, system, x0, params, T)
        _, theirs = rollout(loaded, system, x0, params, T)
    if not torch.equal(ours, theirs):
        diff = (ours - theirs).abs()
        b, k, i = worst(diff.double().numpy())
        fail(
            f"{name} saved and loaded gives other controls: control component {i} at step "
            f"{k} differs by {diff[b, k, i]:.3g} (architecture() or the state_dict misses "
            "something)"
        )


def _check_gradients(
    model: Controller, name: str, system: System, x0: torch.Tensor, params: torch.Tensor, T: int
) -> int:
    """Every trainable parameter gets a finite gradient through ``rollout``; their count."""
    model.train()
    model.zero_grad()
    with calling(f"backpropagation through a rollout of a {name}"):
        X, U = rollout(model, system, x0, params, T)
        (X.square().mean() + U.square().mean()).backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not trainable:
        fail(f"{name} has no trainable parameters")
    for pname, p in trainable:
        if p.grad is None:
            fail(f"{name}: no gradient reaches parameter {pname!r} through rollout")
        if not torch.isfinite(p.grad).all():
            fail(f"{name}: the gradient of parameter {pname!r} is not finite")
    if all(not p.grad.any() for _, p in trainable):
        fail(f"{name}: every gradient through rollout is zero")
    model.zero_grad()
    model.eval()
    return len(trainable)
