"""stlsynth.envs: every scenario as a Gymnasium environment, and the batched vector one."""

from __future__ import annotations

import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import stlsynth.envs as envs  # noqa: E402
from stlsynth.builtin_configs import config_names, config_path  # noqa: E402
from stlsynth.config import load_config  # noqa: E402
from stlsynth.errors import ConfigError, SignalError  # noqa: E402
from stlsynth.scenarios import build_scenario  # noqa: E402
from stlsynth.stl import Exact, robustness  # noqa: E402

NAMES = config_names()
# One of each kind of scenario: the paper's vehicle, a double integrator, a unicycle.
KINDS = ["quick", "stlpy_reach_avoid", "stlpy_nonlinear_reach_avoid"]
INCREMENTS = envs.Reward(robustness="increments", control_cost=True)


def _controls(scenario, rng: np.random.Generator) -> np.ndarray:
    """Random controls (T, n_u), float64, a quarter of the entries outside the box."""
    lo, hi = np.asarray(scenario.system.u_min), np.asarray(scenario.system.u_max)
    span = hi - lo
    return rng.uniform(lo - span / 4, hi + span / 4, size=(scenario.horizon, len(lo)))


def _flown(scenario, x0: np.ndarray, params: np.ndarray, controls: np.ndarray):
    """The states (T+1, n_x) float64 that clipped ``controls`` drive ``x0`` through, and
    their exact robustness under the instance's specification."""
    system = scenario.system
    x = torch.as_tensor(x0, dtype=torch.float64)[None]
    u = torch.as_tensor(np.clip(controls, system.u_min, system.u_max))
    states = [x]
    for k in range(len(controls)):
        x = system.step(x, u[k : k + 1])
        states.append(x)
    X = torch.stack(states, dim=1)
    spec = scenario.spec(torch.as_tensor(params, dtype=torch.float64)[None])
    return X[0].numpy(), float(robustness(spec, X, Exact())[0])


def _episode(env, seed: int, controls: np.ndarray):
    """Observations (T+1, size), rewards (T,) and the last info of one episode."""
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for k, u in enumerate(controls):
        obs, reward, terminated, truncated, info = env.step(u)
        observations.append(obs)
        rewards.append(reward)
        assert terminated == (k == len(controls) - 1) and not truncated
    return np.array(observations), np.array(rewards), info


@pytest.mark.filterwarnings("ignore:.*WARN.*:UserWarning")
@pytest.mark.parametrize("name", NAMES)
def test_check_env_passes_for_every_built_in_configuration(name):
    env = gymnasium.make(envs.env_id(name))
    check_env(env.unwrapped, skip_render_check=True)
    assert isinstance(env.unwrapped, envs.ScenarioEnv)


@pytest.mark.parametrize("name", KINDS)
def test_the_final_reward_is_the_exact_robustness_of_the_visited_states(name):
    env = envs.make(name)
    scenario = env.unwrapped.scenario
    controls = _controls(scenario, np.random.default_rng(7))
    observations, rewards, info = _episode(env, 3, controls)
    drawn = scenario.instances(3, envs.INSTANCE_STAGE, [0])
    X, rho = _flown(scenario, drawn.x0[0], drawn.params[0], controls)
    assert rewards[-1] == pytest.approx(rho, rel=1e-12, abs=1e-12)
    assert np.all(rewards[:-1] == 0.0)
    assert info["robustness"] == pytest.approx(rho, rel=1e-12, abs=1e-12)
    assert info["satisfied"] == (rho > 0)
    x, params, step = env.unwrapped.layout.split(observations)
    np.testing.assert_allclose(x, X, rtol=1e-6, atol=1e-6)  # float32 rounding
    np.testing.assert_allclose(params, np.broadcast_to(drawn.params, params.shape), rtol=1e-6)
    np.testing.assert_allclose(step, np.arange(scenario.horizon + 1) / scenario.horizon)
    np.testing.assert_allclose(env.unwrapped.states, X, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", KINDS)
def test_increments_and_control_cost_sum_to_minus_the_objective(name):
    env = envs.make(name, reward=INCREMENTS)
    scenario = env.unwrapped.scenario
    controls = _controls(scenario, np.random.default_rng(8))
    _, rewards, info = _episode(env, 4, controls)
    cost = scenario.control_cost(torch.as_tensor(env.unwrapped.controls)[None])
    objective = scenario.objective(info["robustness"], float(cost[0]))
    assert rewards.sum() == pytest.approx(-objective, rel=1e-9, abs=1e-9)
    assert info["control_cost"] == pytest.approx(float(cost[0]), rel=1e-12)
    # Step k pays the change of the held prefix's robustness, less gamma g(u_k).
    X, g = env.unwrapped.states, scenario.stage_cost(torch.as_tensor(env.unwrapped.controls))
    spec = scenario.spec(torch.as_tensor(env.unwrapped.instance.params))
    k = scenario.horizon // 2
    held = [
        np.concatenate([X[: j + 1], np.repeat(X[j : j + 1], len(X) - j - 1, 0)]) for j in (k - 1, k)
    ]
    rho = robustness(spec, torch.as_tensor(np.stack(held)), Exact()).numpy()
    expected = rho[1] - rho[0] - scenario.gamma * float(g[k - 1])
    assert rewards[k - 1] == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_reset_with_a_seed_draws_the_same_instance_and_other_seeds_others():
    env = envs.make("stlpy_reach_avoid")
    first, info = env.reset(seed=5)
    assert info == {"seed": 5, "episode": 0}
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    others = [env.reset(seed=s)[0] for s in (6, 7)]
    assert not any(np.array_equal(first, o) for o in others)
    _, info = env.reset()  # the next instance of seed 7
    assert info == {"seed": 7, "episode": 1}
    drawn = env.unwrapped.scenario.instances(7, envs.INSTANCE_STAGE, [1])
    np.testing.assert_array_equal(env.unwrapped.instance.x0, drawn.x0)
    np.testing.assert_array_equal(env.unwrapped.instance.params, drawn.params)


def test_reset_to_a_given_instance_flies_it_and_leaves_the_seeds_sequence():
    env = envs.make("stlpy_reach_avoid")
    scenario = env.unwrapped.scenario
    test = scenario.instances(0, "test", range(2))
    env.reset(seed=3)
    obs, info = env.reset(options={"instance": (test.x0[1], test.params[1])})
    assert info == {"seed": None, "episode": None}
    x, params, step = env.unwrapped.layout.split(obs)
    np.testing.assert_allclose(x, test.x0[1], rtol=1e-6)
    np.testing.assert_allclose(params, test.params[1], rtol=1e-6)
    assert step == 0.0
    controls = _controls(scenario, np.random.default_rng(1))
    for u in controls:
        *_, info = env.step(u)
    _, rho = _flown(scenario, test.x0[1], test.params[1], controls)
    assert info["robustness"] == pytest.approx(rho, rel=1e-12, abs=1e-12)
    _, info = env.reset()  # the seed's sequence goes on where it was
    assert info == {"seed": 3, "episode": 1}
    with pytest.raises(SignalError, match="must be x0"):
        env.reset(options={"instance": (test.x0[0][:2], test.params[0])})
    with pytest.raises(SignalError, match="non-finite"):
        env.reset(options={"instance": (np.full(4, np.nan), test.params[0])})
    with pytest.raises(SignalError, match="no options but instance"):
        env.reset(options={"instance": (test.x0[0], test.params[0]), "other": 1})


@pytest.mark.parametrize("name", KINDS[:2])
def test_the_vector_environment_equals_a_loop_of_single_environments(name):
    n, seed = 3, 11
    vec = envs.make_vec(name, n, reward=INCREMENTS)
    singles = [envs.make(name, reward=INCREMENTS) for _ in range(n)]
    obs, infos = vec.reset(seed=seed)
    for i, env in enumerate(singles):
        o, info = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], o)
        assert infos["seed"][i] == info["seed"]
    scenario, rng = vec.scenario, np.random.default_rng(1)
    done = np.zeros(n, dtype=bool)
    for _ in range(2 * scenario.horizon + 2):  # two episodes and the autoreset steps
        actions = _controls(scenario, rng)[:n]
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                o, info = env.reset()
                r, t = 0.0, False
            else:
                o, r, t, _, info = env.step(actions[i])
            np.testing.assert_allclose(obs[i], o, rtol=1e-6, atol=1e-6)
            assert rewards[i] == pytest.approx(r, rel=1e-9, abs=1e-12) and terminated[i] == t
            if "robustness" in info:
                assert infos["_robustness"][i]
                assert infos["robustness"][i] == pytest.approx(info["robustness"], rel=1e-12)
        assert not truncated.any()
        done = terminated
    assert infos["episode"].tolist() == [2] * n  # the last step started every third episode


def test_the_vector_environment_equals_gymnasiums_sync_vector_environment():
    name, n = envs.env_id("stlpy_reach_avoid"), 2
    ours = gymnasium.make_vec(name, n, reward=INCREMENTS)
    sync = gymnasium.make_vec(name, n, vectorization_mode="sync", reward=INCREMENTS)
    np.testing.assert_array_equal(ours.reset(seed=4)[0], sync.reset(seed=4)[0])
    rng = np.random.default_rng(2)
    for _ in range(2 * ours.horizon + 2):
        actions = _controls(ours.scenario, rng)[:n]
        for a, b in zip(ours.step(actions)[:4], sync.step(actions)[:4], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_the_vector_environment_resets_only_the_masked_copies():
    vec = envs.make_vec("stlpy_reach_avoid", 2)
    obs, _ = vec.reset(seed=0)
    vec.step(np.zeros((2, 2)))
    mask = np.array([False, True])
    again, infos = vec.reset(seed=0, options={"reset_mask": mask})
    assert infos["_seed"].tolist() == [False, True]
    np.testing.assert_array_equal(again[1], obs[1])
    assert again[0, -1] == pytest.approx(1 / vec.horizon)


def test_gymnasium_makes_the_registered_ids_and_their_vector_environments():
    assert set(envs.ENV_IDS) == {f"stlsynth/{n}-v0" for n in NAMES}
    assert all(i in gymnasium.registry for i in envs.ENV_IDS)
    vec = gymnasium.make_vec("stlsynth/stlpy_reach_avoid-v0", num_envs=2)
    assert isinstance(vec, envs.ScenarioVectorEnv) and vec.num_envs == 2
    assert vec.single_action_space == envs.action_space(vec.scenario)


def test_every_source_makes_the_same_environment():
    path = config_path("stlpy_reach_avoid")
    config = load_config(path)
    sources = [path, str(path), config, config.scenario, build_scenario(config.scenario)]
    first = envs.make("stlpy_reach_avoid").reset(seed=2)[0]
    for source in sources:
        np.testing.assert_array_equal(envs.make(source).reset(seed=2)[0], first)
    env = envs.make(config)
    assert env.n_x == 4 and (env.rows, env.width) == (1, 4)
    assert env.environment == build_scenario(config.scenario).environment()


def test_an_unknown_name_is_one_config_error_naming_it():
    with pytest.raises(ConfigError, match="'no_such_scenario' is neither a configuration file"):
        envs.make("no_such_scenario")
    with pytest.raises(ConfigError, match="got int"):
        envs.make(3)
    with pytest.raises(ConfigError, match=r"reward\.robustness"):
        envs.Reward(robustness="dense")


def test_a_nan_action_a_step_after_the_end_and_before_a_reset_are_refused():
    env = envs.make("stlpy_reach_avoid")
    with pytest.raises(SignalError, match=r"no episode yet|has not started"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"the action has a NaN entry: array\(\[nan"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"must have shape \(2,\)"):
        env.step(np.zeros(3))
    for _ in range(env.horizon):
        env.step(np.full(2, np.inf))  # clipped to the box
    np.testing.assert_array_equal(env.controls, np.full((env.horizon, 2), 0.5))
    with pytest.raises(SignalError, match=r"the episode has ended .* call reset"):
        env.step(np.zeros(2))
    vec = envs.make_vec("stlpy_reach_avoid", 2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="the actions has a NaN entry"):
        vec.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_import_stlsynth_leaves_gymnasium_out_and_envs_without_it_names_the_extra():
    done = _python("import sys, stlsynth, stlsynth.evaluate; print('gymnasium' in sys.modules)")
    assert done.stdout.strip() == "False", done.stderr
    missing = _python("import sys; sys.modules['gymnasium'] = None; import stlsynth.envs")
    assert "ImportError: stlsynth.envs needs gymnasium" in missing.stderr
    assert "pip install 'stlsynth[rl]'" in missing.stderr


DOCS = Path(__file__).resolve().parents[1] / "docs" / "envs.md"


def test_the_docs_page_example_runs_and_its_names_exist(capsys):
    text = DOCS.read_text(encoding="utf-8")
    example = re.search(r"```python\n(.*?)```", text, re.DOTALL).group(1)
    assert len(example.splitlines()) <= 12
    exec(compile(example, str(DOCS), "exec"), {})
    assert capsys.readouterr().out.split()[0] == "True"
    names = set(re.findall(r"`(stlsynth(?:\.\w+)+)", text))
    assert len(names) > 10
    for name in sorted(names):
        pkgutil.resolve_name(name)  # raises for a name that does not exist
