"""The contracts of the networks: :class:`Model` and :class:`Controller`.

A :class:`Model` describes itself by its :meth:`~Model.architecture` (JSON-serialisable
constructor arguments and its ``kind``) and is rebuilt from it; every concrete subclass is
registered in :data:`KINDS` by its kind when its class statement runs, so a model file
(:mod:`stlsynth.checkpoints`) can hold any of them. A :class:`Controller` is a model that
closes the loop: from a state and the instance's parameters to a control, with a recurrent
state of its own.

Adding a controller is one class::

    class MyController(Controller):  # registered as "MyController"
        def initial_state(self, x0, params): ...
        def step(self, x, params, state): ...
        def architecture(self): return {"kind": self.kind, ...}
        @classmethod
        def for_system(cls, system, options, environment): ...

and a configuration trains it by naming it (:func:`controller_class`): its kind, once the
module defining it is imported, or ``"package.module:MyController"``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from stlsynth.plugins import concrete_class

if TYPE_CHECKING:
    from stlsynth.environment import Environment
    from stlsynth.options import ControllerOptions
    from stlsynth.systems import System

__all__ = ["KINDS", "Controller", "Model", "controller_class"]

_REGISTRY: dict[str, type[Model]] = {}

KINDS: Mapping[str, type[Model]] = MappingProxyType(_REGISTRY)
"""Every registered model class by its ``kind`` (read-only; filled by subclassing)."""


class Model(nn.Module, ABC):
    """A network that a model file can hold (abstract).

    Subclassing registers the class in :data:`KINDS` under ``kind``: the class name, or the
    ``kind=`` keyword of the class statement; ``abstract=True`` there registers nothing
    (an intermediate base). A kind already registered is refused (``ValueError``).
    """

    kind: ClassVar[str] = ""

    def __init_subclass__(cls, *, kind: str | None = None, abstract: bool = False, **kw: Any):
        super().__init_subclass__(**kw)
        if abstract:
            return
        name = cls.__name__ if kind is None else kind
        if not isinstance(name, str) or not name:
            raise TypeError(f"a model kind must be a non-empty string, got {name!r}")
        if name in _REGISTRY:
            other = _REGISTRY[name]
            raise ValueError(
                f"model kind {name!r} is already registered by "
                f"{other.__module__}.{other.__qualname__}: give the class another name or kind"
            )
        cls.kind = name
        _REGISTRY[name] = cls

    @abstractmethod
    def architecture(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments, with ``"kind": self.kind``."""

    @classmethod
    def from_architecture(cls, architecture: Mapping[str, Any]) -> Model:
        """A new module (fresh weights) that ``architecture`` describes.

        Parameters
        ----------
        architecture
            What :meth:`architecture` returned; its ``kind`` picks the class, which must be
            ``cls`` or a subclass of it (``Model.from_architecture`` rebuilds any kind).

        Returns
        -------
        Model
            An instance of the registered class of that kind.
        """
        args = dict(architecture)
        name = args.pop("kind", None)
        target = _REGISTRY.get(name) if isinstance(name, str) else None
        if target is None:
            raise ValueError(f"unknown kind of model {name!r} (known: {', '.join(_REGISTRY)})")
        if not issubclass(target, cls):
            raise ValueError(f"a {name} is not a {cls.__name__}")
        return target(**args)


class Controller(Model, abstract=True):
    """A feedback law with a recurrent state: ``u_k, s_k = step(x_k, params, s_{k-1})``.

    Shapes: states ``x`` (B, n_x), the instance's parameters ``params`` (B, N_rows,
    width), controls ``u`` (B, n_u). A controller is rolled out on a system by
    :func:`stlsynth.models.rollout`, trained by :func:`stlsynth.training.fit_controller`,
    saved and rebuilt by :mod:`stlsynth.checkpoints`, and used by any policy.
    """

    @abstractmethod
    def initial_state(self, x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The recurrent state before the first step.

        Parameters
        ----------
        x0
            Initial states (B, n_x).
        params
            The instances' parameters (B, N_rows, width).

        Returns
        -------
        tuple of torch.Tensor
            The state, each tensor with B rows, on ``x0``'s dtype and device.
        """

    @abstractmethod
    def step(
        self, x: torch.Tensor, params: torch.Tensor, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One control step.

        Parameters
        ----------
        x, params
            The current states (B, n_x) and the instances' parameters (B, N_rows, width).
        state
            The recurrent state from :meth:`initial_state` or the previous step.

        Returns
        -------
        tuple
            Controls ``u`` (B, n_u) and the next recurrent state.
        """

    @classmethod
    @abstractmethod
    def for_system(
        cls, system: System, options: ControllerOptions, environment: Environment | int
    ) -> Controller:
        """A fresh controller of this kind for ``system``, sized and seeded by ``options``.

        Parameters
        ----------
        system
            Gives ``n_x``, ``n_u`` and the control bounds (and whatever else the kind reads).
        options
            Training options; ``seed`` fixes the initial weights.
        environment
            The schema of the instances' parameters it will see (a scenario's
            ``environment()``, as the train stage passes it), or the width of one set of
            obstacles (:meth:`~stlsynth.environment.Environment.of_width`).
        """

    def fit_normalization(self, x0: torch.Tensor, params: torch.Tensor) -> None:
        """Fit input statistics on training instances (default: nothing to fit).

        Parameters
        ----------
        x0
            Initial states (N, n_x).
        params
            Parameters (N, N_rows, width).
        """

    def forward(
        self, x: torch.Tensor, params: torch.Tensor, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """Same as :meth:`step`."""
        return self.step(x, params, state)


def controller_class(name: str) -> type[Controller]:
    """The controller class that ``name`` stands for.

    Parameters
    ----------
    name
        A registered kind (:data:`KINDS`, e.g. ``"RNNController"``), or
        ``"package.module:Class"``: the module is imported (which registers its classes)
        and ``Class`` taken from it.

    Raises
    ------
    ValueError
        One line naming what is wrong: an unknown kind, a module that cannot be imported, a
        missing attribute, or a class that is not a concrete :class:`Controller`.
    """
    if ":" in name:
        return concrete_class(name, Controller)
    target = _REGISTRY.get(name)
    if target is None:
        known = ", ".join(k for k, c in _REGISTRY.items() if issubclass(c, Controller))
        raise ValueError(
            f"unknown controller {name!r} (registered: {known}; or give 'package.module:Class')"
        )
    if not issubclass(target, Controller):
        raise ValueError(f"{name!r} is not a Controller class")
    return target
