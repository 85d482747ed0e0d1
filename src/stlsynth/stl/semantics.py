"""Robustness semantics as typed option objects.

``Exact()`` is the robustness of the paper (section II): min and max. ``Smooth(temperature=k)``
replaces them by log-sum-exp, ``max(v) ~ (1/k) log sum exp(k v)`` and ``min(v) = -max(-v)``,
which is differentiable everywhere and tends to ``Exact`` as ``k`` grows: for ``n`` values
``max(v) <= smooth_max(v) <= max(v) + log(n) / k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from stlsynth.errors import ConfigError, SpecError
from stlsynth.stl.formula import Formula

__all__ = ["Exact", "Semantics", "Smooth", "check_evaluation"]


@dataclass(frozen=True)
class Exact:
    """The exact (min/max) robustness of STL."""


@dataclass(frozen=True)
class Smooth:
    """Log-sum-exp smoothed robustness.

    Parameters
    ----------
    temperature
        ``k > 0``; larger is closer to :class:`Exact` (error at most ``log(n)/k`` per min/max
        over ``n`` values) but less smooth.
    """

    temperature: float = 10.0

    def __post_init__(self) -> None:
        k = self.temperature
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k) or k <= 0:
            raise ConfigError(f"Smooth.temperature must be a finite number > 0, got {k!r}")
        object.__setattr__(self, "temperature", float(k))


Semantics = Exact | Smooth


def check_evaluation(formula: Any, semantics: Any) -> None:
    """Refuse (:class:`~stlsynth.errors.SpecError`) a ``formula`` that is not a
    :class:`~stlsynth.stl.formula.Formula`, or ``semantics`` that are neither
    :class:`Exact` nor :class:`Smooth`."""
    if not isinstance(formula, Formula):
        raise SpecError(f"formula must be an STL Formula, got {type(formula).__name__}")
    if not isinstance(semantics, (Exact, Smooth)):
        raise SpecError(
            f"semantics must be Exact() or Smooth(temperature), got {type(semantics).__name__}"
        )
