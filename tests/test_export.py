"""ONNX export: the exported policy gives torch's controls, step by step, on 1 000 random
instances over the whole horizon (onnxruntime), keeps the classifier's first choice, and
carries its metadata; what cannot be exported is refused in one line."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlsynth.errors import StlsynthError
from stlsynth.models import (
    ClassifierSwitch,
    DeepSetsClassifier,
    RNNController,
    Robustness,
    SimulateSelect,
    SinglePolicy,
    rollout,
)
from stlsynth.options import ControllerOptions
from stlsynth.scenarios import build_scenario, make_scenario

ort = pytest.importorskip("onnxruntime")
export = pytest.importorskip("stlsynth.export")

SCENARIO = make_scenario("reach_via_transit")


def _instances(n, seed):
    inst = SCENARIO.sample(n, np.random.default_rng(seed))
    return torch.as_tensor(inst.x0, dtype=torch.float32), torch.as_tensor(
        inst.params, dtype=torch.float32
    )


def _controller(seed, cell, x0, params):
    options = ControllerOptions(seed=seed, hidden=12, cell=cell)
    controller = RNNController.for_system(SCENARIO.system, options, params.shape[2])
    controller.fit_normalization(x0, params)
    return controller.eval()


@pytest.fixture(scope="module")
def switch(tmp_path_factory):
    """A classifier over an LSTM, a GRU and a plain RNN controller (untrained: the
    arithmetic, not the training, is under test), exported."""
    x0, params = _instances(200, 0)
    controllers = [
        _controller(k, cell, x0, params) for k, cell in enumerate(["lstm", "gru", "rnn"])
    ]
    torch.manual_seed(0)
    classifier = DeepSetsClassifier(SCENARIO.system.n_x, 3, params.shape[2], hidden_a=(16,))
    classifier.fit_normalization(x0, params)
    policy = ClassifierSwitch(classifier.eval(), controllers)
    path = tmp_path_factory.mktemp("export") / "policy.onnx"
    meta = {"spec": SCENARIO.spec_text(), "horizon": SCENARIO.horizon}
    export.to_onnx(policy, path, n_x=SCENARIO.system.n_x, n_param=3, metadata=meta)
    return policy, path


def _onnx_controls(path, X, params):
    """Controls (B, T, n_u) of the ONNX model fed the states ``X`` (B, T+1, n_x)."""
    session = ort.InferenceSession(str(path))
    size = int(export.read_metadata(path)["state_size"])
    state = np.zeros((len(X), size), np.float32)
    controls = []
    for k in range(X.shape[1] - 1):
        feed = {"x": X[:, k].numpy(), "environment": params.numpy(), "state": state}
        u, state = session.run(None, feed)
        controls.append(u)
    return np.stack(controls, 1)


def test_exported_switch_gives_torchs_controls_on_1000_instances_over_the_horizon(switch):
    policy, path = switch
    x0, params = _instances(1000, 1)
    with torch.no_grad():
        X, U = rollout(policy, SCENARIO.system, x0, params, SCENARIO.horizon)
    assert len(set(policy.choose(x0, params).tolist())) == 3  # every controller is used
    clear = _clear_choices(policy, x0, params)
    assert clear.mean() > 0.99
    controls = _onnx_controls(path, X, params)
    np.testing.assert_allclose(controls[clear], U.numpy()[clear], rtol=0, atol=1e-5)


def _clear_choices(policy, x0, params):
    """Instances whose top two logits differ by more than rounding (a tie may go either
    way in onnxruntime and in torch)."""
    with torch.no_grad():
        top = policy.classifier(x0, params).topk(2, -1).values
    return (top[:, 0] - top[:, 1]).numpy() > 1e-4


def test_exported_model_runs_closed_loop_like_the_rollout(switch):
    policy, path = switch
    x0, params = _instances(100, 2)
    with torch.no_grad():
        X, _ = rollout(policy, SCENARIO.system, x0, params, SCENARIO.horizon)
    session = ort.InferenceSession(str(path))
    state = np.zeros((100, int(export.read_metadata(path)["state_size"])), np.float32)
    x = x0
    for _ in range(SCENARIO.horizon):
        feed = {"x": x.numpy(), "environment": params.numpy(), "state": state}
        u, state = session.run(None, feed)
        with torch.no_grad():
            x = SCENARIO.system.step(x, torch.as_tensor(u))
    np.testing.assert_allclose(x.numpy(), X[:, -1].numpy(), rtol=0, atol=1e-3)


def test_the_first_step_choice_is_kept_whatever_the_environment_says_later(switch):
    policy, path = switch
    x0, params = _instances(300, 3)
    session = ort.InferenceSession(str(path))
    state = np.zeros((300, int(export.read_metadata(path)["state_size"])), np.float32)
    _, state = session.run(None, {"x": x0.numpy(), "environment": params.numpy(), "state": state})
    chosen = state[:, 1:4].argmax(1)
    clear = _clear_choices(policy, x0, params)
    np.testing.assert_array_equal(chosen[clear], policy.choose(x0, params).numpy()[clear])
    assert clear.mean() > 0.9
    assert set(np.unique(state[:, 1:4])) <= {0.0, 1.0} and (state[:, 1:4].sum(1) == 1).all()
    other = params[torch.randperm(300)]
    _, later = session.run(None, {"x": x0.numpy(), "environment": other.numpy(), "state": state})
    np.testing.assert_array_equal(later[:, :4], state[:, :4])


def test_exported_controls_do_not_depend_on_the_order_of_the_obstacles(switch):
    _, path = switch
    x0, params = _instances(200, 4)
    session = ort.InferenceSession(str(path))
    state = np.zeros((200, int(export.read_metadata(path)["state_size"])), np.float32)
    u, _ = session.run(None, {"x": x0.numpy(), "environment": params.numpy(), "state": state})
    flipped = params.flip(1).numpy()
    v, _ = session.run(None, {"x": x0.numpy(), "environment": flipped, "state": state})
    np.testing.assert_allclose(u, v, rtol=0, atol=1e-5)


def test_metadata_holds_what_a_deployment_needs(switch):
    from stlsynth import __version__

    meta = export.read_metadata(switch[1])
    assert meta["spec"] == SCENARIO.spec_text() and meta["horizon"] == str(SCENARIO.horizon)
    assert meta["stlsynth_version"] == __version__ and meta["n_controllers"] == "3"
    states = 12 * 2 + 12 + 12  # LSTM (h, c), GRU h, RNN h
    assert int(meta["state_size"]) == 1 + 3 + states


def test_a_single_policy_exports_and_a_simulate_select_is_refused(tmp_path):
    x0, params = _instances(64, 5)
    controller = _controller(7, "lstm", x0, params)
    path = export.to_onnx(SinglePolicy(controller), tmp_path / "single.onnx", n_x=5, n_param=3)
    with torch.no_grad():
        X, U = rollout(SinglePolicy(controller), SCENARIO.system, x0, params, SCENARIO.horizon)
    np.testing.assert_allclose(_onnx_controls(path, X, params), U.numpy(), rtol=0, atol=1e-5)
    select = SimulateSelect([controller, controller], Robustness())
    with pytest.raises(TypeError, match="a SimulateSelect cannot be exported"):
        export.to_onnx(select, tmp_path / "x.onnx", n_x=5, n_param=3)
    assert not (tmp_path / "x.onnx").exists()


@pytest.mark.parametrize("content", [b"", b"not onnx at all", b"\x08\x07" * 10])
def test_reading_a_file_that_is_not_an_exported_policy_is_one_line(tmp_path, content):
    path = tmp_path / "bad.onnx"
    path.write_bytes(content)
    with pytest.raises(StlsynthError, match=r"bad\.onnx") as info:
        export.read_metadata(path)
    assert "\n" not in str(info.value)


def test_a_policy_over_several_object_sets_exports_with_torchs_controls(tmp_path):
    from stlsynth.builtin_configs import config_path
    from stlsynth.config import load_config

    scenario = build_scenario(load_config(config_path("stlpy_random_multitarget")).scenario)
    env = scenario.environment()
    inst = scenario.sample(300, np.random.default_rng(2))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    params = torch.as_tensor(inst.params, dtype=torch.float32)
    controllers = []
    for seed, pooling in enumerate(("sum", "rows")):  # its sets summed, and read in order
        options = ControllerOptions(seed=seed, hidden=8, pooling=pooling)
        c = RNNController.for_system(scenario.system, options, env)
        c.fit_normalization(x0, params)
        controllers.append(c.eval())
    torch.manual_seed(1)
    described = env.describe()
    classifier = DeepSetsClassifier(4, 2, hidden_a=(8,), environment=described)
    classifier.fit_normalization(x0, params)
    policy = ClassifierSwitch(classifier.eval(), controllers)
    path = export.to_onnx(policy, tmp_path / "p.onnx", n_x=4, n_param=4, n_rows=env.n_rows)
    with torch.no_grad():
        X, U = rollout(policy, scenario.system, x0, params, scenario.horizon)
    np.testing.assert_allclose(_onnx_controls(path, X, params), U.numpy(), rtol=0, atol=1e-5)


def test_a_changed_file_and_a_file_for_another_scenario_are_refused(switch, tmp_path):
    import onnx

    from stlsynth.runtime import OnnxRuntime

    model = onnx.load(str(switch[1]))
    init = model.graph.initializer[0]
    values = onnx.numpy_helper.to_array(init).copy()
    values.flat[0] += 1.0
    init.CopyFrom(onnx.numpy_helper.from_array(values, init.name))
    changed = tmp_path / "changed.onnx"
    changed.write_bytes(model.SerializeToString())
    with pytest.raises(StlsynthError, match="does not match the digest") as info:
        export.read_metadata(changed)
    assert "\n" not in str(info.value)
    other = make_scenario("reach_via_transit", horizon=20)
    params = SCENARIO.sample(1, np.random.default_rng(0)).params[0]
    with pytest.raises(StlsynthError, match=r"another scenario \(spec"):
        OnnxRuntime(switch[1], other, params)


def test_the_readme_control_loop_runs_an_exported_policy_as_the_rollout_does(switch):
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## A controller in a control loop") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    policy, path = switch
    x0, params = _instances(1, 9)
    system = SCENARIO.system
    controls = []

    def plant_step(x, u):
        controls.append(u[0])
        with torch.no_grad():
            return system.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()

    scope = {"obstacles": params[0].numpy(), "x0": x0[0].numpy(), "plant_step": plant_step}
    exec(code.replace("runs/quick/refined.onnx", str(path)), scope)
    with torch.no_grad():
        _, U = rollout(policy, system, x0, params, SCENARIO.horizon)
    np.testing.assert_allclose(np.stack(controls), U[0].numpy(), rtol=0, atol=1e-5)
