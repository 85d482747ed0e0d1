"""The RNN controller (paper eqs. (6)-(7)), seeing the state and the obstacles, and the
layers it is made of (:class:`EnvironmentRNN`), which other controllers share."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Self, final

import torch
from torch import nn

from stlsynth.environment import Environment, object_inputs
from stlsynth.models.base import Controller
from stlsynth.models.deepsets import Normalizer, canonical_order, checked_pooling, mlp

if TYPE_CHECKING:
    from stlsynth.options import ControllerOptions
    from stlsynth.systems import System

__all__ = ["EnvironmentRNN", "RNNController", "rnn_arguments"]

_CELLS = {"lstm": nn.LSTMCell, "gru": nn.GRUCell, "rnn": nn.RNNCell}


def rnn_arguments(
    system: System, options: ControllerOptions, environment: Environment | int
) -> dict[str, Any]:
    """The constructor arguments of an RNN controller of ``system`` (an
    :class:`EnvironmentRNN`'s): ``options.hidden`` units of ``options.cell``, seeing the
    system's angles and heading.

    Parameters
    ----------
    system
        Gives ``n_x``, ``n_u``, the control bounds, ``position_dims``, ``angle_dims`` and
        ``heading_dim``.
    options
        ``hidden``, ``cell`` and ``pooling`` are read.
    environment
        The scenario's environment schema, or the width of one set of obstacles
        (:meth:`~stlsynth.environment.Environment.of_width`).

    Returns
    -------
    dict
        ``n_x``, ``n_u``, ``u_min``, ``u_max``, ``hidden``, ``cell``, ``pooling``, ``n_param``,
        ``position_dims``, ``angle_dims``, ``heading_dim`` and ``environment`` (described).
    """
    if isinstance(environment, int):
        environment = Environment.of_width(environment, len(system.position_dims))
    return {
        "n_x": system.n_x,
        "n_u": system.n_u,
        "u_min": system.u_min,
        "u_max": system.u_max,
        "hidden": options.hidden,
        "cell": options.cell,
        "pooling": options.pooling,
        "n_param": environment.width,
        "position_dims": system.position_dims,
        "angle_dims": system.angle_dims,
        "heading_dim": system.heading_dim,
        "environment": environment.describe(),
    }


class EnvironmentRNN:
    """The layers and the step of an RNN controller that sees the environment: a mixin of
    :class:`~stlsynth.models.Controller` subclasses (before it among the bases), whose
    constructor it is.

    Its input at step k is ``[x_k, e_k]`` (:meth:`observe`) and whatever the subclass puts
    beside it (``extra_inputs`` more columns); its output is eq. (7)'s bounded control
    (:meth:`recur`). :class:`RNNController` is this alone.
    """

    def __init__(
        self,
        n_x: int,
        n_u: int,
        u_min: Sequence[float],
        u_max: Sequence[float],
        hidden: int = 32,
        cell: str = "lstm",
        n_param: int = 3,
        position_dims: Sequence[int] = (0, 1),
        obstacle_features: int = 16,
        angle_dims: Sequence[int] = (),
        heading_dim: int | None = None,
        environment: Sequence[Sequence[Any]] | None = None,
        pooling: str = "sum",
        *,
        extra_inputs: int = 0,
    ) -> None:
        """Make the layers (the arguments of :class:`RNNController`); the cell's input has
        ``extra_inputs`` columns more than :meth:`observe` gives, for a subclass that feeds
        them (:class:`RNNController` feeds none)."""
        super().__init__()
        if cell not in _CELLS:
            raise ValueError(f"controller cell must be one of {', '.join(_CELLS)}, got {cell!r}")
        self.n_x, self.n_u, self.hidden, self.cell_type = n_x, n_u, hidden, cell
        self.position_dims = tuple(position_dims)
        self.obstacle_features = obstacle_features
        self.angle_dims = tuple(angle_dims)
        if len(self.position_dims) != 2 and heading_dim is not None:
            raise ValueError("heading_dim needs a planar position (two position_dims)")
        self.heading_dim = heading_dim
        if environment is None:
            env = Environment.of_width(n_param, len(self.position_dims))
        else:
            env = Environment.from_description(environment)
        self.environment, self.n_param = env, env.width
        self.pooling = checked_pooling(pooling, env, "controller")
        n_in = n_x + len(self.angle_dims)  # each angle becomes (sin, cos)
        self.register_buffer("u_min", torch.as_tensor(u_min, dtype=torch.float32))
        self.register_buffer("u_max", torch.as_tensor(u_max, dtype=torch.float32))
        self.norm_x = Normalizer(n_in)
        sizes = [s.encoding_size(heading_dim is not None) for s in env.sets]
        self.norm_p = nn.ModuleList(Normalizer(n) for n in sizes)
        self.phi = nn.ModuleList(mlp([n, 32, obstacle_features], activation=nn.Tanh) for n in sizes)
        per_set = [1 if pooling == "sum" else s.count for s in env.sets]
        n_env = obstacle_features * sum(per_set)
        self.cell = _CELLS[cell](n_in + n_env + extra_inputs, hidden)
        self.out = nn.Linear(hidden, n_u)

    @classmethod
    def for_system(
        cls, system: System, options: ControllerOptions, environment: Environment | int
    ) -> Self:
        """The default controller of ``system`` of this class: the arguments
        :func:`rnn_arguments` gives (``options.hidden`` units of ``options.cell``, seeing
        its angles and heading), initialised from ``options.seed``.

        Parameters
        ----------
        system, options, environment
            As :func:`rnn_arguments`; ``options.seed`` is read too.

        Returns
        -------
        EnvironmentRNN
            A ``cls``, untrained (its normalisation not yet fitted); the global random state
            is left as it was.
        """
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            return cls(**rnn_arguments(system, options, environment))

    def fit_normalization(self, x0: torch.Tensor, params: torch.Tensor) -> None:
        """Fit input statistics on training instances: ``x0`` (N, n_x), ``params`` (N,
        N_rows, width) (the objects seen from the initial positions)."""
        self.norm_x.fit(self._state_features(x0))
        for norm, z in zip(self.norm_p, self.obstacle_inputs(x0, params), strict=True):
            norm.fit(z)

    def _state_features(self, x: torch.Tensor) -> torch.Tensor:
        if not self.angle_dims:
            return x
        keep = [i for i in range(self.n_x) if i not in self.angle_dims]
        ang = x[..., list(self.angle_dims)]
        return torch.cat([x[..., keep], torch.sin(ang), torch.cos(ang)], -1)

    def obstacle_inputs(
        self, x: torch.Tensor, params: torch.Tensor, canonical: bool = False
    ) -> list[torch.Tensor]:
        """What the controller sees of each object, per set, before normalisation.

        Parameters
        ----------
        x
            States (B, n_x).
        params
            Environment parameters (B, N_rows, width).
        canonical
            Whether each set's rows come in :func:`canonical_order` (as the controller
            sums them) rather than as given.

        Returns
        -------
        list of torch.Tensor
            One (B, count, size) per set of the environment
            (:func:`~stlsynth.environment.object_inputs`): for discs the offset
            of each centre from the position, the radius, the clearance, then with a
            ``heading_dim`` the offset in the body frame (ahead, left).
        """
        p = x[:, list(self.position_dims)]  # (B, nd)
        heading = x[:, self.heading_dim] if self.heading_dim is not None else None
        parts = self.environment.split(params)
        if canonical:
            parts = [canonical_order(part) for part in parts]
        return [
            object_inputs(s, p, heading, part)
            for s, part in zip(self.environment.sets, parts, strict=True)
        ]

    def observe(self, x: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """``[x_k, e_k]`` normalised: the state (its angles as sine and cosine) and, per set,
        the sum of the objects' codes (``pooling = "sum"``) or the codes of its rows side by
        side in their order (``"rows"``), for ``x`` (B, n_x) and ``params`` (B, N_rows,
        width); (B, n_in + n_env)."""
        codes = [self.norm_x(self._state_features(x))]
        rows = self.pooling == "rows"
        seen = self.obstacle_inputs(x, params, canonical=not rows)
        for phi, norm, z in zip(self.phi, self.norm_p, seen, strict=True):
            code = phi(norm(z))
            codes.append(code.flatten(-2) if rows else code.sum(-2))
        return torch.cat(codes, -1)

    def zero_state(self, x0: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Zero recurrent state (B, hidden) for ``x0`` (B, n_x): ``(h, c)`` for an LSTM,
        ``(h,)`` otherwise."""
        h = x0.new_zeros(x0.shape[0], self.hidden)  # not len(): export keeps B symbolic
        return (h, h.clone()) if self.cell_type == "lstm" else (h,)

    def recur(
        self, inp: torch.Tensor, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """The cell on ``inp`` (B, cell inputs) from ``state``: the control ``u`` (B, n_u)
        of eq. (7), inside its bounds, and the next recurrent state."""
        if self.cell_type == "lstm":
            h, c = self.cell(inp, state)
            new_state: tuple[torch.Tensor, ...] = (h, c)
        else:
            h = self.cell(inp, state[0])
            new_state = (h,)
        lo, hi = self.u_min.to(h), self.u_max.to(h)
        u = (hi - lo) / 2 * torch.tanh(self.out(h)) + (hi + lo) / 2  # eq. (7)
        # Rounding can put (hi - lo)/2 + (hi + lo)/2 an ulp past hi; the clamp makes the
        # bounds exact without changing the value anywhere else.
        return torch.maximum(torch.minimum(u, hi), lo), new_state

    def rnn_architecture(self) -> dict[str, Any]:
        """The arguments of the constructor (less ``extra_inputs``), with the kind."""
        return {
            "kind": self.kind,
            "n_x": self.n_x,
            "n_u": self.n_u,
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "hidden": self.hidden,
            "cell": self.cell_type,
            "pooling": self.pooling,
            "n_param": self.n_param,
            "position_dims": list(self.position_dims),
            "obstacle_features": self.obstacle_features,
            "angle_dims": list(self.angle_dims),
            "heading_dim": self.heading_dim,
            "environment": self.environment.describe(),
        }


@final
class RNNController(EnvironmentRNN, Controller):
    """``h_k = cell(h_{k-1}, [x_k, e_k])``, ``u_k = (u_max - u_min)/2 tanh(W h_k) + (u_max +
    u_min)/2``.

    ``e_k = [sum_{j in S} phi_S(z_j)]_S`` encodes the environment relative to the current
    position: for each object set ``S`` of the scenario's environment schema
    (:class:`~stlsynth.environment.Environment`) a sum over its objects (so the
    controller is invariant to their order within a set), the sums side by side. With
    ``pooling = "rows"`` a set's codes ``phi_S(z_j)`` are side by side in the order of its
    rows instead: the controller can tell "the first row" from the others, which a sum
    cannot (for sets whose rows a scenario sorts, ``order = "nearest"``). Without it
    the controller could not avoid obstacles it was never told about. Per disc,
    ``z_j = [c_j - p_k, r_j, ||c_j - p_k|| - r_j]`` (offset, radius, clearance), and with a
    ``heading_dim`` also the offset in the body frame ``R(-theta_k) (c_j - p_k)`` (what is
    ahead and to which side); :meth:`obstacle_inputs` computes them. This encoding goes
    beyond the paper, which does not say how its controller sees the obstacles.

    Parameters
    ----------
    n_x, n_u
        State and control dimensions.
    u_min, u_max
        Control bounds (eq. (7) keeps ``u`` inside them for any input).
    hidden
        Recurrent state size (paper: 32).
    cell
        ``"lstm"`` (default), ``"gru"`` or ``"rnn"``.
    n_param
        Without ``environment``: the width of one set of obstacles, discs ``[c1, c2, r]``
        where it is one more than the position's dimension.
    position_dims
        The position components of the state (relative obstacle encoding).
    obstacle_features
        Size of ``e_k`` per object set (per row, with ``pooling = "rows"``).
    angle_dims
        State components that are angles: the network sees their sine and cosine instead
        of the raw value (which jumps by 2 pi for the same heading).
    heading_dim
        The state component that is the heading angle (adds the body-frame offsets), or
        ``None``.
    environment
        The environment schema as
        :meth:`~stlsynth.environment.Environment.describe` gives it (overrides
        ``n_param``).
    pooling
        ``"sum"`` (default): each set's codes summed; ``"rows"``: side by side in the
        order of the rows (needs ``environment``: a fixed number of rows per set).
    extra_inputs
        Keyword only, 0 here: the columns that a subclass of :class:`EnvironmentRNN`
        feeds the cell beside ``[x_k, e_k]`` (not part of :meth:`architecture`).
    """

    def initial_state(self, x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Zero recurrent state (B, hidden) for ``x0`` (B, n_x): ``(h, c)`` for an LSTM,
        ``(h,)`` otherwise."""
        return self.zero_state(x0)

    def step(
        self, x: torch.Tensor, params: torch.Tensor, state: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One control step: ``x`` (B, n_x), ``params`` (B, N_rows, width) -> ``u`` (B, n_u)."""
        return self.recur(self.observe(x, params), state)

    def architecture(self) -> dict[str, Any]:
        """Constructor arguments, for saving and rebuilding."""
        return self.rnn_architecture()
