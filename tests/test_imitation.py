"""Imitation of optimal trajectories: the teacher-forced loss by hand, the annealed weight,
behaviour cloning that recovers a known optimal feedback, and DAgger's relabelling."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import scipy.linalg
import torch

from stlsynth.builtin_configs import config_path
from stlsynth.config import config_from_dict, load_config
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import Controller, ModeConditionedController, RNNController, rollout
from stlsynth.models.controller import rnn_arguments
from stlsynth.options import ControllerOptions, ImitationOptions
from stlsynth.scenarios import build_scenario
from stlsynth.stl import Box, parse
from stlsynth.systems import DoubleIntegrator
from stlsynth.training import (
    Demonstrations,
    fit_controller,
    imitation_loss,
    imitation_weight,
    relabel,
)


class Constant(Controller, kind="test_imitation.Constant"):
    """A controller whose control is one learnable vector, whatever it sees."""

    def __init__(self, u: tuple[float, ...], u_min: tuple[float, ...], u_max: tuple[float, ...]):
        super().__init__()
        self.u = torch.nn.Parameter(torch.tensor(u))
        self.u_min, self.u_max = torch.tensor(u_min), torch.tensor(u_max)

    def initial_state(self, x0, params):
        return (x0.new_zeros(len(x0), 1),)

    def step(self, x, params, state):
        return self.u.expand(len(x), -1), state

    def architecture(self) -> dict[str, Any]:
        return {"kind": self.kind, "u": self.u.tolist(), "u_min": [], "u_max": []}

    @classmethod
    def for_system(cls, system, options, environment):
        return cls((0.0,) * system.n_u, system.u_min, system.u_max)


def test_the_imitation_loss_by_hand():
    model = Constant((0.5, -1.0), (-1.0, -2.0), (1.0, 2.0))  # half ranges 1 and 2
    U = torch.tensor([[[0.0, 1.0], [0.5, -1.0], [1.5, 3.0]]])  # (1, T=3, 2)
    X = torch.zeros(1, 4, 3)
    labelled = torch.tensor([[True, False, True]])
    # step 0: (0.5/1)^2 + (-2/2)^2 = 1.25; step 2: (-1/1)^2 + (-4/2)^2 = 5
    loss = imitation_loss(model, torch.zeros(1, 1, 3), X, U, labelled)
    assert loss.item() == pytest.approx((1.25 + 5.0) / 2)
    none = imitation_loss(model, torch.zeros(1, 1, 3), X, U, torch.zeros(1, 3, dtype=torch.bool))
    assert none.item() == 0.0


def test_the_weight_falls_linearly_to_zero_over_the_annealed_epochs():
    options = ImitationOptions(weight=2.0, anneal_epochs=4)
    assert [imitation_weight(options, e) for e in (0, 1, 2.5, 4, 9)] == [2.0, 1.5, 0.75, 0, 0]
    assert imitation_weight(ImitationOptions(weight=3.0), 100) == 3.0  # no annealing


@dataclass(frozen=True)
class Hover:
    """A double integrator in the plane, whose specification the test does not care for."""

    system: DoubleIntegrator = field(default_factory=lambda: DoubleIntegrator(2, bound=1.0))
    horizon: int = 12
    gamma: float = 0.0

    def spec(self, params):
        return parse("F[0,12] goal", predicates={"goal": Box((-0.1, -0.1), (0.1, 0.1))})

    def control_cost(self, u, eps=0.0):
        return torch.sqrt((u * u).sum(-1) + eps).sum(-1)


def _lqr_gain(system: DoubleIntegrator) -> np.ndarray:
    """The infinite-horizon LQR gain of the system's linear step (Q = I, R = I)."""
    n = system.n_x
    eye = torch.eye(n, dtype=torch.float64)
    zeros = torch.zeros(n, system.n_u, dtype=torch.float64)
    A = np.stack([system.step(e[None], zeros[:1]).numpy()[0] for e in eye], 1)
    B = np.stack([system.step(eye[:1] * 0, u[None]).numpy()[0] for u in torch.eye(2)], 1)
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(n), np.eye(2))
    return np.linalg.solve(np.eye(2) + B.T @ P @ B, B.T @ P @ A)


def _feedback_trajectories(scenario: Hover, K: np.ndarray, x0: np.ndarray) -> Demonstrations:
    """The closed loop of ``u = -K x`` from each of ``x0`` (within the control bounds)."""
    X = [torch.as_tensor(x0)]
    U = []
    for _ in range(scenario.horizon):
        U.append(-X[-1] @ torch.as_tensor(K).T)
        X.append(scenario.system.step(X[-1], U[-1]))
    params = np.zeros((len(x0), 1, 3))
    return Demonstrations.of(params, torch.stack(X, 1).numpy(), torch.stack(U, 1).numpy())


def test_cloning_recovers_a_known_optimal_linear_feedback():
    scenario = Hover()
    K = _lqr_gain(scenario.system)
    rng = np.random.default_rng(0)
    x0 = np.concatenate([rng.uniform(-0.5, 0.5, (128, 2)), rng.uniform(-0.2, 0.2, (128, 2))], 1)
    demos = _feedback_trajectories(scenario, K, x0)
    assert np.abs(demos.U).max() < 1.0  # the optimal feedback never saturates here
    imitation = ImitationOptions(weight=1000.0, pretrain_passes=40)
    options = ControllerOptions(epochs=1, batch_size=32, lr=3e-3, hidden=16, imitation=imitation)
    model = RNNController.for_system(scenario.system, options, 3)
    fit_controller(model, scenario, x0, demos.params, options, demonstrations=demos)
    fresh = np.concatenate([rng.uniform(-0.4, 0.4, (64, 2)), rng.uniform(-0.15, 0.15, (64, 2))], 1)
    with torch.no_grad():
        X, U = rollout(
            model, scenario.system, torch.tensor(fresh).float(), torch.zeros(64, 1, 3), 12
        )
    optimal = -X[:, :-1].double() @ torch.as_tensor(K).T
    # The learner's own closed loop follows the optimal law to within 5% of its control range.
    err = (U.double() - optimal).abs().mean().item()
    expert = _feedback_trajectories(scenario, K, fresh)
    assert err < 0.05 * 2.0
    assert np.abs(X.numpy() - expert.X).max() < 0.3  # its states, within 0.3 of 1 m


def test_imitation_without_demonstrations_names_the_key():
    scenario = Hover()
    options = ControllerOptions(epochs=1, hidden=4, imitation=ImitationOptions(weight=1.0))
    model = RNNController.for_system(scenario.system, options, 3)
    with pytest.raises(StlsynthError, match=r"^train\.imitation: controller has no optimal"):
        fit_controller(model, scenario, np.zeros((4, 4)), np.zeros((4, 1, 3)), options)


@pytest.mark.parametrize("budget", [0, -3])
def test_a_dagger_budget_of_zero_or_less_is_refused_naming_the_key(budget):
    data = {"train": {"imitation": {"dagger_rounds": 1, "dagger_solves": budget}}}
    with pytest.raises(ConfigError, match=r"^train\.imitation\.dagger_solves must be >= 1, got"):
        config_from_dict(data)


def test_dagger_relabels_only_visited_states_within_its_budget():
    scenario = build_scenario(load_config(config_path("stlpy_reach_avoid")).scenario)
    options = ControllerOptions(hidden=8)
    model = RNNController.for_system(scenario.system, options, scenario.environment())
    inst = scenario.instances(0, "test", range(6))
    T = scenario.horizon
    fake = Demonstrations.of(
        inst.params, np.repeat(inst.x0[:, None], T + 1, 1), np.zeros((6, T, scenario.system.n_u))
    )
    imitation = ImitationOptions(weight=1.0, dagger_rounds=1, dagger_solves=3, dagger_seconds=2.0)
    new, solves = relabel(model, scenario, fake, imitation, np.random.default_rng(0))
    # How many completions satisfy the specification depends on the local optima IPOPT
    # reaches on this machine; what is checked holds for every one it keeps.
    assert solves == 3 and len(new) <= 3
    x0 = torch.as_tensor(new.X[:, 0], dtype=torch.float32)
    with torch.no_grad():
        visited, own = rollout(model, scenario.system, x0, torch.as_tensor(new.params).float(), T)
    for i in range(len(new)):
        k = int(np.argmax(new.labelled[i]))
        assert new.labelled[i, k:].all() and not new.labelled[i, :k].any() and k >= 1
        # the prefix is the learner's own: its states and controls, not the solver's
        np.testing.assert_allclose(new.X[i, : k + 1], visited[i, : k + 1].numpy(), atol=1e-4)
        np.testing.assert_allclose(new.U[i, :k], own[i, :k].numpy(), atol=1e-5)


@dataclass(frozen=True)
class Anywhere(Hover):
    """Hover whose specification every trajectory in a wide box satisfies."""

    def spec(self, params):
        return parse("G[0,12] room", predicates={"room": Box((-1e3, -1e3), (1e3, 1e3))})


@dataclass(frozen=True)
class _Plan:
    controls: np.ndarray


class KeepsTheWarmStart:
    """A stand-in for the shrinking-horizon solver: the completion is the warm start."""

    def __init__(self, scenario, seconds):
        pass

    def solve(self, X, U, params, warm):
        return _Plan(np.asarray(warm))


def test_dagger_flies_a_mode_conditioned_learner_in_each_demonstrations_mode(monkeypatch):
    import stlsynth.trajopt.shrinking

    monkeypatch.setattr(stlsynth.trajopt.shrinking, "ShrinkingHorizon", KeepsTheWarmStart)
    scenario, T = Anywhere(), Anywhere().horizon
    options = ControllerOptions(hidden=8, seed=2)
    arguments = rnn_arguments(scenario.system, options, 3)
    model = ModeConditionedController(n_modes=2, forced_mode=0, **arguments)
    x0 = np.random.default_rng(1).uniform(-0.5, 0.5, (6, 4))
    demos = Demonstrations.of(
        np.zeros((6, 1, 3)), np.repeat(x0[:, None], T + 1, 1), np.zeros((6, T, 2)), [0, 1] * 3
    )
    imitation = ImitationOptions(weight=1.0, dagger_rounds=1, dagger_solves=6)
    new, solves = relabel(model, scenario, demos, imitation, np.random.default_rng(0))
    assert solves == 6 and len(new) == 6 and sorted(new.modes.tolist()) == [0, 0, 0, 1, 1, 1]
    for i in range(6):
        start = torch.as_tensor(new.X[i : i + 1, 0]).float()
        flights = [
            rollout(model.with_mode(m), scenario.system, start, torch.zeros(1, 1, 3), T)[0]
            for m in (0, 1)
        ]
        own, other = flights[new.modes[i]], flights[1 - new.modes[i]]
        np.testing.assert_allclose(new.X[i], own[0].detach().numpy(), atol=1e-4)
        assert np.abs(new.X[i] - other[0].detach().numpy()).max() > 1e-3


def test_demonstrations_of_mismatched_modes_are_refused():
    with pytest.raises(ValueError, match="modes"):
        Demonstrations.of(np.zeros((2, 1, 3)), np.zeros((2, 4, 4)), np.zeros((2, 3, 2)), [0])


def test_a_resumed_training_refuses_gathered_demonstrations_without_their_modes(
    monkeypatch, tmp_path
):
    import stlsynth.trajopt.shrinking
    from stlsynth.io import load_npz, save_npz

    monkeypatch.setattr(stlsynth.trajopt.shrinking, "ShrinkingHorizon", KeepsTheWarmStart)
    scenario, T = Anywhere(), Anywhere().horizon
    imitation = ImitationOptions(weight=1.0, pretrain_passes=2, dagger_rounds=1, dagger_solves=2)
    options = ControllerOptions(epochs=1, batch_size=4, hidden=4, imitation=imitation)
    x0 = np.random.default_rng(3).uniform(-0.5, 0.5, (4, 4))
    demos = Demonstrations.of(
        np.zeros((4, 1, 3)), np.repeat(x0[:, None], T + 1, 1), np.zeros((4, T, 2))
    )
    ckpt = tmp_path / "c.safetensors"

    def fit():
        model = RNNController.for_system(scenario.system, options, 3)
        args = (model, scenario, x0, demos.params, options)
        fit_controller(*args, checkpoint=ckpt, config_hash="k", demonstrations=demos)

    fit()
    side = tmp_path / "c.safetensors.demos.npz"
    assert len(load_npz(side)["modes"]) == 4 + 2  # the demonstrations and 2 relabelled
    fit()  # resumes from the finished checkpoint, reading the same file
    save_npz(side, {k: v for k, v in load_npz(side).items() if k != "modes"})
    with pytest.raises(StlsynthError, match=r"demonstrations of the checkpoint beside it are"):
        fit()
