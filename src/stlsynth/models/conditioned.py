"""A mode-conditioned controller (beyond the paper): one network for every cluster, told
the cluster (its mode) by a learned embedding.

The paper trains one controller per cluster and switches between them (eq. (18)). A
:class:`ModeConditionedController` is a single RNN trained on every instance: its input
holds, beside the state and the environment, the embedding of the mode, which the
classifier it holds (frozen) picks once from ``(x0, params)``. The mode travels in
the recurrent state as its embedding, so the controller steps as any other does (the
policies, :func:`~stlsynth.models.rollout`, the runtime and the ONNX export take it as it
is); :meth:`~ModeConditionedController.with_mode` gives a copy forced to one mode, for a
simulate-select policy over the modes. The STL loss trains it in the modes its classifier
picks, as it runs; imitation steps it in each demonstration's own cluster
(:meth:`~ModeConditionedController.initial_state_in`), so that each mode's embedding learns
its cluster's behaviour whatever the classifier would have picked.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, final

import torch
from torch import nn

from stlsynth.models.base import Controller
from stlsynth.models.controller import EnvironmentRNN, rnn_arguments
from stlsynth.models.deepsets import DeepSetsClassifier

if TYPE_CHECKING:
    from stlsynth.environment import Environment
    from stlsynth.options import ControllerOptions
    from stlsynth.systems import System

__all__ = ["ModeConditionedController"]


@final
class ModeConditionedController(EnvironmentRNN, Controller):
    """``h_k = cell(h_{k-1}, [x_k, e_k, E[m]])``, ``u_k`` as eq. (7): the RNN controller of
    :class:`~stlsynth.models.RNNController` whose input also holds the row ``E[m]`` of a
    learned embedding ``E`` (n_modes, embed_dim) of the mode ``m``.

    The mode is, in order: ``forced_mode`` where it is set; the argmax of the classifier
    on ``(x0, params)`` where the controller holds one (as
    :class:`~stlsynth.models.ClassifierSwitch` picks its controller); 0 otherwise (one
    mode). :meth:`initial_state` picks it and returns the recurrent state of the RNN
    followed by ``E[m]`` (B, embed_dim), which :meth:`step` reads and carries unchanged.
    The classifier's weights are part of the controller's (its state dict, its model
    file) but frozen (``requires_grad`` False): the controller's training leaves it as
    the classify stage trained it, and :meth:`fit_normalization` fits the RNN's inputs
    only. :meth:`for_system` (as :meth:`~stlsynth.models.RNNController.for_system`)
    builds one of one mode and no classifier; :meth:`conditioned_on`, one of a mode per
    cluster of a classifier.

    Parameters
    ----------
    n_modes
        The number of modes (the classifier's clusters).
    embed_dim
        The size of a mode's embedding.
    classifier
        The architecture of the classifier (a
        :class:`~stlsynth.models.DeepSetsClassifier`'s ``architecture()``) of
        ``n_modes`` classes, or None: no classifier (one mode, or a ``forced_mode``).
    forced_mode
        The mode (``0 .. n_modes - 1``) to use for every instance instead of the
        classifier's, or None.
    **rnn
        The arguments of :class:`~stlsynth.models.RNNController` (``n_x``, ``n_u``,
        ``u_min``, ``u_max``, ``hidden``, ``cell``, ``environment``, ...), by keyword.

    Raises
    ------
    ValueError
        For a classifier of another number of classes or state dimension, a
        ``forced_mode`` out of range, or several modes with neither a classifier nor a
        forced mode.
    """

    def __init__(
        self,
        *,
        n_modes: int = 1,
        embed_dim: int = 8,
        classifier: Mapping[str, Any] | None = None,
        forced_mode: int | None = None,
        **rnn: Any,
    ):
        if isinstance(n_modes, bool) or not isinstance(n_modes, int) or n_modes < 1:
            raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
        super().__init__(**rnn, extra_inputs=embed_dim)
        self.n_modes, self.embed_dim = n_modes, embed_dim
        self.embedding = nn.Embedding(n_modes, embed_dim)
        self.classifier = None if classifier is None else self._frozen(classifier)
        self.forced_mode = self._checked_mode(forced_mode)
        if self.classifier is None and forced_mode is None and n_modes > 1:
            raise ValueError(
                f"a ModeConditionedController of {n_modes} modes needs a classifier or a "
                f"forced_mode to tell its mode"
            )

    def _frozen(self, architecture: Mapping[str, Any]) -> DeepSetsClassifier:
        """The classifier ``architecture`` describes, its parameters frozen."""
        classifier = DeepSetsClassifier.from_architecture(architecture)
        if not isinstance(classifier, DeepSetsClassifier):
            raise ValueError(f"the classifier must be a DeepSetsClassifier, got {architecture!r}")
        if classifier.n_classes != self.n_modes or classifier.n_x != self.n_x:
            raise ValueError(
                f"a classifier of {classifier.n_classes} classes and n_x = {classifier.n_x} "
                f"for a controller of {self.n_modes} modes and n_x = {self.n_x}"
            )
        return classifier.requires_grad_(False)

    def _checked_mode(self, mode: int | None) -> int | None:
        """``mode`` if it is None or a mode of the controller."""
        if mode is None:
            return None
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < self.n_modes:
            raise ValueError(f"mode must be an integer in [0, {self.n_modes}), got {mode!r}")
        return mode

    @classmethod
    def conditioned_on(
        cls,
        classifier: DeepSetsClassifier,
        system: System,
        options: ControllerOptions,
        environment: Environment | int,
        embed_dim: int = 8,
    ) -> ModeConditionedController:
        """A controller of ``system`` with a mode per cluster of ``classifier``, which it
        holds (a frozen copy) to pick the mode of each instance.

        Parameters
        ----------
        classifier
            A trained :class:`~stlsynth.models.DeepSetsClassifier` (left unchanged).
        system, options, environment
            As :meth:`~stlsynth.models.RNNController.for_system`; the RNN's initial weights
            and the embedding are those of :meth:`for_system` with one row per mode.
        embed_dim
            The size of a mode's embedding.

        Raises
        ------
        TypeError
            If ``classifier`` is not a DeepSetsClassifier.
        """
        if not isinstance(classifier, DeepSetsClassifier):
            raise TypeError(
                f"conditioned_on takes a DeepSetsClassifier, got a {type(classifier).__name__}"
            )
        args = rnn_arguments(system, options, environment)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            model = cls(
                **args,
                n_modes=classifier.n_classes,
                embed_dim=embed_dim,
                classifier=classifier.architecture(),
            )
        assert model.classifier is not None
        model.classifier.load_state_dict(classifier.state_dict())
        return model

    def with_mode(self, mode: int) -> ModeConditionedController:
        """A copy (its own weights, equal to these) that uses ``mode`` for every instance.

        Raises
        ------
        ValueError
            For a mode out of ``0 .. n_modes - 1``.
        """
        forced = copy.deepcopy(self)
        forced.forced_mode = self._checked_mode(mode)
        return forced

    def mode(self, x0: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """The mode (B,) of each instance, ``x0`` (B, n_x) and ``params`` (B, N_rows,
        width): the forced one, the classifier's argmax, or 0."""
        zeros = torch.zeros_like(x0[:, 0], dtype=torch.long)  # keeps B symbolic in an export
        if self.forced_mode is not None:
            return zeros + self.forced_mode
        if self.classifier is None:
            return zeros
        return self.classifier(x0, params).argmax(-1)

    def initial_state(self, x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The RNN's zero state (``(h, c)`` of (B, hidden) for an LSTM, ``(h,)``
        otherwise) and the embedding (B, embed_dim) of each instance's :meth:`mode`."""
        return self.initial_state_in(self.mode(x0, params), x0)

    def initial_state_in(self, modes: torch.Tensor, x0: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """As :meth:`initial_state`, in the given ``modes`` (B,) (integers in
        ``0 .. n_modes - 1``) instead of the controller's own choice: how a demonstration
        of a known mode is imitated."""
        return (*self.zero_state(x0), self.embedding(modes).to(x0.dtype))

    def step(
        self, x: torch.Tensor, params: torch.Tensor, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One control step: ``x`` (B, n_x), ``params`` (B, N_rows, width) -> ``u`` (B, n_u);
        the mode's embedding, the last tensor of ``state``, is carried."""
        code = state[-1]
        u, recurrent = self.recur(torch.cat([self.observe(x, params), code], -1), state[:-1])
        return u, (*recurrent, code)

    def architecture(self) -> dict[str, Any]:
        """Constructor arguments, for saving and rebuilding (the classifier's nested)."""
        return {
            **self.rnn_architecture(),
            "n_modes": self.n_modes,
            "embed_dim": self.embed_dim,
            "classifier": None if self.classifier is None else self.classifier.architecture(),
            "forced_mode": self.forced_mode,
        }
