"""The permutation-invariant classification network of the paper's Fig. 7 (DeepSets)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from stlsynth.environment import Environment
from stlsynth.models.base import Model

__all__ = ["DeepSetsClassifier", "Normalizer", "canonical_order", "checked_pooling", "mlp"]


def mlp(
    sizes: Sequence[int], activation: type[nn.Module] = nn.ReLU, last_activation: bool = False
) -> nn.Sequential:
    """Fully connected layers ``sizes[0] -> ... -> sizes[-1]`` with activations between."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_activation:
            layers.append(activation())
    return nn.Sequential(*layers)


def canonical_order(params: torch.Tensor) -> torch.Tensor:
    """Obstacle rows (..., N_rows, width) sorted lexicographically by their parameters.

    A sum over obstacles is order-invariant only up to floating-point rounding when there
    are more than two; summing in a canonical order makes the outputs exactly equal under
    any permutation.
    """
    if torch.onnx.is_in_onnx_export():
        # ONNX has no stable sort: an exported model sums in the order given, which
        # changes the sums only by rounding.
        return params
    out = params
    for j in reversed(range(params.shape[-1])):  # stable sorts, last key first
        idx = torch.sort(out[..., j], dim=-1, stable=True).indices
        out = torch.gather(out, -2, idx[..., None].expand_as(out))
    return out


def checked_pooling(pooling: str, environment: Environment, owner: str) -> str:
    """``pooling`` where it is ``"sum"``, or ``"rows"`` with a number of rows for every set
    of ``environment``.

    Raises
    ------
    ValueError
        Otherwise, naming ``owner`` (the kind of network).
    """
    if pooling not in ("sum", "rows"):
        raise ValueError(f"{owner} pooling must be 'sum' or 'rows', got {pooling!r}")
    if pooling == "rows" and any(s.count == 0 for s in environment.sets):
        raise ValueError(
            f"{owner} pooling 'rows' needs an environment schema with a number of rows for "
            "every set"
        )
    return pooling


class Normalizer(nn.Module):
    """``(x - mean) / std`` with statistics fitted on training data and saved as buffers.

    Parameters
    ----------
    dim
        Size of the last axis.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> Normalizer:
        """Set the statistics from samples ``x`` (..., dim); constant features keep std 1,
        and no samples keep mean 0 and std 1."""
        flat = x.reshape(-1, x.shape[-1]).to(self.mean)
        if not len(flat):  # no samples (an empty object set): keep the identity
            return self
        self.mean.copy_(flat.mean(0))
        std = flat.std(0) if len(flat) > 1 else torch.ones_like(self.mean)
        self.std.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise ``x`` (..., dim)."""
        return (x - self.mean) / self.std


class DeepSetsClassifier(Model):
    """``NN_B([x0, [sum_{j in S} NN_A^S(xi_j)]_S])``: logits of the cluster of an instance.

    Each object set ``S`` of the environment schema has its own ``NN_A^S``, summed over its
    objects, so the classifier is invariant to the order of the objects within a set by
    construction and tells the sets apart (a target is not an obstacle). Beyond the paper,
    ``pooling = "rows"`` puts each set's codes side by side in the order of its rows
    instead of summing them, for sets a scenario sorts (a cluster that names a set's member
    by its row is then a property the classifier can see).

    Parameters
    ----------
    n_x
        State dimension.
    n_classes
        Number of clusters.
    n_param
        Without ``environment``: the width of the lone object set (3: discs).
    hidden_a, hidden_b
        Hidden layer sizes of NN_A (paper: 2 x 128) and NN_B (2 x 64).
    environment
        The environment schema as
        :meth:`~stlsynth.environment.Environment.describe` gives it (overrides
        ``n_param``).
    pooling
        ``"sum"`` (the paper) or ``"rows"``; ``"rows"`` needs a number of rows for every
        set of the schema.

    Raises
    ------
    ValueError
        For another ``pooling``, or ``"rows"`` with a set of no fixed number of rows.
    """

    def __init__(
        self,
        n_x: int,
        n_classes: int,
        n_param: int = 3,
        hidden_a: Sequence[int] = (128, 128),
        hidden_b: Sequence[int] = (64, 64),
        environment: Sequence[Sequence[Any]] | None = None,
        pooling: str = "sum",
    ):
        super().__init__()
        if environment is None:
            env = Environment.of_width(n_param)
        else:
            env = Environment.from_description(environment)
        self.pooling = checked_pooling(pooling, env, "classifier")
        self.n_x, self.n_classes, self.environment = n_x, n_classes, env
        self.n_param = env.width
        self.hidden_a, self.hidden_b = tuple(hidden_a), tuple(hidden_b)
        self.norm_x = Normalizer(n_x)
        self.norm_p = nn.ModuleList(Normalizer(s.width) for s in env.sets)
        self.nn_a = nn.ModuleList(
            mlp([s.width, *self.hidden_a], last_activation=True) for s in env.sets
        )
        per_set = [1 if pooling == "sum" else s.count for s in env.sets]
        n_in = n_x + self.hidden_a[-1] * sum(per_set)
        self.nn_b = mlp([n_in, *self.hidden_b, n_classes])

    def fit_normalization(self, x0: torch.Tensor, params: torch.Tensor) -> None:
        """Fit the input statistics: ``x0`` (N, n_x), ``params`` (N, N_rows, width)."""
        self.norm_x.fit(x0)
        for norm, part in zip(self.norm_p, self.environment.split(params), strict=True):
            norm.fit(part)

    def forward(self, x0: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """Logits (B, n_classes) for ``x0`` (B, n_x) and ``params`` (B, N_rows, width)."""
        codes = [self.norm_x(x0)]
        parts = self.environment.split(params)
        for nn_a, norm, part in zip(self.nn_a, self.norm_p, parts, strict=True):
            if self.pooling == "rows":
                codes.append(nn_a(norm(part)).flatten(-2))
            else:
                codes.append(nn_a(norm(canonical_order(part))).sum(-2))
        return self.nn_b(torch.cat(codes, -1))

    @torch.no_grad()
    def predict(self, x0: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """Most probable cluster (B,) (paper eq. (14))."""
        return self.forward(x0, params).argmax(-1)

    def architecture(self) -> dict[str, Any]:
        """Constructor arguments, for saving and rebuilding."""
        return {
            "kind": self.kind,
            "n_x": self.n_x,
            "n_classes": self.n_classes,
            "n_param": self.n_param,
            "hidden_a": list(self.hidden_a),
            "hidden_b": list(self.hidden_b),
            "environment": self.environment.describe(),
            "pooling": self.pooling,
        }
