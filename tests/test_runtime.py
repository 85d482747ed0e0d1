"""The step-by-step runtime: the batched rollout's controls, a monitor that ends at the
rollout's robustness, and a backup that on an exact model never ends worse than the
policy alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlsynth.errors import SignalError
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
from stlsynth.runtime import SOLVER, Backup, Runtime
from stlsynth.scenarios import make_scenario
from stlsynth.stl import robustness

SCENARIO = make_scenario("reach_via_transit")
N = 24


@pytest.fixture(scope="module")
def instances():
    inst = SCENARIO.sample(N, np.random.default_rng(11))
    return torch.as_tensor(inst.x0, dtype=torch.float32), torch.as_tensor(
        inst.params, dtype=torch.float32
    )


@pytest.fixture(scope="module")
def policies(instances):
    x0, params = instances
    controllers = []
    for seed in range(3):
        c = RNNController.for_system(SCENARIO.system, ControllerOptions(seed=seed, hidden=8), 3)
        c.fit_normalization(x0, params)
        controllers.append(c.eval())
    torch.manual_seed(0)
    classifier = DeepSetsClassifier(5, 3, 3, hidden_a=(8,), hidden_b=(8,))
    classifier.fit_normalization(x0, params)
    return {
        "single": SinglePolicy(controllers[0]),
        "switch": ClassifierSwitch(classifier.eval(), controllers),
        "select": SimulateSelect(controllers, Robustness()),
    }


def _fly(runtime, x0):
    """Run ``runtime`` on the exact model from ``x0``: states (T+1, n_x), controls."""
    x, xs, us = x0[None], [x0[None]], []
    for _ in range(SCENARIO.horizon):
        u = torch.as_tensor(runtime.step(x[0].numpy()))[None]
        x = SCENARIO.system.step(x, u)
        xs.append(x)
        us.append(u)
    runtime.finish(x[0].numpy())
    return torch.cat(xs), torch.cat(us)


@pytest.mark.parametrize("name", ["single", "switch", "select"])
def test_the_runtime_gives_the_batched_rollouts_controls_and_its_robustness(
    policies, instances, name
):
    x0, params = instances
    policy = policies[name]
    spec = SCENARIO.spec(params)
    with torch.no_grad():
        X, U = rollout(policy, SCENARIO.system, x0, params, SCENARIO.horizon, spec)
    rho = robustness(spec, X).numpy()
    for i in range(N):
        runtime = Runtime(policy, SCENARIO, params[i].numpy(), x0[i].numpy())
        for k in range(SCENARIO.horizon):
            u = runtime.step(X[i, k].numpy())
            np.testing.assert_allclose(u, U[i, k].numpy(), rtol=0, atol=1e-5)
        runtime.finish(X[i, -1].numpy())
        lo, hi = runtime.monitor.interval()
        assert lo[0] == hi[0] and lo[0] == pytest.approx(rho[i], abs=1e-5)
        assert runtime.switches == []


@pytest.fixture(scope="module")
def solver():
    from stlsynth.trajopt.shrinking import ShrinkingHorizon

    return ShrinkingHorizon(SCENARIO, seconds=0.5)


@pytest.mark.parametrize(("name", "seconds"), [("switch", 0.0), ("switch", 0.5), ("single", 0.5)])
def test_with_a_backup_on_an_exact_model_no_instance_ends_worse_and_switches_are_recorded(
    policies, instances, solver, name, seconds
):
    x0, params = instances
    policy = policies[name]
    gained = 0
    backup = Backup(margin=0.0, solve_seconds=seconds)
    for i in range(N):
        plain, guarded = (
            Runtime(policy, SCENARIO, params[i].numpy(), x0[i].numpy(), backup=b, solver=solver)
            for b in (None, backup)
        )
        _fly(plain, x0[i])
        _fly(guarded, x0[i])
        before, after = plain.monitor.interval()[0][0], guarded.monitor.interval()[0][0]
        assert after >= before - 1e-5
        for switch in guarded.switches:
            assert switch.new_prediction > switch.old_prediction
            assert switch.old_prediction <= 0.0
            assert switch.new == SOLVER or seconds == 0.0 or switch.new >= 0
        if guarded.switches:
            # The last switch's prediction is what the exact model then flies; later
            # solves from the plan replace it only by a more robust one.
            last = guarded.switches[-1].new_prediction
            assert after >= last - 1e-5
            if seconds == 0.0:
                assert after == pytest.approx(last, abs=1e-5)
            gained += after > before + 1e-6
        assert len(guarded.step_seconds) == SCENARIO.horizon
    assert gained > 0


def test_bad_use_is_one_clear_error(policies, instances):
    x0, params = instances
    with pytest.raises(SignalError, match="environment must be"):
        Runtime(policies["single"], SCENARIO, params[0, 0].numpy(), x0[0].numpy())
    runtime = Runtime(policies["single"], SCENARIO, params[0].numpy(), x0[0].numpy())
    with pytest.raises(SignalError, match="after 25 controls, not 0"):
        runtime.finish(x0[0].numpy())
    _fly(runtime, x0[0])
    with pytest.raises(SignalError, match="horizon of 25 steps is over"):
        runtime.step(x0[0].numpy())
    with pytest.raises(TypeError, match="a Runtime runs"):
        Runtime(object(), SCENARIO, params[0].numpy(), x0[0].numpy())


def test_the_exported_policy_runs_step_by_step_as_the_torch_runtime_does(
    policies, instances, tmp_path
):
    pytest.importorskip("onnxruntime")
    from stlsynth.export import to_onnx
    from stlsynth.runtime import OnnxRuntime

    x0, params = instances
    path = to_onnx(policies["switch"], tmp_path / "p.onnx", n_x=5, n_param=3)
    for i in range(4):
        torch_rt = Runtime(policies["switch"], SCENARIO, params[i].numpy(), x0[i].numpy())
        onnx_rt = OnnxRuntime(path, SCENARIO, params[i].numpy())
        x = x0[i].numpy()
        for _ in range(SCENARIO.horizon):
            u = onnx_rt.step(x)
            np.testing.assert_allclose(u, torch_rt.step(x), rtol=0, atol=1e-5)
            x = SCENARIO.system.step(torch.as_tensor(x)[None], torch.as_tensor(u)[None])[0].numpy()
        onnx_rt.finish(x)
        torch_rt.finish(x)
        np.testing.assert_allclose(
            onnx_rt.monitor.interval(), torch_rt.monitor.interval(), atol=1e-5
        )


def test_process_noise_has_its_standard_deviation_and_is_the_same_for_the_same_instance():
    from stlsynth.runtime import ProcessNoise

    noise = ProcessNoise((0.5, 0.0, 2.0), seed=3)
    draws = np.concatenate([noise.draw(i, 25) for i in range(400)])  # 10 000 steps
    np.testing.assert_allclose(draws.std(0), [0.5, 0.0, 2.0], rtol=0.05)
    np.testing.assert_allclose(draws.mean(0), 0.0, atol=0.06)
    np.testing.assert_array_equal(noise.draw(7, 25), noise.draw(7, 25))
    assert not np.array_equal(noise.draw(7, 25), noise.draw(8, 25))
    assert not np.array_equal(noise.draw(7, 25), ProcessNoise((0.5, 0.0, 2.0), seed=4).draw(7, 25))


def test_flying_under_noise_moves_the_states_by_the_noise_and_zero_noise_changes_nothing(
    policies, instances
):
    from stlsynth.data import Instances
    from stlsynth.runtime import ProcessNoise, fly

    x0, params = instances
    inst = Instances(x0[:3].numpy(), params[:3].numpy(), np.arange(3))
    exact = fly(policies["single"], SCENARIO, inst)
    still = fly(policies["single"], SCENARIO, inst, noise=ProcessNoise((0.0,) * 5))
    np.testing.assert_array_equal(exact.X, still.X)
    noisy = fly(policies["single"], SCENARIO, inst, noise=ProcessNoise((0.1,) * 5, seed=1))
    # The first step's disturbance is exactly the noise drawn for it.
    w = np.stack([ProcessNoise((0.1,) * 5, seed=1).draw(i, 25)[0] for i in range(3)])
    np.testing.assert_allclose(noisy.X[:, 1] - exact.X[:, 1], w, atol=1e-6)
    with pytest.raises(SignalError, match=r"noise\.std must have 5 entries"):
        fly(policies["single"], SCENARIO, inst, noise=ProcessNoise((0.1, 0.1)))


def test_the_shrinking_horizon_keeps_the_steps_flown_and_its_plan_is_the_models():
    from stlsynth.trajopt.shrinking import ShrinkingHorizon

    # Time enough to converge on any machine: the checks are IPOPT's constraint tolerance.
    solver = ShrinkingHorizon(SCENARIO, seconds=120.0)
    # Zero controls for 5 steps under a push the model does not know, then the solve from
    # there: its trajectory starts with the states measured (the deviation parameter makes
    # them consistent with the dynamics) and follows the model from the current state.
    inst = SCENARIO.sample(3, np.random.default_rng(5))
    system, T, k = SCENARIO.system, SCENARIO.horizon, 5
    for i in range(3):
        x = torch.as_tensor(inst.x0[i][None])
        states, controls = [x], torch.zeros(k, system.n_u, dtype=torch.float64)
        for j in range(k):
            x = system.step(x, controls[j][None]) + 0.05
            states.append(x)
        measured = torch.cat(states).numpy()
        guess = np.zeros((T - k, system.n_u))
        out = solver.solve(measured, controls.numpy(), inst.params[i], guess)
        assert out.controls.shape == (T - k, system.n_u) and out.states.shape == (T + 1, 5)
        assert np.all(out.controls >= np.asarray(system.u_min) - 1e-12)
        assert np.all(out.controls <= np.asarray(system.u_max) + 1e-12)
        np.testing.assert_allclose(out.states[: k + 1], measured, rtol=0, atol=1e-7)
        rest = [x]
        for u in torch.as_tensor(out.controls):
            rest.append(system.step(rest[-1], u[None]))
        # IPOPT's constraint tolerance, not a bit-equal replay.
        np.testing.assert_allclose(out.states[k:], torch.cat(rest).numpy(), atol=1e-4)


def test_moving_obstacles_drift_at_their_speed_from_their_start_and_keep_their_size():
    from stlsynth.runtime import MovingObstacles

    inst = SCENARIO.sample(3, np.random.default_rng(2))
    moving = MovingObstacles(speed=0.2, start=4, seed=1)
    envs = moving.environments(SCENARIO, inst.params[0], instance=7)
    assert envs.shape == (SCENARIO.horizon + 1, *inst.params[0].shape)
    np.testing.assert_array_equal(envs[:4], np.broadcast_to(inst.params[0], envs[:4].shape))
    steps = np.linalg.norm(np.diff(envs[..., :2], axis=0), axis=-1)  # (T, N_obs)
    np.testing.assert_allclose(steps[3:], 0.2, rtol=1e-9)
    np.testing.assert_allclose(steps[:3], 0.0, atol=0)
    np.testing.assert_array_equal(
        envs[..., 2], np.broadcast_to(inst.params[0][:, 2], envs.shape[:2])
    )
    np.testing.assert_array_equal(envs, moving.environments(SCENARIO, inst.params[0], 7))
    assert not np.array_equal(envs, moving.environments(SCENARIO, inst.params[0], 8))
    with pytest.raises(SignalError, match="names no object set"):
        MovingObstacles(speed=0.1, sets=("walls",)).environments(SCENARIO, inst.params[0], 0)


def test_in_a_moving_world_the_monitor_judges_each_step_by_the_obstacles_then(policies, instances):
    from stlsynth.data import Instances
    from stlsynth.runtime import MovingObstacles, fly, fly_open_loop

    x0, params = instances
    inst = Instances(x0[:4].numpy(), params[:4].numpy(), np.arange(4))
    moving = MovingObstacles(speed=0.3, start=2, seed=3)
    flights = fly(policies["single"], SCENARIO, inst, moving=moving)
    still = fly(policies["single"], SCENARIO, inst)
    replay = fly_open_loop(still.U, SCENARIO, inst)
    np.testing.assert_array_equal(replay.X, still.X)  # the same controls on the same model
    np.testing.assert_allclose(replay.intervals[:, -1], still.intervals[:, -1], atol=1e-9)
    for i in range(4):
        envs = moving.environments(SCENARIO, inst.params[i], i)
        # By hand: avoidance of each obstacle where it is at each step, G !obs_j.
        X = torch.as_tensor(flights.X[i], dtype=torch.float64)
        clearance = min(
            float(torch.linalg.vector_norm(X[t, :2] - torch.as_tensor(envs[t, j, :2])))
            - envs[t, j, 2]
            for t in range(SCENARIO.horizon + 1)
            for j in range(envs.shape[1])
        )
        assert flights.intervals[i, -1, 0] <= clearance + 1e-9
        # The controllers see the obstacles move: the flight differs from the still one.
        assert not np.allclose(flights.U[i, 2:], still.U[i, 2:])


def test_a_bad_state_is_one_clear_error_naming_it(policies, instances):
    x0, params = instances
    runtime = Runtime(policies["single"], SCENARIO, params[0].numpy(), x0[0].numpy())
    with pytest.raises(SignalError, match=r"state x must have shape \(5,\), got \(4,\)"):
        runtime.step(x0[0, :4].numpy())
    bad = x0[0].numpy().copy()
    bad[2] = np.nan
    with pytest.raises(SignalError, match="state x at step 0 has a non-finite entry"):
        runtime.step(bad)
    with pytest.raises(SignalError, match="environment must be"):
        runtime.step(x0[0].numpy(), params[0, :1].numpy())
    assert runtime.steps == 0  # nothing was taken in


def test_the_onnx_runtime_refuses_a_bad_state_naming_it(policies, instances, tmp_path):
    pytest.importorskip("onnxruntime")
    from stlsynth.export import to_onnx
    from stlsynth.runtime import OnnxRuntime

    _, params = instances
    path = to_onnx(policies["switch"], tmp_path / "p.onnx", n_x=5, n_param=3)
    runtime = OnnxRuntime(path, SCENARIO, params[0].numpy())
    with pytest.raises(SignalError, match=r"state x must have shape \(5,\), got \(6,\)"):
        runtime.step(np.zeros(6))
    with pytest.raises(SignalError, match="state x at step 0 has a non-finite entry"):
        runtime.step(np.full(5, np.inf))


def test_actuator_noise_has_its_share_of_the_control_range_and_stays_inside_the_bounds(
    policies, instances
):
    from stlsynth.data import Instances
    from stlsynth.runtime import ControlNoise, fly

    system = SCENARIO.system
    noise = ControlNoise(0.02, seed=4)
    draws = np.concatenate([noise.draw(system, i, 25) for i in range(400)])
    span = np.asarray(system.u_max) - np.asarray(system.u_min)
    np.testing.assert_allclose(draws.std(0), 0.02 * span, rtol=0.05)
    x0, params = instances
    inst = Instances(x0[:3].numpy(), params[:3].numpy(), np.arange(3))
    exact = fly(policies["single"], SCENARIO, inst)
    np.testing.assert_array_equal(
        fly(policies["single"], SCENARIO, inst, control_noise=ControlNoise(0.0)).X, exact.X
    )
    noisy = fly(policies["single"], SCENARIO, inst, control_noise=ControlNoise(0.5, seed=4))
    for i in range(3):
        w = ControlNoise(0.5, seed=4).draw(system, i, 25)[0]
        u = np.clip(noisy.U[i, 0] + w, system.u_min, system.u_max)  # what the plant got
        x1 = system.step(
            torch.as_tensor(inst.x0[i][None]), torch.as_tensor(u[None], dtype=torch.float32)
        )
        np.testing.assert_allclose(noisy.X[i, 1], x1[0].numpy(), atol=1e-5)
