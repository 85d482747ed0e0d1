"""The batched core of the environments: B episodes of one scenario stepped at once in
float64 torch, their observations, rewards and final scores (no gymnasium here)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from stlsynth.builtin_configs import resolve_config
from stlsynth.config import ExperimentConfig, ScenarioConfig, load_config
from stlsynth.data import Instances
from stlsynth.environment import Environment
from stlsynth.errors import ConfigError, SignalError
from stlsynth.evaluate import score
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.stl import Exact, Formula, robustness
from stlsynth.validation import check_fields

__all__ = ["INSTANCE_STAGE", "Episodes", "Layout", "Reward", "load_scenario"]

INSTANCE_STAGE = "env"
"""The stage name the environments draw instances under: episode ``e`` after
``reset(seed=s)`` flies ``scenario.instances(s, INSTANCE_STAGE, [e])``."""


@dataclass(frozen=True)
class Reward:
    """What an environment pays per step.

    Parameters
    ----------
    robustness
        ``"sparse"``: 0 until the last step, then the exact robustness of the whole
        trajectory. ``"increments"``: after step ``k`` (state ``x_k`` reached),
        ``rho_k - rho_{k-1}``, where ``rho_k`` is the exact robustness of the prefix
        ``x_0 .. x_k`` padded to ``T + 1`` steps by holding ``x_k``, and ``rho_0`` counts in
        the first step's reward (so the first pays ``rho_1``). Both give the same return,
        the final exact robustness; increments spread it over the steps. (The online
        monitor's robustness interval is not used: its bounds stay infinite until the
        formula is decided, so their changes are no reward.)
    control_cost
        Also subtract ``gamma * g(u_k)`` at each step, the scenario's weighted stage cost of
        the applied (clipped) control: the return is then minus the scenario's objective
        (paper eq. (12)).
    """

    robustness: Literal["sparse", "increments"] = "sparse"
    control_cost: bool = False

    def __post_init__(self) -> None:
        check_fields(self, "reward")


@dataclass(frozen=True)
class Layout:
    """The observation of a scenario's environments, flattened into one float32 vector.

    ``obs = [x (n_x) | params (rows * width), row after row | k / T]``: the state, the
    instance's object rows (laid out by ``environment``,
    :class:`~stlsynth.environment.Environment`; fixed for the episode) and the step index
    ``k`` divided by the horizon.

    Attributes
    ----------
    environment
        The scenario's schema of the object rows (``scenario.environment()``).
    n_x
        State size.
    rows, width
        The shape of an instance's parameters.
    horizon
        ``T``, the steps of an episode.
    """

    environment: Environment
    n_x: int
    rows: int
    width: int
    horizon: int

    @classmethod
    def of(cls, scenario: Scenario) -> Layout:
        """The layout of ``scenario``'s observations."""
        rows, width = scenario.params_shape()
        n_x = scenario.system.n_x
        return cls(scenario.environment(), n_x, rows, width, scenario.horizon)

    @property
    def size(self) -> int:
        """The observation's length, ``n_x + rows * width + 1``."""
        return self.n_x + self.rows * self.width + 1

    def split(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observations (..., size) back into states (..., n_x), parameters (..., rows,
        width) and step fractions (...)."""
        obs = np.asarray(obs)
        if obs.shape[-1:] != (self.size,):
            raise SignalError(f"an observation has {self.size} entries, got {obs.shape}")
        x, rest = obs[..., : self.n_x], obs[..., self.n_x :]
        params = rest[..., :-1].reshape(*obs.shape[:-1], self.rows, self.width)
        return x, params, rest[..., -1]


def load_scenario(source: Any) -> Scenario:
    """The scenario that ``source`` names.

    Parameters
    ----------
    source
        A built-in configuration's name (``"quick"``), a TOML file, an
        :class:`~stlsynth.config.ExperimentConfig`, a
        :class:`~stlsynth.config.ScenarioConfig` or a :class:`~stlsynth.scenarios.Scenario`.

    Raises
    ------
    ConfigError
        For an unknown name (listing the built-in ones) or a bad configuration.
    """
    if isinstance(source, Scenario):
        return source
    if isinstance(source, ExperimentConfig):
        return build_scenario(source.scenario)
    if isinstance(source, ScenarioConfig):
        return build_scenario(source)
    if isinstance(source, str | Path):
        return build_scenario(load_config(resolve_config(source)).scenario)
    raise ConfigError(
        "an environment needs a configuration name or file, an ExperimentConfig or a "
        f"Scenario, got {type(source).__name__}"
    )


class Episodes:
    """``n`` episodes of one scenario, stepped at once on the batched torch step in float64.

    Each episode ``b`` holds its signal ``X[b]`` (T+1, n_x) padded by holding its last state
    (the whole trajectory once it has ended), its controls ``U[b]`` (T, n_u), its instance
    and its step count. A single environment is one of these with ``n = 1``, a vector
    environment one with ``n = num_envs``.

    Parameters
    ----------
    scenario
        The scenario flown.
    n
        Episodes.
    reward
        What a step pays (:class:`Reward`).
    """

    def __init__(self, scenario: Scenario, n: int, reward: Reward):
        if not isinstance(reward, Reward):
            raise ConfigError(f"reward must be a stlsynth.envs.Reward, got {reward!r}")
        self.scenario, self.reward, self.layout = scenario, reward, Layout.of(scenario)
        system, T = scenario.system, scenario.horizon
        f64 = torch.float64
        self.X = torch.zeros(n, T + 1, system.n_x, dtype=f64)
        self.U = torch.zeros(n, T, system.n_u, dtype=f64)
        self.params = torch.zeros(n, self.layout.rows, self.layout.width, dtype=f64)
        self.index = np.zeros(n, dtype=np.int64)
        self.steps = np.full(n, -1)  # -1: never started
        self._previous = np.zeros(n)  # prefix robustness after the last step
        self._spec: Formula | None = None  # the instances' batched specification
        self._seeds: list[int | None] = [None] * n
        self._episodes = np.full(n, -1)

    def reset(
        self, which: np.ndarray, seeds: Sequence[int | None], fresh: Callable[[], int]
    ) -> list[dict[str, Any]]:
        """Start episodes ``which`` (m,) on their next instances.

        Episode ``b``'s ``e``-th instance since it was given the seed ``s`` is
        ``scenario.instances(s, INSTANCE_STAGE, [e])``: a seed in ``seeds`` (m entries)
        starts ``b`` over at ``e = 0``; ``None`` moves it to the next instance (of a seed
        ``fresh()`` draws, the first time).

        Returns
        -------
        list of dict
            One ``info`` each: ``seed`` and ``episode``, which name the instance.
        """
        for b, seed in zip(which, seeds, strict=True):
            if seed is not None:
                self._seeds[b], self._episodes[b] = int(seed), 0
            elif self._seeds[b] is None:
                self._seeds[b], self._episodes[b] = int(fresh()), 0
            else:
                self._episodes[b] += 1
        drawn = [
            self.scenario.instances(self._seeds[b], INSTANCE_STAGE, [int(self._episodes[b])])
            for b in which
        ]
        self.start(which, Instances.concatenate(drawn))
        return [{"seed": self._seeds[b], "episode": int(self._episodes[b])} for b in which]

    def start(self, which: np.ndarray, instances: Instances) -> None:
        """Start episodes ``which`` (m,) on ``instances`` (m of them)."""
        x0 = torch.as_tensor(np.asarray(instances.x0, dtype=np.float64))
        self.X[which] = x0[:, None, :].expand(-1, self.X.shape[1], -1)
        self.U[which] = 0.0
        self.params[which] = torch.as_tensor(np.asarray(instances.params, dtype=np.float64))
        self.index[which] = instances.index
        self.steps[which] = 0
        self._previous[which] = 0.0
        self._spec = self.scenario.spec(self.params)

    def observations(self, which: np.ndarray) -> np.ndarray:
        """The observations (m, size) of episodes ``which``, float32 (:class:`Layout`)."""
        k = torch.as_tensor(self.steps[which])
        x = self.X[torch.as_tensor(which), k]
        step = (k.to(torch.float64) / self.layout.horizon)[:, None]
        obs = torch.cat([x, self.params[which].flatten(1), step], dim=1)
        return obs.numpy().astype(np.float32)

    def step(
        self, which: np.ndarray, actions: Any, name: str = "action"
    ) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step episodes ``which`` (m,) under ``actions`` (m, n_u), or (n_u,) for one.

        Entries outside the control box (infinite ones too) are clipped to it.

        Returns
        -------
        tuple
            Rewards (m,) float64, which episodes ended (m,) bools, and one ``info`` dict
            each: empty, or for an ended episode its scores (:meth:`final`).

        Raises
        ------
        SignalError
            A ``ValueError``: when an episode has ended or not started, or ``actions`` (the
            message calls them ``name``) are not numeric, of another shape or hold a NaN.
        """
        T = self.layout.horizon
        k = self.steps[which]
        if ((k < 0) | (k >= T)).any():
            ended = "has ended" if (k >= T).any() else "has not started"
            raise SignalError(f"the episode {ended} (it is {T} steps): call reset() first")
        u = self._controls(actions, len(which), name)
        rows, kt = torch.as_tensor(which), torch.as_tensor(k)
        with torch.no_grad():
            x = self.scenario.system.step(self.X[rows, kt], u)
            self.U[rows, kt] = u
            later = torch.arange(T + 1)[None, :] > kt[:, None]  # (m, T+1): held from now
            self.X[rows] = torch.where(later[..., None], x[:, None, :], self.X[rows])
            rewards = np.zeros(len(which))
            if self.reward.control_cost:
                rewards -= self.scenario.gamma * self.scenario.stage_cost(u).numpy()
            if self.reward.robustness == "increments":
                rho = robustness(self._spec, self.X, Exact()).numpy()[which]
                rewards += rho - self._previous[which]
                self._previous[which] = rho
        self.steps[which] = k + 1
        done = self.steps[which] == T
        infos: list[dict[str, Any]] = [{} for _ in which]
        if done.any():
            finals = self.final(which[done])
            for j, info in zip(np.flatnonzero(done), finals):
                infos[j] = info
                if self.reward.robustness == "sparse":
                    rewards[j] += info["robustness"]
        return rewards, done, infos

    def _controls(self, actions: Any, count: int, name: str) -> torch.Tensor:
        """``actions`` (count, n_u), or (n_u,) for one episode, checked, float64, clipped."""
        n_u = self.scenario.system.n_u
        try:
            u = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise SignalError(f"the {name} is not numeric: {actions!r}") from exc
        want = (n_u,) if count == 1 and u.ndim == 1 else (count, n_u)
        if u.shape != want:
            raise SignalError(f"the {name} must have shape {want}, got {u.shape}: {actions!r}")
        if np.isnan(u).any():
            raise SignalError(f"the {name} has a NaN entry: {actions!r}")
        return self.scenario.system.clip(torch.as_tensor(u.reshape(count, n_u)))

    def final(self, which: np.ndarray) -> list[dict[str, Any]]:
        """The scores of ended episodes ``which``, one ``info`` dict each: ``robustness``
        (exact, float64, :func:`stlsynth.evaluate.score`), ``satisfied`` (robustness > 0),
        ``control_cost`` (``sum_k g(u_k)``, unweighted) and ``distance_cost`` (NaN where
        the scenario has none)."""
        instances = Instances(
            self.X[which, 0].numpy(), self.params[which].numpy(), self.index[which]
        )
        scored = score(
            self.scenario, self.X[which], self.U[which], instances, np.full(len(which), -1)
        )
        return [
            {
                "robustness": float(scored.robustness[j]),
                "satisfied": bool(scored.satisfied[j]),
                "control_cost": float(scored.control_cost[j]),
                "distance_cost": float(scored.distance_cost[j]),
            }
            for j in range(len(which))
        ]
