"""One scenario as a :class:`gymnasium.Env`: one instance per episode, ``T`` steps."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np

from stlsynth.data import Instances
from stlsynth.envs.episodes import Episodes, Reward
from stlsynth.errors import SignalError
from stlsynth.scenarios import Scenario

__all__ = ["ScenarioEnv", "action_space", "observation_space"]

_ONE = np.zeros(1, dtype=np.int64)  # the one episode of a single environment


def observation_space(scenario: Scenario) -> gymnasium.spaces.Box:
    """The float32 ``Box`` of one observation (:class:`~stlsynth.envs.Layout`): unbounded
    but for the step fraction, in [0, 1]."""
    rows, width = scenario.params_shape()
    size = scenario.system.n_x + rows * width + 1
    low, high = np.full(size, -np.inf, np.float32), np.full(size, np.inf, np.float32)
    low[-1], high[-1] = 0.0, 1.0
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


def action_space(scenario: Scenario) -> gymnasium.spaces.Box:
    """The float32 ``Box`` of one action: the system's control box (``u_min``, ``u_max``)."""
    system = scenario.system
    low, high = np.asarray(system.u_min, np.float32), np.asarray(system.u_max, np.float32)
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


class ScenarioEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A scenario as a Gymnasium environment (``stlsynth.envs.make`` builds one).

    An episode flies one instance ``(x0, params)`` for the scenario's horizon ``T``: the
    observations are those of ``x_0 .. x_T`` (:class:`~stlsynth.envs.Layout`), and the
    ``T``-th step terminates it (never truncated). The states are stepped by the system's
    batched torch step in float64; the observations are rounded to float32.

    ``reset(seed=s)`` flies ``scenario.instances(s, "env", [0])``, each later ``reset()``
    the next instance of that seed (``[1]``, ``[2]``, ...); the reset ``info`` names it
    (``seed``, ``episode``). ``reset(options={"instance": (x0, params)})`` flies a given
    instance (a test set's). Actions outside the control box are clipped to it (infinite
    ones too); an action with a NaN entry, or of another shape, raises a ``ValueError``
    (:class:`~stlsynth.errors.SignalError`) naming it, and so does a step after the last
    or before the first reset. The last step's ``info`` holds ``robustness`` (exact,
    float64, of the visited states under the instance's specification), ``satisfied``,
    ``control_cost`` and ``distance_cost``.

    Parameters
    ----------
    scenario
        The scenario.
    reward
        What a step pays (:class:`~stlsynth.envs.Reward`; default sparse: the final exact
        robustness at the last step, 0 before).

    Attributes
    ----------
    scenario, reward, layout
        As given; the observation's :class:`~stlsynth.envs.Layout`.
    environment
        The scenario's schema of the object rows (``scenario.environment()``).
    n_x, rows, width, horizon
        The state size, the parameters' shape (rows, width) and ``T``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, scenario: Scenario, reward: Reward = Reward()):
        self._episodes = Episodes(scenario, 1, reward)
        self.scenario, self.reward, self.layout = scenario, reward, self._episodes.layout
        layout = self.layout
        self.environment, self.n_x, self.horizon = layout.environment, layout.n_x, layout.horizon
        self.rows, self.width = layout.rows, layout.width
        self.observation_space = observation_space(scenario)
        self.action_space = action_space(scenario)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode on the next instance (on instance 0 of ``seed`` if given), or on
        the instance ``options["instance"]`` names.

        Parameters
        ----------
        seed
            Start over on instance 0 of this seed.
        options
            ``{"instance": (x0, params)}``: fly this instance, an initial state (n_x,) and
            parameters (rows, width), instead of a drawn one (a test set's, say); the seed's
            sequence of instances is left where it was. No other option is known.

        Returns
        -------
        tuple
            The observation (size,) of ``x_0`` and ``{"seed": s, "episode": e}``: the
            instance is ``scenario.instances(s, "env", [e])``; both ``None`` for a given
            instance.

        Raises
        ------
        SignalError
            For another option, or an instance of the wrong shapes or not finite.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        given = options.pop("instance", None)
        if options:
            raise SignalError(f"reset takes no options but instance, got {sorted(options)}")
        if given is None:
            info = self._episodes.reset(_ONE, [seed], self._fresh_seed)[0]
        else:
            self._episodes.start(_ONE, self._given(given))
            info = {"seed": None, "episode": None}
        return self._episodes.observations(_ONE)[0], info

    def _given(self, instance: Any) -> Instances:
        """The instance ``(x0, params)`` of ``reset(options={"instance": ...})``, checked."""
        try:
            x0, params = (np.asarray(a, dtype=np.float64) for a in instance)
        except (TypeError, ValueError) as exc:
            raise SignalError(
                f"options['instance'] must be (x0, params) arrays, got {instance!r}"
            ) from exc
        want = ((self.n_x,), (self.rows, self.width))
        if (x0.shape, params.shape) != want:
            raise SignalError(
                f"options['instance'] must be x0 {want[0]} and params {want[1]}, got "
                f"{x0.shape} and {params.shape}"
            )
        if not (np.isfinite(x0).all() and np.isfinite(params).all()):
            raise SignalError("options['instance'] has a non-finite entry")
        return Instances(x0[None], params[None], np.full(1, -1, dtype=np.int64))

    def _fresh_seed(self) -> int:
        return int(self.np_random.integers(2**63 - 1))

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (n_u,), clipped to the control box.

        Returns
        -------
        tuple
            Observation (size,), reward, terminated (after ``T`` steps), truncated (never)
            and ``info`` (the scores at the last step, else empty).
        """
        rewards, done, infos = self._episodes.step(_ONE, action)
        obs = self._episodes.observations(_ONE)[0]
        return obs, float(rewards[0]), bool(done[0]), False, infos[0]

    @property
    def states(self) -> np.ndarray:
        """The states visited so far, ``x_0 .. x_k`` (k+1, n_x), float64."""
        return self._episodes.X[0, : self._steps() + 1].numpy().copy()

    @property
    def controls(self) -> np.ndarray:
        """The (clipped) controls applied so far (k, n_u), float64."""
        return self._episodes.U[0, : self._steps()].numpy().copy()

    @property
    def instance(self) -> Instances:
        """The instance flown (one ``x0`` (1, n_x), ``params`` (1, rows, width))."""
        self._steps()
        e = self._episodes
        return Instances(e.X[:, 0].numpy().copy(), e.params.numpy().copy(), e.index.copy())

    def _steps(self) -> int:
        k = int(self._episodes.steps[0])
        if k < 0:
            raise SignalError("no episode yet: call reset() first")
        return k
