"""A scenario of your own, in Python: a point mass that must reach a goal box within 15 steps
while never touching a disc placed at random between it and the goal.

A scenario is a frozen dataclass that subclasses :class:`stlsynth.scenarios.Scenario`; its
fields are the options a configuration may set. A configuration names it by import path:

    [scenario]
    name = "own_scenario:ReachAvoid"   # importable: run from this folder, or install it
    goal_size = 1.5

and every stage, the evaluation, the report and the export then serve it. Run
``python examples/own_scenario.py`` for a tiny end-to-end run in ``runs/own-scenario``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import casadi
import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.scenarios import Scenario
from stlsynth.stl import Box, Circle, parse
from stlsynth.systems import DoubleIntegrator
from stlsynth.validation import at_least, at_most, check_fields, option


@dataclass(frozen=True)
class ReachAvoid(Scenario):
    """Reach the goal box ``[4, 4] +- goal_size / 2`` within ``horizon`` steps, avoiding one
    disc of radius ``radius`` whose centre is drawn between the start and the goal.

    Parameters
    ----------
    horizon
        Steps ``T``.
    goal_size
        Side of the goal box.
    radius
        Radius of the disc.
    bound
        Bound on each acceleration component.
    """

    horizon: int = option(15, at_least(2), at_most(200))
    goal_size: float = option(1.5, at_least(0.1), at_most(10.0))
    radius: float = option(0.6, at_least(0.0), at_most(3.0))
    bound: float = option(0.3, at_least(0.01), at_most(10.0))
    gamma: float = option(0.01, at_least(0.0), at_most(1.0))
    system: DoubleIntegrator = field(init=False)

    name: ClassVar[str] = "reach_avoid"

    def __post_init__(self) -> None:
        check_fields(self, None)
        object.__setattr__(self, "system", DoubleIntegrator(2, self.bound))

    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        """Starts near the origin at rest; the disc's centre near the middle of the way."""
        x0 = np.zeros((n, 4))
        x0[:, :2] = rng.uniform(-0.5, 0.5, (n, 2))
        centre = rng.uniform(1.5, 2.5, (n, 2))
        params = np.concatenate([centre, np.full((n, 1), self.radius)], 1)[:, None, :]
        return Instances(x0, params, np.arange(n, dtype=np.int64))

    def spec(self, params: Any) -> Any:
        """``F[0,T] goal & G[0,T] !obs`` for discs ``params`` ((B, 1, 3), (1, 3) or CasADi)."""
        half = self.goal_size / 2
        goal = Box((4.0 - half, 4.0 - half), (4.0 + half, 4.0 + half))
        if isinstance(params, (casadi.SX, casadi.MX, casadi.DM)):
            disc = Circle(params[0, 0:2].T, params[0, 2])
        elif np.ndim(params) == 3:
            disc = Circle(params[:, 0, :2], params[:, 0, 2])
        else:
            disc = Circle(np.asarray(params)[0, :2], np.asarray(params)[0, 2])
        text = f"F[0,{self.horizon}] goal & G[0,{self.horizon}] !obs"
        return parse(text, predicates={"goal": goal, "obs": disc})

    def spec_text(self) -> str:
        return f"F[0,{self.horizon}] goal & G[0,{self.horizon}] !obs"

    def plot(self, ax: Any, params: np.ndarray | None = None) -> Any:
        """The goal (green) and, for an instance, its disc (grey)."""
        from matplotlib.patches import Circle as Disc
        from matplotlib.patches import Rectangle

        half = self.goal_size / 2
        ax.add_patch(Rectangle((4 - half, 4 - half), 2 * half, 2 * half, color="g", alpha=0.3))
        if params is not None:
            for cx, cy, r in np.asarray(params).reshape(-1, 3):
                ax.add_patch(Disc((cx, cy), r, color="0.5", alpha=0.6))
        ax.set_xlim(-1, 5.5)
        ax.set_ylim(-1, 5.5)
        ax.set_aspect("equal")
        return ax

    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``||u_k||`` (smoothed by ``eps`` under the square root)."""
        return torch.sqrt((u * u).sum(-1) + eps)

    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        return casadi.sqrt(casadi.sumsqr(u) + eps)


TINY = {
    "scenario": {"name": "own_scenario:ReachAvoid"},
    "solve": {"n": 16, "solver": "batched", "workers": 1, "batched": {"iterations": 60}},
    "cluster": {"n_landmarks": 8, "mds_dims": 4, "kmax": 3},
    "classify": {"epochs": 20},
    "train": {"n_train": 64, "epochs": 3, "batch_size": 16, "hidden": 16, "workers": 1},
    "evaluate": {"n_test": 32, "cases": 2, "simulate": False},
}


def main(out: str = "runs/own-scenario") -> dict:
    """Every stage on the scenario at a tiny size; the accuracy of each policy."""
    import sys
    from pathlib import Path

    import stlsynth
    from stlsynth.config import config_from_dict

    sys.path.insert(0, str(Path(__file__).parent))  # so that "own_scenario" imports
    results = stlsynth.run(config_from_dict(TINY), out)
    return {name: m.accuracy for name, m in results["evaluate"].metrics.items()}


if __name__ == "__main__":
    print(main())
