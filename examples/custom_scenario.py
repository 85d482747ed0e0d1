"""A system and a scenario of your own in one short file: a hovercraft that drifts (its
velocity decays by ``drag`` each step) must reach a goal within 20 steps, never touching two
random box walls; two random buoys (points) are landmarks it sees but need not visit.

The scenario is a :class:`stlsynth.scenarios.Task` (a task of data: regions, random object
sets, a specification over their names) with its own defaults, registered by name, so a
configuration needs one line:

    [scenario]
    name = "hovercraft_walls"

Run ``python examples/custom_scenario.py`` for a tiny end-to-end run in
``runs/custom-scenario``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi
import numpy as np
import torch

from stlsynth.scenarios import Task, register_scenario
from stlsynth.systems import System
from stlsynth.validation import Table


@dataclass(frozen=True)
class Hovercraft(System):
    """``x = [p1, p2, v1, v2]``: ``p+ = p + v``, ``v+ = (1 - drag) v + u``, ``|u_i| <= thrust``."""

    drag: float = 0.2
    thrust: float = 0.4

    n_x = 4
    n_u = 2
    state_names = ("p1", "p2", "v1", "v2")

    @property
    def u_min(self) -> tuple[float, ...]:  # type: ignore[override]
        return (-self.thrust, -self.thrust)

    @property
    def u_max(self) -> tuple[float, ...]:  # type: ignore[override]
        return (self.thrust, self.thrust)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        p, v = x[..., :2], x[..., 2:]
        return torch.cat([p + v, (1 - self.drag) * v + u], -1)

    def step_casadi(self, x: Any, u: Any) -> Any:
        return casadi.vertcat(x[:2] + x[2:], (1 - self.drag) * x[2:] + u)

    def track(self, x0: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Aim at the position planned two steps ahead (an initial guess for the solvers)."""
        p, v = x0[:, :2].copy(), x0[:, 2:].copy()
        T = positions.shape[1] - 1
        controls = np.empty((len(x0), T, 2))
        for k in range(T):
            want = positions[:, min(k + 2, T)] - p - v  # the velocity after this step
            u = np.clip(want - (1 - self.drag) * v, -self.thrust, self.thrust)
            controls[:, k] = u
            p, v = p + v, (1 - self.drag) * v + u
        return controls


@register_scenario("hovercraft_walls")
@dataclass(frozen=True)
class HovercraftWalls(Task):
    """Reach the goal box within 20 steps, never touching the walls (see the module)."""

    specification: str = "F[0,20] goal & G[0,20] !walls"
    system: Any = Hovercraft()
    horizon: int = 20
    initial: Table = Table({"low": [0.0, 0.0, 0.0, 0.0], "high": [1.5, 1.5, 0.0, 0.0]})
    regions: Table = Table({"goal": {"box": [[7.0, 7.0], [8.5, 8.5]]}})
    objects: Table = Table(
        {
            "walls": {
                "kind": "box",
                "count": 2,
                "center": [[2.5, 2.5], [6.0, 6.0]],
                "size": [[0.5, 1.5], [2.5, 2.5]],
                "clear_of": ["goal"],
                "start_clearance": 0.5,
                "obstacle": True,
            },
            "buoys": {"kind": "point", "count": 2, "center": [[0.0, 0.0], [9.0, 9.0]]},
        }
    )
    distance_to: str = "goal"
    guide: tuple[tuple[str, ...], ...] = (("goal",),)


TINY = {
    "scenario": {"name": "hovercraft_walls"},
    "solve": {"n": 16, "solver": "ipopt", "workers": 1},
    "cluster": {"n_landmarks": 8, "mds_dims": 4, "kmax": 3},
    "classify": {"epochs": 20},
    "train": {"n_train": 64, "epochs": 3, "batch_size": 16, "hidden": 16, "workers": 1},
    "evaluate": {"n_test": 32, "cases": 2, "simulate": False},
}


def main(out: str = "runs/custom-scenario") -> dict:
    """Every stage on the scenario at a tiny size; the accuracy of each policy."""
    import stlsynth
    from stlsynth.config import config_from_dict

    results = stlsynth.run(config_from_dict(TINY), out)
    return {name: m.accuracy for name, m in results["evaluate"].metrics.items()}


if __name__ == "__main__":
    print(main())
