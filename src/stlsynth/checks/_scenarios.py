""":func:`check_scenario`: the :class:`~stlsynth.scenarios.Scenario` contract."""

from __future__ import annotations

import math
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.checks._common import call, calling, differs, fail, named, shape_of, show, worst
from stlsynth.checks._systems import check_system
from stlsynth.data import Instances
from stlsynth.environment import Environment
from stlsynth.scenarios import Scenario
from stlsynth.stl import (
    Exact,
    Formula,
    Predicate,
    Smooth,
    robustness,
    robustness_trace,
    to_casadi,
    to_casadi_trace,
)
from stlsynth.systems import trajectory

__all__ = ["check_scenario"]

_STAGE = "check"


def check_scenario(
    scenario: Scenario,
    *,
    samples: int = 4,
    seed: int = 0,
    temperature: float = 10.0,
    rtol: float = 1e-7,
) -> list[str]:
    """Check that ``scenario`` keeps the :class:`~stlsynth.scenarios.Scenario` contract.

    Its system first (:func:`check_system`); what else, see :mod:`stlsynth.checks`.

    Parameters
    ----------
    scenario
        The scenario (an instance).
    samples, seed
        ``instances(seed, "check", range(samples))`` (the seed of the controls too).
    temperature
        The temperature of the :class:`~stlsynth.stl.Smooth` semantics compared besides
        :class:`~stlsynth.stl.Exact`.
    rtol
        How far CasADi's robustness and control cost may lie from torch's, relative to
        ``1 + |value|`` (both float64).

    Returns
    -------
    list of str
        What was checked, one line each.

    Raises
    ------
    CheckError
        One line naming the scenario, the method and the part that fails: the sampler's
        shapes or reproducibility, the environment, a specification that does not build or
        whose CasADi robustness differs (naming the first predicate that differs), the
        control cost, or an initial guess.
    """
    name = named(scenario, Scenario, samples)
    lines = check_system(scenario.system, seed=seed)
    _check_constants(scenario, name)
    inst = _check_sampler(scenario, name, samples, seed)
    _check_environment(scenario, name, inst.params.shape[1:])
    U, X = _signals(scenario, name, inst.x0, seed)
    _check_spec(scenario, name, inst.params, X, (Exact(), Smooth(temperature)), rtol)
    _check_cost(scenario, name, U, rtol)
    n_guesses = _check_guesses(scenario, name, inst)
    n_rows, width = inst.params.shape[1:]
    return [
        *lines,
        f"{name}: {samples} instances of x0 ({scenario.system.n_x},) and params "
        f"({n_rows}, {width}), reproducible; the environment describes them",
        f"{name}.spec: builds in torch, numpy and CasADi; to_casadi agrees with robustness "
        f"(exact, smooth k={temperature:g}) within {rtol:g} on random-control trajectories",
        f"{name}: control_cost_casadi agrees with control_cost; {n_guesses} initial "
        "guess(es) of the right shape",
    ]


def _check_constants(scenario: Scenario, name: str) -> None:
    """``horizon`` an integer >= 1, ``gamma`` a finite number >= 0."""
    horizon, gamma = getattr(scenario, "horizon", None), getattr(scenario, "gamma", None)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        fail(f"{name}.horizon must be an integer >= 1, got {horizon!r}")
    if not isinstance(gamma, (int, float)) or not math.isfinite(gamma) or gamma < 0:
        fail(f"{name}.gamma must be a finite number >= 0, got {gamma!r}")


def _signals(
    scenario: Scenario, name: str, x0: np.ndarray, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Random controls within the bounds (B, T, n_u) and the trajectories they drive the
    system through from ``x0`` (B, T+1, n_x), float64."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scenario.system.u_min), np.asarray(scenario.system.u_max)
    U = rng.uniform(lo, hi, (len(x0), scenario.horizon, len(lo)))
    X = call(f"{name}.system.step", trajectory, scenario.system, torch.tensor(x0), U)
    return U, X.detach().numpy()


def _check_sampler(scenario: Scenario, name: str, n: int, seed: int) -> Instances:
    """Instances of the right shapes, finite, the same for the same seed."""
    what = f"{name}.instances({seed}, {_STAGE!r}, range({n}))"
    inst = call(what, scenario.instances, seed, _STAGE, range(n))
    again = call(what, scenario.instances, seed, _STAGE, range(n))
    n_x = scenario.system.n_x
    x0, params = np.asarray(inst.x0), np.asarray(inst.params)
    if x0.shape != (n, n_x):
        fail(f"{what} gave x0 of shape {x0.shape}; expected ({n}, {n_x}) (n, n_x)")
    expected = call(f"{name}.params_shape", scenario.params_shape)
    if params.ndim != 3 or params.shape != (n, *tuple(expected)):
        fail(
            f"{what} gave params of shape {params.shape}; expected ({n}, "
            f"{', '.join(map(str, expected))}) (n, N_rows, width) as params_shape() says"
        )
    for label, value in (("x0", x0), ("params", params)):
        if not np.all(np.isfinite(value)):
            fail(f"{what} gave non-finite {label}: {show(value[worst(~np.isfinite(value))[0]])}")
    same = np.array_equal(x0, again.x0) and np.array_equal(params, again.params)
    if not same:
        fail(f"{name}.sample is not reproducible: {what} twice gave different instances")
    return Instances(x0.astype(float), params.astype(float), np.arange(n, dtype=np.int64))


def _check_environment(scenario: Scenario, name: str, shape: tuple[int, ...]) -> None:
    """``environment()`` describes parameters of ``shape`` (N_rows, width)."""
    env = call(f"{name}.environment", scenario.environment)
    if not isinstance(env, Environment):
        fail(f"{name}.environment() returned {shape_of(env)}; expected an Environment")
    n_rows, width = shape
    lone = len(env.sets) == 1 and env.sets[0].count == 0  # any number of rows
    if env.width != width or (env.n_rows != n_rows and not lone):
        sets = ", ".join(f"{s.name} ({s.count} {s.kind})" for s in env.sets) or "no sets"
        fail(
            f"{name}.environment() describes {env.n_rows} rows of width {env.width} "
            f"[{sets}]; the sampler gives {n_rows} rows of width {width}"
        )


def _check_spec(
    scenario: Scenario,
    name: str,
    params: np.ndarray,
    X: np.ndarray,
    semantics: tuple[Any, ...],
    rtol: float,
) -> None:
    """The batched, single and CasADi specifications agree on the trajectories ``X``."""
    batched = _formula(name, scenario.spec, torch.tensor(params), "batched params (B, N, w)")
    one = [_formula(name, scenario.spec, p, "one instance's params (N, w)") for p in params]
    Xt = torch.tensor(X)
    for sem in semantics:
        where = f"robustness ({_label(sem)})"
        ours = call(f"{name}.spec {where}", robustness, batched, Xt, sem).detach().numpy()
        singles = [
            float(call(f"{name}.spec {where}", robustness, phi, Xt[i : i + 1], sem))
            for i, phi in enumerate(one)
        ]
        at = differs(ours, singles, rtol)
        if at is not None:
            i = at[0]
            fail(
                f"{name}.spec of one instance's params and of a batch differ in {where} "
                f"on instance {i}: one {singles[i]:.6g}, batch {ours[i]:.6g}"
            )
        _compare_casadi(scenario, name, params, X, sem, batched, ours, rtol)


def _compare_casadi(
    scenario: Scenario,
    name: str,
    params: np.ndarray,
    X: np.ndarray,
    sem: Any,
    batched: Formula,
    ours: np.ndarray,
    rtol: float,
) -> None:
    """``to_casadi`` of the spec of symbolic params, evaluated, against torch's ``ours``."""
    n_rows, width = params.shape[1:]
    Xs = casadi.SX.sym("X", *X.shape[1:])
    P = casadi.SX.sym("P", max(n_rows, 1), width)
    phi = _formula(name, scenario.spec, P[:n_rows, :], "CasADi params (N, w)")
    with calling(f"to_casadi({name}.spec, {_label(sem)})"):
        f = casadi.Function("rho", [Xs, P], [to_casadi(phi, Xs, sem)])
        theirs = np.array([float(f(X[i], _padded(params[i]))) for i in range(len(X))])
    at = differs(ours, theirs, rtol)
    if at is not None:
        i = at[0]
        culprit = _culprit(batched, phi, (Xs, P), X, params, i, sem, rtol)
        fail(
            f"{name}.spec: to_casadi disagrees with robustness ({_label(sem)}) by "
            f"{abs(theirs[i] - ours[i]):.3g} on instance {i} (CasADi {theirs[i]:.6g}, torch "
            f"{ours[i]:.6g}){culprit}"
        )


def _culprit(
    batched: Formula,
    phi: Formula,
    symbols: tuple[Any, Any],
    X: np.ndarray,
    params: np.ndarray,
    i: int,
    sem: Any,
    rtol: float,
) -> str:
    """``"; first in predicate 'goal' ..."``: the first predicate (in the formula's order)
    whose values differ between torch and CasADi on instance ``i``, or ``""``."""
    ours = [n for n in batched.walk() if isinstance(n, Predicate)]
    theirs = [n for n in phi.walk() if isinstance(n, Predicate)]
    if len(ours) != len(theirs):
        return f"; the CasADi formula has {len(theirs)} predicates, the torch one {len(ours)}"
    for p, q in zip(ours, theirs):
        try:
            a = robustness_trace(p, torch.tensor(X), sem)[i].detach().numpy()
            Xs, P = symbols
            f = casadi.Function("h", [Xs, P], [to_casadi_trace(q, Xs, sem)])
            b = np.array(f(X[i], _padded(params[i]))).ravel()
        except Exception:  # a predicate that cannot stand alone: try the next one
            continue
        at = differs(a, b, rtol)
        if at is not None:
            t = at[0]
            return (
                f"; first in predicate {str(p)!r} at step {t} (CasADi {b[t]:.6g}, torch {a[t]:.6g})"
            )
    return ""


def _formula(name: str, spec: Any, params: Any, what: str) -> Formula:
    """``spec(params)``, a :class:`~stlsynth.stl.Formula`."""
    phi = call(f"{name}.spec over {what}", spec, params)
    if not isinstance(phi, Formula):
        fail(f"{name}.spec over {what} returned {shape_of(phi)}; expected a stlsynth Formula")
    return phi


def _padded(params: np.ndarray) -> np.ndarray:
    """One instance's parameters as the symbol ``P`` takes them (one row at least)."""
    return params if len(params) else np.zeros((1, params.shape[1]))


def _label(sem: Any) -> str:
    return "exact" if isinstance(sem, Exact) else f"Smooth(temperature={sem.temperature:g})"


def _check_cost(scenario: Scenario, name: str, U: np.ndarray, rtol: float) -> None:
    """``control_cost`` (torch, batched) and ``control_cost_casadi`` agree on ``U``."""
    B, T, n_u = U.shape
    Us = casadi.SX.sym("U", T, n_u)
    for eps in (0.0, 1e-4):
        ours = call(f"{name}.control_cost", scenario.control_cost, torch.tensor(U), eps)
        if not isinstance(ours, torch.Tensor) or tuple(ours.shape) != (B,):
            fail(
                f"{name}.control_cost returned {shape_of(ours)} from controls {U.shape}; "
                f"expected a tensor of shape ({B},)"
            )
        ours = ours.detach().numpy()
        with calling(f"{name}.control_cost_casadi"):
            f = casadi.Function("cost", [Us], [scenario.control_cost_casadi(Us, eps)])
            theirs = np.array([float(f(U[b])) for b in range(B)])
        at = differs(ours, theirs, rtol)
        if at is not None:
            b = at[0]
            fail(
                f"{name}.control_cost_casadi disagrees with control_cost (eps={eps:g}) by "
                f"{abs(theirs[b] - ours[b]):.3g} (CasADi {theirs[b]:.6g}, torch {ours[b]:.6g}) at "
                f"controls u_0={show(U[b, 0])}, ..."
            )


def _check_guesses(scenario: Scenario, name: str, inst: Instances) -> int:
    """``initial_guesses`` and ``batch_guesses`` give controls (T, n_u); their count."""
    T, n_u, B = scenario.horizon, scenario.system.n_u, len(inst.x0)
    guesses = call(f"{name}.initial_guesses", scenario.initial_guesses, inst.x0[0], inst.params[0])
    if not isinstance(guesses, dict):
        fail(f"{name}.initial_guesses returned {shape_of(guesses)}; expected a dict")
    for key, value in guesses.items():
        value = np.asarray(value, dtype=float)
        if not isinstance(key, str) or value.shape != (T, n_u) or not np.isfinite(value).all():
            fail(
                f"{name}.initial_guesses gave {key!r} of shape {value.shape}; expected finite "
                f"controls ({T}, {n_u}) (T, n_u) named by a string"
            )
    names, controls, keep = call(
        f"{name}.batch_guesses", scenario.batch_guesses, inst.x0, inst.params
    )
    G = len(names)
    if np.shape(controls) != (B, G, T, n_u) or np.shape(keep) != (B, G):
        fail(
            f"{name}.batch_guesses gave {G} names, controls {np.shape(controls)} and keep "
            f"{np.shape(keep)}; expected ({B}, {G}, {T}, {n_u}) and ({B}, {G})"
        )
    return len(guesses) + G
