"""The mode-conditioned controller: with one mode it is a plain controller (shapes, bounds,
rollout, model file); the mode changes its controls; a forced mode overrides the classifier
it holds; its training leaves the classifier as it was; it steps through the export's packed
state and ONNX, a simulate-select over its modes, and the imitation loss, in the
classifier's modes or in given ones."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from stlsynth.checkpoints import load_module, save_module
from stlsynth.export import PolicyStep
from stlsynth.models import (
    ClassifierSwitch,
    Controller,
    DeepSetsClassifier,
    ModeConditionedController,
    RNNController,
    Robustness,
    SimulateSelect,
    SinglePolicy,
    rollout,
)
from stlsynth.options import ControllerOptions
from stlsynth.scenarios import make_scenario
from stlsynth.stl import robustness
from stlsynth.training import fit_controller, imitation_loss

SCENARIO = make_scenario("reach_via_transit")
OPTIONS = ControllerOptions(seed=3, hidden=8, epochs=1, batch_size=8, compile=False)


def _instances(n, seed):
    inst = SCENARIO.sample(n, np.random.default_rng(seed))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    return x0, torch.as_tensor(inst.params, dtype=torch.float32)


def _classifier(n_classes, x0, params, seed=0):
    """An untrained classifier of ``n_classes`` that uses every class on ``x0, params``."""
    torch.manual_seed(seed)
    classifier = DeepSetsClassifier(SCENARIO.system.n_x, n_classes, 3, hidden_a=(16,))
    classifier.fit_normalization(x0, params)
    with torch.no_grad():  # centre the logits on these instances, so every class wins some
        classifier.nn_b[-1].bias -= classifier(x0, params).mean(0)
    return classifier.eval()


def _conditioned(classifier, x0, params):
    env = SCENARIO.environment()
    model = ModeConditionedController.conditioned_on(classifier, SCENARIO.system, OPTIONS, env)
    model.fit_normalization(x0, params)
    return model


def test_with_one_mode_it_is_a_plain_controller_in_shapes_bounds_and_model_file(tmp_path):
    x0, params = _instances(32, 0)
    env = SCENARIO.environment()
    model = ModeConditionedController.for_system(SCENARIO.system, OPTIONS, env)
    plain = RNNController.for_system(SCENARIO.system, OPTIONS, env)
    for m in (model, plain):
        m.fit_normalization(x0, params)
    assert model.n_modes == 1 and model.classifier is None and model.forced_mode is None
    state, plain_state = model.initial_state(x0, params), plain.initial_state(x0, params)
    assert [s.shape for s in state[:-1]] == [s.shape for s in plain_state]
    assert state[-1].shape == (32, model.embed_dim)
    assert torch.equal(state[-1], model.embedding.weight[[0] * 32])  # the one mode, everywhere
    far = x0 * 1e3  # inputs far outside the training range saturate, never pass the bounds
    u, _ = model.step(far, params, model.initial_state(far, params))
    assert u.shape == plain.step(far, params, plain_state)[0].shape == (32, SCENARIO.system.n_u)
    lo, hi = (
        torch.as_tensor(b, dtype=u.dtype) for b in (SCENARIO.system.u_min, SCENARIO.system.u_max)
    )
    assert ((u >= lo) & (u <= hi)).all()
    X, U = rollout(model, SCENARIO.system, x0, params, SCENARIO.horizon)
    assert X.shape == (32, SCENARIO.horizon + 1, SCENARIO.system.n_x)
    assert U.shape == (32, SCENARIO.horizon, SCENARIO.system.n_u)
    save_module(tmp_path / "c.safetensors", model, {"epoch": 0})
    loaded = load_module(tmp_path / "c.safetensors", kind=Controller)[0]
    assert type(loaded) is ModeConditionedController
    assert loaded.architecture() == model.architecture()
    X2, U2 = rollout(loaded, SCENARIO.system, x0, params, SCENARIO.horizon)
    assert torch.equal(X, X2) and torch.equal(U, U2)


def test_the_mode_changes_the_controls_and_only_the_mode_does():
    x0, params = _instances(16, 1)
    env = SCENARIO.environment()
    args = {
        "n_x": SCENARIO.system.n_x,
        "n_u": SCENARIO.system.n_u,
        "u_min": SCENARIO.system.u_min,
        "u_max": SCENARIO.system.u_max,
        "hidden": 8,
        "environment": env.describe(),
        "n_modes": 2,
    }
    first = ModeConditionedController(**args, forced_mode=0)
    first.fit_normalization(x0, params)
    second = first.with_mode(1)
    assert second.forced_mode == 1 and first.forced_mode == 0  # a copy, the original unchanged
    U0 = rollout(first, SCENARIO.system, x0, params, SCENARIO.horizon)[1]
    U1 = rollout(second, SCENARIO.system, x0, params, SCENARIO.horizon)[1]
    assert not torch.allclose(U0[:, 0], U1[:, 0])  # every instance's first control differs
    assert (U0[:, 0] - U1[:, 0]).abs().sum(-1).min() > 0
    same = copy.deepcopy(second)
    with torch.no_grad():
        same.embedding.weight[1] = first.embedding.weight[0]  # mode 1 embedded as mode 0
    assert torch.equal(rollout(same, SCENARIO.system, x0, params, SCENARIO.horizon)[1], U0)


def test_the_classifier_picks_the_mode_and_a_forced_mode_overrides_it():
    x0, params = _instances(64, 2)
    classifier = _classifier(3, x0, params)
    model = _conditioned(classifier, x0, params)
    picked = classifier.predict(x0, params)
    assert set(picked.tolist()) == {0, 1, 2}
    assert torch.equal(model.mode(x0, params), picked)
    U = rollout(model, SCENARIO.system, x0, params, SCENARIO.horizon)[1]
    forced = [model.with_mode(m) for m in range(3)]
    for m, f in enumerate(forced):
        assert torch.equal(f.mode(x0, params), torch.full((64,), m))
        Uf = rollout(f, SCENARIO.system, x0, params, SCENARIO.horizon)[1]
        assert torch.equal(Uf[picked == m], U[picked == m])
        assert not torch.allclose(Uf[picked != m], U[picked != m])
    # A classifier switch over the forced copies is the conditioned controller itself.
    switch = ClassifierSwitch(classifier, forced)
    assert torch.equal(rollout(switch, SCENARIO.system, x0, params, SCENARIO.horizon)[1], U)


def test_a_simulate_select_over_the_modes_keeps_each_instances_most_robust_mode():
    x0, params = _instances(32, 3)
    model = _conditioned(_classifier(2, x0, params), x0, params)
    forced = [model.with_mode(m) for m in range(2)]
    spec = SCENARIO.spec(params)
    with torch.no_grad():
        X, _ = rollout(
            SimulateSelect(forced, Robustness()),
            SCENARIO.system,
            x0,
            params,
            SCENARIO.horizon,
            spec,
        )
        each = [
            robustness(spec, rollout(f, SCENARIO.system, x0, params, SCENARIO.horizon)[0])
            for f in forced
        ]
    torch.testing.assert_close(robustness(spec, X), torch.maximum(*each))


def test_training_moves_the_controller_and_leaves_its_classifier_frozen(tmp_path):
    x0, params = _instances(16, 4)
    classifier = _classifier(2, x0, params)
    model = _conditioned(classifier, x0, params)
    assert all(not p.requires_grad for p in model.classifier.parameters())
    before = copy.deepcopy(model.state_dict())
    ckpt = tmp_path / "conditioned.safetensors"
    fit_controller(model, SCENARIO, x0.numpy(), params.numpy(), OPTIONS, checkpoint=ckpt)
    for key, value in model.named_parameters():
        moved = not torch.equal(before[key], value)
        assert moved != key.startswith("classifier."), key  # the classifier alone stays
    assert model.classifier.state_dict().keys() == classifier.state_dict().keys()
    for key, value in classifier.state_dict().items():
        assert torch.equal(model.classifier.state_dict()[key], value)
    loaded = load_module(ckpt, kind=Controller)[0]
    assert all(not p.requires_grad for p in loaded.classifier.parameters())
    assert torch.equal(loaded.mode(x0, params), classifier.predict(x0, params))
    U = rollout(model, SCENARIO.system, x0, params, SCENARIO.horizon)[1]
    assert torch.equal(rollout(loaded, SCENARIO.system, x0, params, SCENARIO.horizon)[1], U)


def test_the_imitation_loss_reaches_the_embedding_of_each_instances_mode():
    x0, params = _instances(16, 5)
    model = _conditioned(_classifier(2, x0, params), x0, params)
    X, U = rollout(model.with_mode(0), SCENARIO.system, x0, params, SCENARIO.horizon)
    X, U = X.detach(), U.detach() + 0.1
    labelled = torch.ones(U.shape[:2], dtype=torch.bool)
    imitation_loss(model, params, X, U, labelled).backward()
    grad = model.embedding.weight.grad
    used = model.mode(x0, params).unique()
    assert len(used) == 2 and (grad[used].abs().sum(-1) > 0).all()


def test_imitation_in_given_modes_reaches_their_embedding_rows_alone():
    x0, params = _instances(16, 5)
    model = _conditioned(_classifier(3, x0, params), x0, params)
    assert len(model.mode(x0, params).unique()) == 3  # the classifier would use every row
    X, U = rollout(model.with_mode(1), SCENARIO.system, x0, params, SCENARIO.horizon)
    X, U = X.detach(), U.detach() + 0.1
    labelled = torch.ones(U.shape[:2], dtype=torch.bool)
    modes = torch.tensor([1, 2] * 8)
    imitation_loss(model, params, X, U, labelled, modes).backward()
    used = model.embedding.weight.grad.abs().sum(-1) > 0
    assert used.tolist() == [False, True, True]


def test_the_initial_state_in_given_modes_holds_their_embedding_rows():
    x0, params = _instances(16, 7)
    model = _conditioned(_classifier(3, x0, params), x0, params)
    modes = torch.tensor([2, 0, 1, 1] * 4)
    *recurrent, code = model.initial_state_in(modes, x0)
    assert torch.equal(code, model.embedding.weight[modes])
    assert all(torch.equal(h, torch.zeros(16, model.hidden)) for h in recurrent)
    forced = model.with_mode(2).initial_state(x0, params)
    assert torch.equal(forced[-1], model.embedding.weight[[2] * 16])


def test_the_exported_step_carries_the_mode_in_its_packed_state():
    x0, params = _instances(8, 6)
    model = _conditioned(_classifier(2, x0, params), x0, params).eval()
    policy = SinglePolicy(model)
    with torch.no_grad():
        X, U = rollout(policy, SCENARIO.system, x0, params, SCENARIO.horizon)
        step = PolicyStep(policy, SCENARIO.system.n_x, 3)
        state = step.initial_state(8)
        for k in range(SCENARIO.horizon):
            u, state = step(X[:, k], params, state)
            torch.testing.assert_close(u, U[:, k])


def test_an_exported_conditioned_controller_gives_torchs_controls_in_every_mode(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    from stlsynth.export import read_metadata, to_onnx

    x0, params = _instances(64, 8)
    model = _conditioned(_classifier(3, x0, params), x0, params).eval()
    assert set(model.mode(x0, params).tolist()) == {0, 1, 2}
    path = to_onnx(SinglePolicy(model), tmp_path / "conditioned.onnx", n_x=5, n_param=3)
    with torch.no_grad():
        X, U = rollout(model, SCENARIO.system, x0, params, SCENARIO.horizon)
    session = ort.InferenceSession(str(path))
    state = np.zeros((64, int(read_metadata(path)["state_size"])), np.float32)
    for k in range(SCENARIO.horizon):
        feed = {"x": X[:, k].numpy(), "environment": params.numpy(), "state": state}
        u, state = session.run(None, feed)
        np.testing.assert_allclose(u, U[:, k].numpy(), rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_modes": 3}, "a classifier of 2 classes and n_x = 5 for a controller of 3 modes"),
        ({"forced_mode": 2}, r"mode must be an integer in \[0, 2\), got 2"),
        ({"classifier": None}, "of 2 modes needs a classifier or a forced_mode"),
        ({"n_modes": 0, "classifier": None}, "n_modes must be an integer >= 1, got 0"),
    ],
)
def test_bad_arguments_are_one_line_value_errors(change, message):
    x0, params = _instances(8, 7)
    model = _conditioned(_classifier(2, x0, params), x0, params)
    args = {k: v for k, v in model.architecture().items() if k != "kind"}
    with pytest.raises(ValueError, match=message):
        ModeConditionedController(**{**args, **change})
    with pytest.raises(ValueError, match=r"mode must be an integer in \[0, 2\), got -1"):
        model.with_mode(-1)
    with pytest.raises(TypeError, match="conditioned_on takes a DeepSetsClassifier"):
        ModeConditionedController.conditioned_on(model, SCENARIO.system, OPTIONS, 3)
