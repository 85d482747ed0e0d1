"""Every scenario as a Gymnasium environment (``pip install 'stlsynth[rl]'``).

::

    import stlsynth.envs

    env = stlsynth.envs.make("stlpy_reach_avoid")   # or gymnasium.make("stlsynth/...-v0")
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        obs, reward, done, truncated, info = env.step(env.action_space.sample())
    info["robustness"], info["satisfied"]          # the exact robustness, > 0

:func:`make` builds a :class:`ScenarioEnv` for a built-in configuration's name, a TOML
file, an :class:`~stlsynth.config.ExperimentConfig` or a
:class:`~stlsynth.scenarios.Scenario`; :func:`make_vec` a :class:`ScenarioVectorEnv` of
``num_envs`` copies stepped at once in torch. Importing this module registers
``stlsynth/<name>-v0`` (:data:`ENV_IDS`) for every built-in configuration, with both entry
points. docs/envs.md describes the observation, the action, the rewards and the episode.
"""

from __future__ import annotations

from typing import Any

try:
    import gymnasium
except ImportError:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "stlsynth.envs needs gymnasium, which is not installed: pip install 'stlsynth[rl]'"
    ) from None

from stlsynth.builtin_configs import config_names
from stlsynth.envs.episodes import INSTANCE_STAGE, Episodes, Layout, Reward, load_scenario
from stlsynth.envs.single import ScenarioEnv, action_space, observation_space
from stlsynth.envs.vector import ScenarioVectorEnv

__all__ = [
    "ENV_IDS",
    "INSTANCE_STAGE",
    "Episodes",
    "Layout",
    "Reward",
    "ScenarioEnv",
    "ScenarioVectorEnv",
    "action_space",
    "env_id",
    "load_scenario",
    "make",
    "make_vec",
    "observation_space",
]


def make(source: Any, *, reward: Reward = Reward()) -> ScenarioEnv:
    """The environment of a scenario.

    Parameters
    ----------
    source
        A built-in configuration's name (``"quick"``, ``stlsynth configs`` lists them), a
        TOML file, an :class:`~stlsynth.config.ExperimentConfig` or a
        :class:`~stlsynth.scenarios.Scenario` (:func:`load_scenario`).
    reward
        What a step pays (:class:`Reward`; default: the final exact robustness).

    Raises
    ------
    ConfigError
        For a name that is neither a file nor a built-in configuration (it lists them).
    """
    return ScenarioEnv(load_scenario(source), reward=reward)


def make_vec(source: Any, num_envs: int = 1, *, reward: Reward = Reward()) -> ScenarioVectorEnv:
    """``num_envs`` copies of :func:`make`'s environment as one vector environment."""
    return ScenarioVectorEnv(load_scenario(source), num_envs, reward=reward)


def env_id(name: str) -> str:
    """The Gymnasium id of the built-in configuration ``name``: ``stlsynth/<name>-v0``."""
    return f"stlsynth/{name}-v0"


ENV_IDS: tuple[str, ...] = tuple(env_id(name) for name in config_names())
"""The ids registered for the built-in configurations, sorted by name."""

for _name in config_names():
    if env_id(_name) not in gymnasium.registry:
        gymnasium.register(
            env_id(_name),
            entry_point="stlsynth.envs:make",
            vector_entry_point="stlsynth.envs:make_vec",
            kwargs={"source": _name},
        )
