""":func:`check_system`: the :class:`~stlsynth.systems.System` contract."""

from __future__ import annotations

import math

import casadi
import numpy as np
import torch

from stlsynth.checks._common import call, calling, differs, fail, named, shape_of, show, worst
from stlsynth.systems import System

__all__ = ["check_system"]


def check_system(
    system: System, *, samples: int = 16, seed: int = 0, rtol: float = 1e-9
) -> list[str]:
    """Check that ``system`` keeps the :class:`~stlsynth.systems.System` contract.

    Parameters
    ----------
    system
        The system (an instance).
    samples
        How many random states and controls to try (states standard normal, scaled by 3;
        controls uniform within the bounds).
    seed
        Seeds the random states and controls.
    rtol
        How far the CasADi step may lie from the torch step, relative to ``1 + |x+|``
        (both are float64; rounding alone differs by about 1e-15).

    Returns
    -------
    list of str
        What was checked, one line each.

    Raises
    ------
    CheckError
        One line naming the system, the method and the part that fails: the sizes or
        bounds, a shape or dtype of :meth:`~stlsynth.systems.System.step`, a non-finite
        or non-differentiable step, :meth:`~stlsynth.systems.System.clip` leaving the
        bounds, or the state component in which ``step_casadi`` disagrees with ``step``.
    """
    name = named(system, System, samples)
    n_x, n_u, lo, hi = _sizes(system, name)
    rng = np.random.default_rng(seed)
    x = 3.0 * rng.standard_normal((samples, n_x))
    u = rng.uniform(lo, hi, (samples, n_u))
    nxt = _check_step(system, name, x, u)
    _check_casadi(system, name, x, u, nxt, rtol)
    _check_clip(system, name, lo, hi, rng)
    return [
        f"{name}: n_x = {n_x}, n_u = {n_u}, bounds {show(lo)} .. {show(hi)}",
        f"{name}.step: shapes, float32 and float64 kept, finite, differentiable "
        f"({samples} random states)",
        f"{name}.step_casadi agrees with step within {rtol:g}; clip keeps the bounds",
    ]


def component(system: System, index: int) -> str:
    """``"state component 2 (theta)"``, or without a name where the system has none."""
    names = tuple(getattr(system, "state_names", ()) or ())
    label = f" ({names[index]})" if index < len(names) else ""
    return f"state component {index}{label}"


def _sizes(system: System, name: str) -> tuple[int, int, np.ndarray, np.ndarray]:
    """``n_x``, ``n_u`` and the bounds, checked."""
    n_x, n_u = getattr(system, "n_x", None), getattr(system, "n_u", None)
    for attr, value in (("n_x", n_x), ("n_u", n_u)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            fail(f"{name}.{attr} must be an integer >= 1, got {value!r}")
    bounds = []
    for attr in ("u_min", "u_max"):
        value = getattr(system, attr, None)
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            array = np.array(math.nan)
        if array.shape != (n_u,) or not np.all(np.isfinite(array)):
            fail(f"{name}.{attr} must be {n_u} finite numbers (n_u), got {value!r}")
        bounds.append(array)
    lo, hi = bounds
    if not np.all(lo < hi):
        i = int(np.argmax(~(lo < hi)))
        fail(f"{name}: u_min < u_max fails in control component {i} ({lo[i]} >= {hi[i]})")
    names = tuple(getattr(system, "state_names", ()) or ())
    if names and len(names) != n_x:
        fail(f"{name}.state_names has {len(names)} names for n_x = {n_x} components")
    return n_x, n_u, lo, hi


def _check_step(system: System, name: str, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``step`` on a batch in float64 and float32: shapes, dtypes, finite, gradients."""
    B, n_x = x.shape
    for dtype in (torch.float64, torch.float32):
        xt = torch.tensor(x, dtype=dtype, requires_grad=dtype == torch.float64)
        ut = torch.tensor(u, dtype=dtype, requires_grad=dtype == torch.float64)
        out = call(f"{name}.step", system.step, xt, ut)
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != (B, n_x):
            fail(
                f"{name}.step returned {shape_of(out)} from states {(B, n_x)} and controls "
                f"{tuple(ut.shape)}; expected a tensor of shape {(B, n_x)}"
            )
        if out.dtype != dtype:
            fail(f"{name}.step returned {out.dtype} from {dtype} states and controls")
        if not torch.isfinite(out).all():
            b, i = worst(~torch.isfinite(out).detach().numpy())
            fail(f"{name}.step is not finite in {component(system, i)} at x={show(x[b])}")
        if dtype == torch.float64:
            result = out.detach().numpy()
            if not out.requires_grad:
                fail(f"{name}.step is not differentiable: its result has no gradient")
            with calling(f"backpropagation through {name}.step"):
                gx, gu = torch.autograd.grad(out.sum(), (xt, ut), allow_unused=True)
            for what, g in (("states", gx), ("controls", gu)):
                if g is not None and not torch.isfinite(g).all():
                    fail(f"{name}.step has a non-finite gradient in its {what}")
    return result


def _check_casadi(
    system: System, name: str, x: np.ndarray, u: np.ndarray, nxt: np.ndarray, rtol: float
) -> None:
    """``step_casadi`` on symbols, evaluated at each sample, against ``step``."""
    n_x, n_u = x.shape[1], u.shape[1]
    xs, us = casadi.SX.sym("x", n_x), casadi.SX.sym("u", n_u)
    expr = call(f"{name}.step_casadi", system.step_casadi, xs, us)
    if not isinstance(expr, (casadi.SX, casadi.MX, casadi.DM)) or expr.shape != (n_x, 1):
        fail(
            f"{name}.step_casadi returned {shape_of(expr)} from columns ({n_x}, 1) and "
            f"({n_u}, 1); expected a CasADi column ({n_x}, 1)"
        )
    with calling(f"{name}.step_casadi (as a casadi.Function)"):
        f = casadi.Function("step", [xs, us], [casadi.SX(expr)])
        theirs = np.array(f.map(len(x))(x.T, u.T)).T
    at = differs(nxt, theirs, rtol)
    if at is not None:
        b, i = at
        by = abs(nxt[b, i] - theirs[b, i])
        fail(
            f"{name}.step_casadi disagrees with step in {component(system, i)} by {by:.3g} "
            f"(step_casadi {theirs[b, i]:.6g}, step {nxt[b, i]:.6g}) at x={show(x[b])}, "
            f"u={show(u[b])}"
        )


def _check_clip(
    system: System, name: str, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator
) -> None:
    """``clip`` projects far-away controls onto the bounds and keeps those inside."""
    span = hi - lo
    wild = (lo + hi) / 2 + span * 10 * rng.standard_normal((8, len(lo)))
    inside = rng.uniform(lo, hi, (8, len(lo)))
    for dtype in (torch.float64, torch.float32):
        for u in (wild, inside):
            ut = torch.tensor(u, dtype=dtype)
            out = call(f"{name}.clip", system.clip, ut)
            if not isinstance(out, torch.Tensor) or out.shape != ut.shape or out.dtype != dtype:
                fail(f"{name}.clip returned {shape_of(out)} from {dtype} controls {u.shape}")
            got = out.double().numpy()
            low = torch.tensor(lo, dtype=dtype).double().numpy()
            high = torch.tensor(hi, dtype=dtype).double().numpy()
            outside = (got < low) | (got > high) | ~np.isfinite(got)
            if outside.any():
                b, i = worst(outside)
                fail(f"{name}.clip leaves the bounds in control component {i}: {got[b, i]:.6g}")
            if u is inside and not np.allclose(got, u, rtol=1e-6, atol=1e-6 * span.max()):
                fail(f"{name}.clip changes controls that are inside the bounds")
