"""The Controller contract: every registered controller kind goes through the same checks
(build, train, save, load, roll out, differentiate), and a controller defined here, outside
the package, is trained, saved, loaded and evaluated through the public API alone."""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from torch import nn

from stlsynth import evaluate
from stlsynth.checkpoints import load_module, save_module
from stlsynth.data import Instances
from stlsynth.models import (
    KINDS,
    Controller,
    DeepSetsClassifier,
    Model,
    Normalizer,
    RNNController,
    Robustness,
    SimulateSelect,
    SinglePolicy,
    rollout,
)
from stlsynth.options import ControllerOptions
from stlsynth.stl import Box, Smooth, parse, robustness
from stlsynth.systems import DoubleIntegrator
from stlsynth.training import fit_controller


class LastKStates(Controller):
    """``u = bounded MLP(x_k, x_{k-1}, ..., x_{k-K+1})``: its recurrent state is the buffer
    of the last ``k`` states (the initial state repeated before the start)."""

    def __init__(self, n_x, n_u, u_min, u_max, k=3, hidden=16):
        super().__init__()
        self.n_x, self.n_u, self.k, self.hidden = n_x, n_u, k, hidden
        self.register_buffer("u_min", torch.as_tensor(u_min, dtype=torch.float32))
        self.register_buffer("u_max", torch.as_tensor(u_max, dtype=torch.float32))
        self.norm = Normalizer(n_x)
        self.net = nn.Sequential(nn.Linear(k * n_x, hidden), nn.Tanh(), nn.Linear(hidden, n_u))

    @classmethod
    def for_system(cls, system, options, environment):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            return cls(system.n_x, system.n_u, system.u_min, system.u_max, hidden=options.hidden)

    def fit_normalization(self, x0, params):
        self.norm.fit(x0)

    def initial_state(self, x0, params):
        return (x0[:, None, :].repeat(1, self.k, 1),)

    def step(self, x, params, state):
        buffer = torch.cat([state[0][:, 1:], x[:, None, :]], 1)  # (B, k, n_x)
        lo, hi = self.u_min.to(x), self.u_max.to(x)
        u = (hi - lo) / 2 * torch.tanh(self.net(self.norm(buffer).flatten(1))) + (hi + lo) / 2
        return u, (buffer,)

    def architecture(self):
        return {
            "kind": self.kind,
            "n_x": self.n_x,
            "n_u": self.n_u,
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "k": self.k,
            "hidden": self.hidden,
        }


class LastKStatesV2(LastKStates, kind="LastKStates.v2"):
    """A subclass of a concrete controller is a kind of its own (here under another name)."""


CONTROLLER_KINDS = sorted(name for name, cls in KINDS.items() if issubclass(cls, Controller))


@dataclass(frozen=True)
class ReachBox:
    """A double integrator that must reach a box within 10 steps (a test scenario)."""

    system: DoubleIntegrator = field(default_factory=lambda: DoubleIntegrator(2, bound=0.5))
    horizon: int = 10
    gamma: float = 0.01
    goal_center: tuple[float, float] = (3.5, 3.5)

    def spec(self, params):
        return parse("F[0,10] goal", predicates={"goal": Box((3.0, 3.0), (4.0, 4.0))})

    def control_cost(self, u, eps=0.0):
        return torch.sqrt((u * u).sum(-1) + eps).sum(-1)

    def distance_cost(self, X):
        goal = torch.as_tensor(self.goal_center, dtype=X.dtype)
        return (X[:, 1:, :2] - goal).norm(dim=-1).sum(-1)

    def sample(self, n, seed):
        rng = np.random.default_rng(seed)
        x0 = np.concatenate([rng.uniform(-1, 1, (n, 2)), np.zeros((n, 2))], 1)
        return x0, np.zeros((n, 1, 3))  # one dummy obstacle, far from everything


def test_every_controller_kind_is_listed():
    assert {"RNNController", "LastKStates", "LastKStates.v2"} <= set(CONTROLLER_KINDS)
    assert "DeepSetsClassifier" in KINDS and "DeepSetsClassifier" not in CONTROLLER_KINDS


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_controller_contract(kind, tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    opts = ControllerOptions(epochs=1, batch_size=4, hidden=6, seed=0)
    # Build: for_system gives the kind, and its architecture survives JSON.
    model = KINDS[kind].for_system(sc.system, opts, params.shape[2])
    assert isinstance(model, Controller) and model.kind == kind
    arch = json.loads(json.dumps(model.architecture()))
    assert arch["kind"] == kind
    rebuilt = Model.from_architecture(arch)
    assert type(rebuilt) is type(model) and rebuilt.architecture() == model.architecture()
    # Fit one epoch, with a checkpoint: the weights move.
    before = copy.deepcopy(model.state_dict())
    ckpt = tmp_path / "c.safetensors"
    trained, log = fit_controller(model, sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
    assert trained is model and len(log.epochs) == 1 and np.isfinite(log.epochs[0].loss)
    assert any(not torch.equal(before[k], v) for k, v in trained.state_dict().items())
    # Save and load: the same kind, and the same rollout to the bit.
    loaded, meta, _ = load_module(ckpt, kind=Controller)
    assert type(loaded) is type(model) and meta["epoch"] == 1
    X, U = rollout(trained, sc.system, x0, params, sc.horizon)
    X2, U2 = rollout(loaded, sc.system, x0, params, sc.horizon)
    assert torch.equal(X, X2) and torch.equal(U, U2)
    # Rollout shapes, and the same run through SinglePolicy.
    assert X.shape == (8, sc.horizon + 1, 4) and U.shape == (8, sc.horizon, 2)
    torch.testing.assert_close(X[:, 0], torch.as_tensor(x0, dtype=torch.float32))
    assert torch.equal(rollout(SinglePolicy(trained), sc.system, x0, params, sc.horizon)[0], X)
    # Gradients of the training loss: finite everywhere, non-zero in every weight tensor.
    trained.zero_grad()
    rho = robustness(sc.spec(None), X, Smooth(5.0))
    (-rho.mean() + sc.gamma * sc.control_cost(U, 1e-4).mean()).backward()
    for name, w in trained.named_parameters():
        assert w.grad is not None and torch.isfinite(w.grad).all(), name
        assert w.grad.abs().sum() > 0, name


def test_the_registry_refuses_a_second_class_of_the_same_kind():
    already = r"'LastKStates' is already registered by \S*test_controller_contract\.LastKStates:"
    with pytest.raises(ValueError, match=already):

        class LastKStates(Controller):  # the name of the class above, again
            pass

    class Base(Controller, abstract=True):  # an intermediate base registers nothing
        pass

    assert KINDS["LastKStates"].__module__ == __name__ and Base not in KINDS.values()
    with pytest.raises(ValueError, match="unknown kind of model 'Nope'"):
        Model.from_architecture({"kind": "Nope"})
    with pytest.raises(ValueError, match="a DeepSetsClassifier is not a Controller"):
        Controller.from_architecture(DeepSetsClassifier(3, 2).architecture())


def _train_last_k(sc: ReachBox, tmp_path) -> tuple[LastKStates, float]:
    """A LastKStates trained on the reach task, saved and loaded; its score before training."""
    x0, params = sc.sample(128, 0)
    opts = ControllerOptions(epochs=6, batch_size=16, lr=1e-2, hidden=16, seed=0)
    model = LastKStates.for_system(sc.system, opts, params.shape[2])
    model.fit_normalization(torch.as_tensor(x0).float(), torch.as_tensor(params).float())
    with torch.no_grad():
        X0, _ = rollout(model, sc.system, x0, params, sc.horizon)
        before = (robustness(sc.spec(None), X0) > 0).float().mean().item()
    trained, log = fit_controller(model, sc, x0, params, opts)
    assert log.epochs[-1].satisfied > before + 0.3, (before, log.epochs[-1].satisfied)
    save_module(tmp_path / "last-k.safetensors", trained, {"epoch": opts.epochs})
    loaded, meta, _ = load_module(tmp_path / "last-k.safetensors", kind=LastKStates)
    assert meta == {"epoch": 6} and loaded.architecture() == trained.architecture()
    for a, b in zip(trained.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    return loaded, before


def test_a_controller_defined_outside_the_package_trains_saves_loads_and_evaluates(tmp_path):
    sc = ReachBox()
    last_k, before = _train_last_k(sc, tmp_path)
    rnn = RNNController.for_system(sc.system, ControllerOptions(hidden=4), 3)  # untrained
    x0, params = sc.sample(64, 1)
    test = Instances(x0, params, np.arange(64))
    policies = {
        "last_k": SinglePolicy(last_k),
        "rnn": SinglePolicy(rnn),
        "select": SimulateSelect([rnn, last_k], Robustness()),
    }
    runs = {name: evaluate.evaluate_policy(sc, p, test) for name, p in policies.items()}
    metrics = evaluate.compare(runs, sc.gamma)
    assert metrics["last_k"].accuracy > before + 0.3
    # Simulate-select keeps, per instance, the more robust of the two runs.
    best = np.maximum(runs["rnn"].robustness, runs["last_k"].robustness)
    np.testing.assert_array_equal(runs["select"].robustness, best)
    assert metrics["select"].accuracy == np.mean(best > 0)
    assert (runs["last_k"].cluster == -1).all()  # no classifier chose a cluster
