"""``num_envs`` episodes of one scenario as one :class:`gymnasium.vector.VectorEnv`, stepped
at once on the system's batched torch step."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from stlsynth.envs.episodes import Episodes, Reward
from stlsynth.envs.single import action_space, observation_space
from stlsynth.errors import ConfigError, SignalError
from stlsynth.scenarios import Scenario

__all__ = ["ScenarioVectorEnv"]


class ScenarioVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~stlsynth.envs.ScenarioEnv`, stepped together in torch.

    Step by step it equals a loop of single environments given the same seeds and actions
    (seed ``s`` as an integer seeds copy ``i`` with ``s + i``, as Gymnasium's vector
    environments do). Autoreset is Gymnasium's next-step mode
    (``metadata["autoreset_mode"]``): the step after a copy's episode ended resets it
    (its action is ignored, its reward is 0) and returns its first observation. The
    observations (num_envs, size), rewards and flags come as arrays; ``info`` is
    Gymnasium's dictionary of arrays with a mask ``_key`` per key.

    Parameters
    ----------
    scenario
        The scenario.
    num_envs
        Copies.
    reward
        What a step pays (:class:`~stlsynth.envs.Reward`).

    Attributes
    ----------
    scenario, reward, layout, environment, n_x, rows, width, horizon
        As on :class:`~stlsynth.envs.ScenarioEnv`.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(self, scenario: Scenario, num_envs: int = 1, reward: Reward = Reward()):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self._episodes = Episodes(scenario, num_envs, reward)
        self.scenario, self.reward, self.layout = scenario, reward, self._episodes.layout
        layout = self.layout
        self.environment, self.n_x, self.horizon = layout.environment, layout.n_x, layout.horizon
        self.rows, self.width = layout.rows, layout.width
        self.num_envs = num_envs
        self.single_observation_space = observation_space(scenario)
        self.single_action_space = action_space(scenario)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._all = np.arange(num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the copies (those of ``options["reset_mask"]``, (num_envs,) bools, if
        given) on their next instances.

        ``seed``: ``None`` (each copy's next instance), an integer ``s`` (copy ``i`` starts
        over with seed ``s + i``) or one seed or ``None`` per copy.
        """
        super().reset(seed=seed if isinstance(seed, int) else None)
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(self.num_envs, dtype=bool)))
        if options:
            raise SignalError(f"reset takes no options but reset_mask, got {sorted(options)}")
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise SignalError(f"reset_mask must be ({self.num_envs},) bools, one true at least")
        seeds = self._seeds(seed)
        which = np.flatnonzero(mask)
        infos = self._reset(which, [seeds[i] for i in which], {})
        return self._episodes.observations(self._all), infos

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy: ``actions`` (num_envs, n_u), clipped to the control box (the
        rows of copies that autoreset now are ignored).

        Returns
        -------
        tuple
            Observations (num_envs, size), rewards (num_envs,) float64, terminated and
            truncated (num_envs,) bools, and ``info``.
        """
        n_u = self.scenario.system.n_u
        try:
            u = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise SignalError(f"the actions are not numeric: {actions!r}") from exc
        if u.shape != (self.num_envs, n_u):
            raise SignalError(f"the actions must have shape {(self.num_envs, n_u)}, got {u.shape}")
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        restart, run = np.flatnonzero(self._autoreset), np.flatnonzero(~self._autoreset)
        infos = self._reset(restart, [None] * len(restart), {}) if len(restart) else {}
        if len(run):
            r, done, stepped = self._episodes.step(run, u[run], "actions")
            rewards[run], terminated[run] = r, done
            for b, info in zip(run, stepped, strict=True):
                infos = self._add_info(infos, info, b)
        self._autoreset = terminated.copy()
        truncated = np.zeros(self.num_envs, dtype=bool)
        return self._episodes.observations(self._all), rewards, terminated, truncated, infos

    def _reset(
        self, which: np.ndarray, seeds: list[int | None], infos: dict[str, Any]
    ) -> dict[str, Any]:
        """Start copies ``which`` on their next instances; ``infos`` with their infos."""
        started = self._episodes.reset(which, seeds, self._fresh_seed)
        self._autoreset[which] = False
        for b, info in zip(which, started, strict=True):
            infos = self._add_info(infos, info, b)
        return infos

    def _fresh_seed(self) -> int:
        return int(self.np_random.integers(2**63 - 1))

    def _seeds(self, seed: int | list[int | None] | None) -> list[int | None]:
        """One seed or ``None`` per copy."""
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, int | np.integer):
            return [int(seed) + i for i in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise SignalError(f"seed must give {self.num_envs} seeds, got {len(seeds)}")
        return seeds

    @property
    def states(self) -> np.ndarray:
        """Every copy's signal (num_envs, T+1, n_x), float64: the states visited so far,
        the last held to the end."""
        return self._episodes.X.numpy().copy()
