"""Batched, vectorised, differentiable STL robustness in PyTorch.

Signals have shape ``(B, T+1, n)``: ``B`` trajectories of ``T+1`` steps with ``n`` components.
Every node of a formula is evaluated on only the range of steps its parents need, with window
operators built from ``unfold`` (no Python loop over time for F and G); Until costs
``O(T x window)`` tensor work. Windows are cut at the last step ``T`` (no padding): an empty
window gives ``-inf`` for F (nothing can happen) and ``+inf`` for G, as in RTAMT.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl.formula import (
    Always,
    And,
    Eventually,
    Formula,
    Implies,
    Not,
    Or,
    Predicate,
    Until,
)
from stlsynth.stl.predicates import FunctionPredicate
from stlsynth.stl.semantics import Exact, Semantics, Smooth

__all__ = ["check_signal", "robustness", "robustness_trace", "satisfied"]

# exp() of float32 arguments below about -87 produces denormals, which are 100-200x slower on
# common CPUs; terms that small (e**-60 ~ 1e-26) cannot change a log-sum-exp anyway.
_EXP_FLOOR = -60.0


def check_signal(signal: Any, formula: Formula | None = None) -> torch.Tensor:
    """Validate a signal and return it as a floating-point tensor.

    Parameters
    ----------
    signal
        Tensor or array of shape (B, T+1, n).
    formula
        If given, checks that the signal has every component the formula's predicates read.

    Returns
    -------
    torch.Tensor
        The signal (the same tensor when it already was one), shape (B, T+1, n).

    Raises
    ------
    SignalError
        Wrong rank, empty axes, a non-float dtype, NaN or infinite entries, or too few
        components.
    """
    if not isinstance(signal, torch.Tensor):
        try:
            signal = torch.as_tensor(np.asarray(signal, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise SignalError(
                f"signal must be a numeric array, got {type(signal).__name__}"
            ) from exc
    if not torch.is_floating_point(signal):
        raise SignalError(f"signal must have a floating-point dtype, got {signal.dtype}")
    if signal.ndim != 3:
        raise SignalError(
            f"signal must have shape (B, T+1, n) (batch, steps, components), "
            f"got shape {tuple(signal.shape)}"
        )
    if 0 in signal.shape:
        raise SignalError(f"signal has an empty axis: shape {tuple(signal.shape)}")
    bad = ~torch.isfinite(signal)
    if bool(bad.any()):
        idx = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise SignalError(f"signal has a non-finite value {signal[idx].item()} at index {idx}")
    if formula is not None:
        n = signal.shape[2]
        for node in formula.walk():
            if isinstance(node, Predicate) and node.required_width > n:
                raise SignalError(
                    f"signal has {n} components (last axis) but predicate {node} reads "
                    f"component {node.required_width - 1}"
                )
    return signal


def _check_inputs(formula: Any, semantics: Any) -> None:
    if not isinstance(formula, Formula):
        raise SpecError(f"formula must be an STL Formula, got {type(formula).__name__}")
    if not isinstance(semantics, (Exact, Smooth)):
        raise SpecError(
            f"semantics must be Exact() or Smooth(temperature), got {type(semantics).__name__}"
        )


def robustness(formula: Formula, signal: Any, semantics: Semantics = Exact()) -> torch.Tensor:
    """Robustness of ``formula`` at step 0 of each signal.

    Parameters
    ----------
    formula
        The STL formula.
    signal
        Shape (B, T+1, n), float32 or float64, any device.
    semantics
        :class:`Exact` (default) or :class:`Smooth`.

    Returns
    -------
    torch.Tensor
        Shape (B,), differentiable with respect to the signal and any tensor parameters.
    """
    _check_inputs(formula, semantics)
    signal = check_signal(signal, formula)
    return _evaluate(formula, signal, 0, 0, semantics)[:, 0]


def robustness_trace(formula: Formula, signal: Any, semantics: Semantics = Exact()) -> torch.Tensor:
    """Robustness of ``formula`` at every step ``t = 0..T`` (on the suffix ``x_{t:T}``).

    Parameters
    ----------
    formula, signal, semantics
        As in :func:`robustness`; ``signal`` has shape (B, T+1, n).

    Returns
    -------
    torch.Tensor
        Shape (B, T+1).
    """
    _check_inputs(formula, semantics)
    signal = check_signal(signal, formula)
    return _evaluate(formula, signal, 0, signal.shape[1] - 1, semantics)


def satisfied(formula: Formula, signal: Any) -> torch.Tensor:
    """Whether each signal satisfies ``formula``: exact robustness ``> 0``.

    Returns
    -------
    torch.Tensor
        Boolean, shape (B,).
    """
    with torch.no_grad():
        return robustness(formula, signal, Exact()) > 0


# --------------------------------------------------------------------------- reductions


def _smooth_max(v: torch.Tensor, dim: int, k: float, finite: bool = False) -> torch.Tensor:
    """``(1/k) log sum exp(k v)`` along ``dim``, exact for infinite entries.

    ``-inf`` entries are absent (they contribute ``exp(-inf) = 0``); any ``+inf`` entry makes
    the result ``+inf``. Gradients stay finite: infinite entries get zero gradient. With
    ``finite=True`` (known statically by the caller) the infinity handling is skipped.
    """
    if finite:
        m = v.detach().amax(dim, keepdim=True)
        # z <= 0 with a 0 at the max, so the sum is >= 1 and its log is stable.
        z = ((v - m) * k).clamp(min=_EXP_FLOOR)
        return (m + torch.log(torch.exp(z).sum(dim, keepdim=True)) / k).squeeze(dim)
    is_finite = torch.isfinite(v)
    neg_inf = torch.tensor(-torch.inf, dtype=v.dtype, device=v.device)
    m = torch.where(is_finite, v, neg_inf).detach().amax(dim, keepdim=True)
    shift = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    z = torch.where(is_finite, (v - shift) * k, torch.full_like(v, _EXP_FLOOR))
    lse = torch.logsumexp(z.clamp(min=_EXP_FLOOR), dim=dim, keepdim=True)
    out = shift + lse / k
    # No finite entry: the result is +inf if some entry is +inf, else -inf.
    out = torch.where(torch.isfinite(m), out, v.amax(dim, keepdim=True).detach())
    has_pos_inf = (v == torch.inf).any(dim, keepdim=True)
    out = torch.where(has_pos_inf, torch.full_like(out, torch.inf), out)
    return out.squeeze(dim)


def _max(v: torch.Tensor, dim: int, semantics: Semantics, finite: bool = False) -> torch.Tensor:
    if isinstance(semantics, Smooth):
        return _smooth_max(v, dim, semantics.temperature, finite)
    return v.amax(dim)


def _min(v: torch.Tensor, dim: int, semantics: Semantics, finite: bool = False) -> torch.Tensor:
    if isinstance(semantics, Smooth):
        return -_smooth_max(-v, dim, semantics.temperature, finite)
    return v.amin(dim)


def _windows(values: torch.Tensor, length: int, width: int, fill: float) -> torch.Tensor:
    """Sliding windows ``values[:, i : i + width]`` for ``i < length``, padded with ``fill``.

    ``values`` (B, L') -> (B, length, width), a view of the padded tensor.
    """
    need = length + width - 1
    pad = need - values.shape[1]
    if pad > 0:
        values = torch.nn.functional.pad(values, (0, pad), value=fill)
    elif pad < 0:
        values = values[:, :need]
    return values.unfold(1, width, 1)


def _evaluate(phi: Formula, signal: torch.Tensor, lo: int, hi: int, sem: Semantics) -> torch.Tensor:
    """Robustness of ``phi`` at steps ``lo..hi``: returns (B, hi - lo + 1)."""
    return _eval(phi, signal, lo, hi, sem)[0]


def _eval(
    phi: Formula, signal: torch.Tensor, lo: int, hi: int, sem: Semantics
) -> tuple[torch.Tensor, bool]:
    """``(values (B, hi - lo + 1), finite)``: ``finite`` is True when every value is known
    to be finite (no window reached past the end of the signal), which lets the smooth
    reductions skip their infinity handling."""
    last = signal.shape[1] - 1
    if isinstance(phi, Predicate):
        values = phi.evaluate(signal[:, lo : hi + 1], lambda v, d: _min(v, d, sem, True))
        return values, not isinstance(phi, FunctionPredicate)
    if isinstance(phi, Not):
        values, finite = _eval(phi.arg, signal, lo, hi, sem)
        return -values, finite
    if isinstance(phi, (And, Or)):
        parts = [_eval(a, signal, lo, hi, sem) for a in phi.args]
        vals = torch.stack([p[0] for p in parts], dim=-1)
        finite = all(p[1] for p in parts)
        op = _min if isinstance(phi, And) else _max
        return op(vals, -1, sem, finite), finite
    if isinstance(phi, Implies):
        left, f1 = _eval(phi.left, signal, lo, hi, sem)
        right, f2 = _eval(phi.right, signal, lo, hi, sem)
        return _max(torch.stack([-left, right], dim=-1), -1, sem, f1 and f2), f1 and f2
    if isinstance(phi, (Eventually, Always)):
        return _temporal(phi, signal, lo, hi, sem, last)
    if isinstance(phi, Until):
        return _until(phi, signal, lo, hi, sem, last)
    raise SpecError(f"unknown formula node {type(phi).__name__}")


def _temporal(
    phi: Eventually | Always, signal: torch.Tensor, lo: int, hi: int, sem: Semantics, last: int
) -> tuple[torch.Tensor, bool]:
    is_f = isinstance(phi, Eventually)
    empty = -torch.inf if is_f else torch.inf
    a, b = phi.interval.window(last - lo)
    length = hi - lo + 1
    if a > b:  # every window lies past the end of the signal
        full = torch.full(
            (signal.shape[0], length), empty, dtype=signal.dtype, device=signal.device
        )
        return full, False
    clo, chi = lo + a, min(hi + b, last)
    child, finite = _eval(phi.arg, signal, clo, chi, sem)
    finite = finite and hi + b <= last  # otherwise some windows are padded with +-inf
    win = _windows(child, length, b - a + 1, empty)  # (B, length, width)
    op = _max if is_f else _min
    return op(win, -1, sem, finite), finite


def _until(
    phi: Until, signal: torch.Tensor, lo: int, hi: int, sem: Semantics, last: int
) -> tuple[torch.Tensor, bool]:
    a, b = phi.interval.window(last - lo)
    length = hi - lo + 1
    if a > b:
        full = torch.full(
            (signal.shape[0], length), -torch.inf, dtype=signal.dtype, device=signal.device
        )
        return full, False
    chi = min(hi + b, last)
    left, f1 = _eval(phi.left, signal, lo, chi, sem)
    right, f2 = _eval(phi.right, signal, lo, chi, sem)
    finite = f1 and f2 and hi + b <= last
    width = b + 1  # offsets j = 0..b of t1 = t + j
    lw = _windows(left, length, width, torch.inf)  # (B, length, width)
    rw = _windows(right, length, width, -torch.inf)
    # running[..., j] = min over t2 in [t, t + j] of rho_left(t2)
    if isinstance(sem, Smooth):
        cols = [lw[..., 0]]
        for j in range(1, width):
            cols.append(_min(torch.stack([cols[-1], lw[..., j]], -1), -1, sem, finite))
        running = torch.stack(cols[a:], dim=-1)
    else:
        running = torch.cummin(lw, dim=-1).values[..., a:]
    candidates = _min(torch.stack([rw[..., a:], running], dim=-1), -1, sem, finite)
    return _max(candidates, -1, sem, finite), finite
