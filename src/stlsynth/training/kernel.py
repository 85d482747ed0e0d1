"""The closed-loop rollout a controller trains through: eager, or one ``torch.compile``
kernel (controller and system over the horizon, forward and backward).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from stlsynth.models import Controller, rollout
from stlsynth.options import ControllerOptions
from stlsynth.training.device import compiles_rollout

__all__ = [
    "rollout_kernel",
]


def training_kernel(model: Controller, scenario: Any, options: ControllerOptions) -> Callable:
    """:func:`rollout_kernel` as ``options`` ask for it on this machine."""
    compiled, auto = compiles_rollout(options), options.compile == "auto"
    return rollout_kernel(model, scenario, compiled, batch_size=options.batch_size, fallback=auto)


def rollout_kernel(
    model: Controller,
    scenario: Any,
    compiled: bool,
    *,
    batch_size: int | None = None,
    fallback: bool = False,
) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``(x0, params) -> (X, U)``: ``model``'s closed-loop rollout over the scenario's
    horizon (:func:`~stlsynth.models.rollout`), as a ``torch.compile`` kernel if
    ``compiled``: compiled for batches of ``batch_size`` instances (None: the first batch's
    size), while batches of another size (an epoch's last, smaller one) run eagerly rather
    than compile a kernel each. With ``fallback``, a kernel that fails (a compiler that
    cannot build it) leaves this and every later batch to run eagerly instead of raising."""

    def closed_loop(x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return rollout(model, scenario.system, x0, params, scenario.horizon)

    if not compiled:
        return closed_loop
    kernel = torch.compile(closed_loop, dynamic=False)
    state: dict[str, Any] = {"size": batch_size, "kernel": kernel}

    def dispatch(x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        state["size"] = state["size"] or len(x0)
        if state["kernel"] is None or len(x0) != state["size"]:
            return closed_loop(x0, params)
        try:
            return state["kernel"](x0, params)
        except Exception:
            if not fallback:
                raise
            state["kernel"] = None  # eager from here on: a real error raises there too
            return closed_loop(x0, params)

    return dispatch
