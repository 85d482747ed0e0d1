"""Imitation of optimal trajectories: demonstrations, the teacher-forced loss, and the
relabelling of the states a learner visits by a solver (DAgger).

The paper's controllers learn from the STL loss alone, by the gradient through min and max,
which follows one branch of a disjunction and stays there. Imitation shows them the optimal
controls first (behaviour cloning), then keeps the imitation term beside the STL loss with a
weight that decays to zero (:class:`ImitationOptions`). Teacher forcing on the optimal
states alone drifts in closed loop: states the learner visits itself are labelled by the
solver too (:func:`relabel`, within a budget of solves).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stlsynth.errors import StlsynthError
from stlsynth.models import Controller, ModeConditionedController, rollout
from stlsynth.options import ImitationOptions
from stlsynth.stl import Exact, robustness

__all__ = [
    "Demonstrations",
    "imitation_loss",
    "imitation_weight",
    "relabel",
    "require_demonstrations",
]


def imitation_weight(options: ImitationOptions, epoch: float) -> float:
    """The imitation term's weight after ``epoch`` epochs (fractional): ``weight`` times
    ``max(0, 1 - epoch / anneal_epochs)``, or ``weight`` where ``anneal_epochs`` is 0."""
    if options.anneal_epochs == 0:
        return options.weight
    return options.weight * max(0.0, 1.0 - epoch / options.anneal_epochs)


@dataclass(frozen=True)
class Demonstrations:
    """Trajectories to imitate, one row per instance.

    Attributes
    ----------
    params
        The instances' parameters (M, N_rows, width).
    X
        States (M, T+1, n_x); ``X[:, 0]`` is the initial state.
    U
        Controls (M, T, n_u).
    labelled
        Which steps' controls are to be imitated (M, T), bool: every step of an optimal
        trajectory; from the relabelled step on for a learner's prefix completed by the
        solver.
    modes
        The cluster (from 0) of each demonstration (M,), int: the mode a
        :class:`~stlsynth.models.ModeConditionedController` imitates it in (other
        controllers ignore it).
    """

    params: np.ndarray
    X: np.ndarray
    U: np.ndarray
    labelled: np.ndarray
    modes: np.ndarray

    def __post_init__(self) -> None:
        m, t = self.U.shape[:2]
        shapes = (self.params.shape[0], *self.X.shape[:2], *self.labelled.shape, *self.modes.shape)
        if shapes != (m, m, t + 1, m, t, m):
            raise ValueError(
                f"demonstrations of mismatched shapes: params {self.params.shape}, X "
                f"{self.X.shape}, U {self.U.shape}, labelled {self.labelled.shape}, modes "
                f"{self.modes.shape}"
            )

    def __len__(self) -> int:
        return len(self.U)

    @classmethod
    def of(
        cls, params: np.ndarray, X: np.ndarray, U: np.ndarray, modes: np.ndarray | None = None
    ) -> Demonstrations:
        """Whole trajectories, every step labelled, of ``modes`` (all 0 where None: a
        mode-conditioned controller imitates them all in its first mode)."""
        modes = np.zeros(len(U), dtype=np.int64) if modes is None else np.asarray(modes)
        return cls(params, X, U, np.ones(U.shape[:2], dtype=bool), modes.astype(np.int64))

    def join(self, other: Demonstrations) -> Demonstrations:
        """These rows, then ``other``'s."""
        return Demonstrations(
            *(np.concatenate([a, b]) for a, b in zip(self.arrays(), other.arrays(), strict=True))
        )

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(params, X, U, labelled, modes)``."""
        return self.params, self.X, self.U, self.labelled, self.modes


def imitation_loss(
    model: Controller,
    params: torch.Tensor,
    X: torch.Tensor,
    U: torch.Tensor,
    labelled: torch.Tensor,
    modes: torch.Tensor | None = None,
) -> torch.Tensor:
    """The teacher-forced imitation loss: the controller stepped along the demonstrated
    states (its recurrent state carried), its controls compared with the demonstrated
    ones, each component scaled by half its control range.

    Parameters
    ----------
    model
        Any controller with ``u_min`` and ``u_max`` buffers or attributes (n_u,).
    params, X, U, labelled, modes
        A batch of :class:`Demonstrations` as tensors: (B, N_rows, width), (B, T+1, n_x),
        (B, T, n_u), (B, T) bool, (B,) integer or None. A
        :class:`~stlsynth.models.ModeConditionedController` is stepped in ``modes`` where
        they are given, in its own choice otherwise.

    Returns
    -------
    torch.Tensor
        The mean over labelled steps of ``sum_i ((u_i - u*_i) / r_i)^2``, with ``r`` half
        the control range (0 where no step is labelled).
    """
    half = (torch.as_tensor(model.u_max) - torch.as_tensor(model.u_min)).to(U) / 2
    if modes is not None and isinstance(model, ModeConditionedController):
        state = model.initial_state_in(modes, X[:, 0])
    else:
        state = model.initial_state(X[:, 0], params)
    errors = []
    for k in range(U.shape[1]):
        u, state = model.step(X[:, k], params, state)
        errors.append((((u - U[:, k]) / half) ** 2).sum(-1))
    err = torch.stack(errors, 1)
    weight = labelled.to(err.dtype)
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


def relabel(
    model: Controller,
    scenario: Any,
    demonstrations: Demonstrations,
    options: ImitationOptions,
    rng: np.random.Generator,
) -> tuple[Demonstrations, int]:
    """One DAgger round: the learner's rollouts from demonstrated instances, each completed
    from a visited state by the solver, kept where the completed trajectory satisfies the
    specification.

    At most ``options.dagger_solves`` instances (drawn by ``rng``) are rolled out; for each,
    a step ``k`` in ``1..T-1`` is drawn and the rest of the horizon is solved from the
    learner's state ``x_k`` with the steps before kept as flown
    (:class:`~stlsynth.trajopt.ShrinkingHorizon`, warm-started from the learner's own
    controls, ``options.dagger_seconds`` per solve). Only the steps from ``k`` on are
    labelled: the states before are the learner's, their controls its own.

    Returns
    -------
    tuple
        The new demonstrations (only those whose completed trajectory satisfies the
        specification exactly) and the number of solves made (never above the budget).
    """
    from stlsynth.trajopt.shrinking import ShrinkingHorizon  # CasADi only when relabelling

    T = scenario.horizon
    rows = rng.choice(len(demonstrations), min(options.dagger_solves, len(demonstrations)), False)
    params = demonstrations.params[rows]
    Xl, Ul = _learner(model, scenario, demonstrations, rows)
    solver = ShrinkingHorizon(scenario, options.dagger_seconds)
    kept: list[tuple[np.ndarray, ...]] = []
    for i in range(len(rows)):
        k = int(rng.integers(1, T)) if T > 1 else 0
        plan = solver.solve(Xl[i, : k + 1], Ul[i, :k], params[i], Ul[i, k:])
        U = np.concatenate([Ul[i, :k], plan.controls])
        X = _rolled(scenario, Xl[i, 0], U)
        spec = scenario.spec(torch.as_tensor(params[i : i + 1], dtype=torch.float64))
        if float(robustness(spec, torch.as_tensor(X[None]), Exact())[0]) > 0:
            mask = np.arange(T) >= k
            kept.append((params[i], X, U, mask, demonstrations.modes[rows[i]]))
    if not kept:
        empty = demonstrations.arrays()
        return Demonstrations(*(a[:0] for a in empty)), len(rows)
    return Demonstrations(*(np.stack(a) for a in zip(*kept, strict=True))), len(rows)


def _learner(
    model: Controller, scenario: Any, demonstrations: Demonstrations, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The learner's states (R, T+1, n_x) and controls (R, T, n_u) from the demonstrated
    instances ``rows``, in float64; a mode-conditioned learner flies each in its
    demonstration's mode."""
    T, system, like = scenario.horizon, scenario.system, next(model.parameters())
    modes = demonstrations.modes[rows]
    conditioned = isinstance(model, ModeConditionedController)
    X, U = np.zeros((len(rows), T + 1, system.n_x)), np.zeros((len(rows), T, system.n_u))
    for m in np.unique(modes) if conditioned else [None]:
        at = np.ones(len(rows), dtype=bool) if m is None else modes == m
        flier = model.with_mode(int(m)) if conditioned else model
        with torch.no_grad():
            x0, P = (
                torch.as_tensor(a[rows[at]], dtype=like.dtype, device=like.device)
                for a in (demonstrations.X[:, 0], demonstrations.params)
            )
            X[at], U[at] = (a.double().cpu().numpy() for a in rollout(flier, system, x0, P, T))
    return X, U


def _rolled(scenario: Any, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The states (T+1, n_x) of controls ``U`` (T, n_u) from ``x0``, in float64."""
    with torch.no_grad():
        x = torch.as_tensor(x0, dtype=torch.float64)[None]
        states = [x]
        for u in torch.as_tensor(U, dtype=torch.float64):
            states.append(scenario.system.step(states[-1], u[None]))
    return torch.cat(states).numpy()


def require_demonstrations(
    options: ImitationOptions, demonstrations: Demonstrations | None, name: str
) -> None:
    """Refuse imitation asked for without any demonstration to imitate.

    Raises
    ------
    StlsynthError
        Naming ``train.imitation`` and the controller.
    """
    if options.enabled and (demonstrations is None or len(demonstrations) == 0):
        raise StlsynthError(
            f"train.imitation: {name} has no optimal trajectory to imitate (the optimal set "
            f"holds no satisfied solution for it); solve more instances (solve.n) or turn "
            f"imitation off (train.imitation.weight = 0, pretrain_passes = 0)"
        )
