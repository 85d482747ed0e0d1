"""Batched, vectorised, differentiable STL robustness in PyTorch.

Signals have shape ``(B, T+1, n)``: ``B`` trajectories of ``T+1`` steps with ``n`` components.
Every node of a formula is evaluated on only the range of steps its parents need, with window
operators built from ``unfold`` (no Python loop over time for F and G); Until costs
``O(T x window)`` tensor work.

What is refused, with :class:`~stlsynth.errors.SignalError`, rather than given a number:

* a signal with a NaN or infinite entry;
* a signal too short for the formula, on which some operator's window at the first step it is
  evaluated (for the formula's root, step 0) would hold no step of the signal
  (:func:`~stlsynth.stl.formula.check_length`; ``T`` must be at least
  :attr:`Formula.min_horizon <stlsynth.stl.Formula.min_horizon>`);
* a predicate value that is NaN or infinite (a :class:`FunctionPredicate` that returns NaN, or
  a value that overflows), in both semantics, naming the predicate, signal and step;
* a predicate parameter (tensor or array) with a NaN or infinite entry, a negative radius, or
  a box lower corner above its upper corner.

Otherwise windows are cut at the last step ``T`` (no padding): a window that reaches past the
end holds the steps up to ``T``, and one that lies wholly past it, which happens only at later
steps (in :func:`robustness_trace`, or under an outer operator), gives ``-inf`` for F (nothing
can happen) and ``+inf`` for G, as in RTAMT. These are the only source of infinite values:
``F[0,3] G[2,2] p`` on ``T = 3`` is ``+inf`` because ``G[2,2] p`` at steps 2 and 3 looks past
the end. Signals in float16 or bfloat16 are evaluated in float32, so the result is float32: in
half precision a threshold of 999.9 would round to 1000, and 70000 would overflow to ``inf``.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import Formula, Predicate, check_length, check_width, real_float64
from stlsynth.stl.semantics import Exact, Semantics, Smooth, check_evaluation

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
        The signal, shape (B, T+1, n): the same tensor when it already was a float32 or
        float64 one, a float32 copy of a float16 or bfloat16 one, a float64 tensor of an array.

    Raises
    ------
    SignalError
        Wrong rank, empty axes, a non-float dtype (complex included), NaN or infinite entries,
        or too few components.
    """
    if not isinstance(signal, torch.Tensor):
        signal = torch.as_tensor(real_float64(signal, "signal", SignalError))
    if not torch.is_floating_point(signal):
        raise SignalError(f"signal must have a floating-point dtype, got {signal.dtype}")
    if signal.dtype in (torch.float16, torch.bfloat16):
        signal = signal.float()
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
        check_width(formula, signal.shape[2], "signal")
    return signal


def robustness(formula: Formula, signal: Any, semantics: Semantics = Exact()) -> torch.Tensor:
    """Robustness of ``formula`` at step 0 of each signal.

    Parameters
    ----------
    formula
        The STL formula.
    signal
        Shape (B, T+1, n), any floating dtype (float16 and bfloat16 are evaluated in float32),
        any device, finite, with ``T >= formula.min_horizon``.
    semantics
        :class:`Exact` (default) or :class:`Smooth`.

    Returns
    -------
    torch.Tensor
        Shape (B,), differentiable with respect to the signal and any tensor parameters.
        Infinite only where a window at a later step lies past the end of the signal (see the
        module notes).

    Raises
    ------
    SignalError
        A bad or too short signal, a non-finite predicate value or a bad predicate parameter
        (see the module notes).
    SpecError
        ``formula`` or ``semantics`` of the wrong type.
    """
    check_evaluation(formula, semantics)
    signal = check_signal(signal, formula)
    check_length(formula, signal.shape[1])
    return _Evaluator(signal, semantics).run(formula, 0, 0)[:, 0]


def robustness_trace(formula: Formula, signal: Any, semantics: Semantics = Exact()) -> torch.Tensor:
    """Robustness of ``formula`` at every step ``t = 0..T`` (on the suffix ``x_{t:T}``).

    Parameters
    ----------
    formula, signal, semantics
        As in :func:`robustness`; ``signal`` has shape (B, T+1, n).

    Returns
    -------
    torch.Tensor
        Shape (B, T+1). At later steps windows may lie wholly past the end of the signal,
        giving ``-inf`` for F and ``+inf`` for G.

    Raises
    ------
    SignalError, SpecError
        As :func:`robustness`.
    """
    check_evaluation(formula, semantics)
    signal = check_signal(signal, formula)
    check_length(formula, signal.shape[1])
    return _Evaluator(signal, semantics).run(formula, 0, signal.shape[1] - 1)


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


class _Evaluator:
    """Evaluates a formula on one signal, recording every predicate value so that all of them
    are checked for NaN and infinity at the end, with a single device synchronisation."""

    def __init__(self, signal: torch.Tensor, sem: Semantics):
        self.signal = signal
        self.sem = sem
        self.last = signal.shape[1] - 1
        self.leaves: list[tuple[Predicate, int, torch.Tensor]] = []

    def run(self, phi: Formula, lo: int, hi: int) -> torch.Tensor:
        """Robustness of ``phi`` at steps ``lo..hi``: returns (B, hi - lo + 1)."""
        values = self.eval(phi, lo, hi)[0]
        self.check_leaves()
        return values

    def check_leaves(self) -> None:
        """Refuse a NaN or infinite predicate value, naming the predicate, signal and step."""
        if not self.leaves:
            return
        # One synchronisation: a NaN or infinite entry makes the total non-finite (a total that
        # overflows only sends the check down the slow path below, which finds nothing).
        total = torch.stack([v.detach().sum() for _, _, v in self.leaves]).sum()
        if math.isfinite(float(total)):
            return
        for pred, lo, values in self.leaves:
            bad = ~torch.isfinite(values.detach())
            if bool(bad.any()):
                b, t = (int(i) for i in torch.nonzero(bad)[0])
                raise SignalError(
                    f"predicate {pred} has the non-finite value {values[b, t].item()} at "
                    f"signal {b}, step {lo + t}; predicate values must be finite"
                )

    def eval(self, phi: Formula, lo: int, hi: int) -> tuple[torch.Tensor, bool]:
        """``(values (B, hi - lo + 1), finite)``: ``finite`` is True when every value is
        known to be finite (no window reached past the end of the signal), which lets the
        smooth reductions skip their infinity handling."""
        sem = self.sem
        if isinstance(phi, Predicate):
            values = phi.evaluate(self.signal[:, lo : hi + 1], lambda v, d: _min(v, d, sem, True))
            self.leaves.append((phi, lo, values))
            return values, True  # non-finite values are refused by check_leaves
        if isinstance(phi, nodes.Not):
            values, finite = self.eval(phi.arg, lo, hi)
            return -values, finite
        if isinstance(phi, (nodes.And, nodes.Or)):
            parts = [self.eval(a, lo, hi) for a in phi.args]
            vals = torch.stack([p[0] for p in parts], dim=-1)
            finite = all(p[1] for p in parts)
            op = _min if isinstance(phi, nodes.And) else _max
            return op(vals, -1, sem, finite), finite
        if isinstance(phi, nodes.Implies):
            left, f1 = self.eval(phi.left, lo, hi)
            right, f2 = self.eval(phi.right, lo, hi)
            return _max(torch.stack([-left, right], dim=-1), -1, sem, f1 and f2), f1 and f2
        if isinstance(phi, (nodes.Eventually, nodes.Always)):
            return self.temporal(phi, lo, hi)
        if isinstance(phi, nodes.Until):
            return self.until(phi, lo, hi)
        raise SpecError(f"unknown formula node {type(phi).__name__}")

    def empty(self, length: int, fill: float) -> tuple[torch.Tensor, bool]:
        """Values of an operator whose every window lies past the end of the signal."""
        s = self.signal
        return torch.full((s.shape[0], length), fill, dtype=s.dtype, device=s.device), False

    def temporal(
        self, phi: nodes.Eventually | nodes.Always, lo: int, hi: int
    ) -> tuple[torch.Tensor, bool]:
        """F and G over sliding windows of the operand."""
        is_f = isinstance(phi, nodes.Eventually)
        fill = -torch.inf if is_f else torch.inf
        a, b = phi.interval.window(self.last - lo)
        length = hi - lo + 1
        if a > b:  # every window lies past the end of the signal
            return self.empty(length, fill)
        child, finite = self.eval(phi.arg, lo + a, min(hi + b, self.last))
        finite = finite and hi + b <= self.last  # otherwise some windows are padded with +-inf
        win = _windows(child, length, b - a + 1, fill)  # (B, length, width)
        op = _max if is_f else _min
        return op(win, -1, self.sem, finite), finite

    def until(self, phi: nodes.Until, lo: int, hi: int) -> tuple[torch.Tensor, bool]:
        """``left U[a,b] right`` with a running minimum of the left operand."""
        sem = self.sem
        a, b = phi.interval.window(self.last - lo)
        length = hi - lo + 1
        if a > b:
            return self.empty(length, -torch.inf)
        chi = min(hi + b, self.last)
        left, f1 = self.eval(phi.left, lo, chi)
        right, f2 = self.eval(phi.right, lo, chi)
        finite = f1 and f2 and hi + b <= self.last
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
