"""STL basics: the paper's specification, its exact and smooth robustness on a batch of
vehicle-like paths, a gradient, and the same value from CasADi.

Run: ``python examples/stl_basics.py`` (``make demo``).
"""

from __future__ import annotations

import casadi
import torch

from stlsynth.stl import Box, Circle, Exact, Smooth, parse, robustness, satisfied, to_casadi


def main(batch: int = 4, horizon: int = 25) -> dict:
    """Build the spec, evaluate it on ``batch`` straight-line paths, and return the numbers."""
    torch.manual_seed(0)
    obstacles = torch.tensor([[8.0, 8.0, 1.5], [3.5, 13.5, 1.5]])  # rows: c1, c2, r
    predicates = {
        "goal": Box((6.0, 14.0), (10.0, 16.0)),
        "transit1": Box((0.0, 7.0), (3.0, 10.0)),
        "transit2": Box((13.0, 7.0), (16.0, 10.0)),
        "obs1": Circle(obstacles[0, :2], obstacles[0, 2]),
        "obs2": Circle(obstacles[1, :2], obstacles[1, 2]),
    }
    text = (
        f"(F[0,{horizon}] transit1 | F[0,{horizon}] transit2) & F[0,{horizon}] goal"
        f" & G[0,{horizon}] !obs1 & G[0,{horizon}] !obs2"
    )
    spec = parse(text, predicates=predicates)

    # Paths from (8, 1.5) through a transit-region centre to the goal, with noise.
    start = torch.tensor([8.0, 1.5])
    via = torch.tensor([[1.5, 8.5], [14.5, 8.5]])[torch.arange(batch) % 2]
    goal = torch.tensor([8.0, 15.0])
    s = torch.linspace(0, 1, horizon + 1)[None, :, None]
    first = start + (via[:, None, :] - start) * (2 * s).clamp(max=1)
    path = first + (goal - via[:, None, :]) * (2 * s - 1).clamp(min=0)
    path = path + 0.1 * torch.randn(batch, horizon + 1, 2)
    path.requires_grad_(True)

    exact = robustness(spec, path, Exact())
    smooth = robustness(spec, path, Smooth(temperature=20.0))
    smooth.sum().backward()
    traj = casadi.SX.sym("X", horizon + 1, 2)
    f = casadi.Function("rho", [traj], [to_casadi(spec, traj, Exact())])
    from_casadi = [float(f(p.detach().numpy())) for p in path]
    return {
        "spec": str(spec),
        "exact": exact.tolist(),
        "smooth": smooth.tolist(),
        "casadi_exact": from_casadi,
        "satisfied": satisfied(spec, path).tolist(),
        "grad_norm": path.grad.norm(dim=(1, 2)).tolist(),
    }


if __name__ == "__main__":
    out = main()
    print("specification:", out["spec"])
    print(f"{'path':>4} {'exact':>9} {'smooth(20)':>11} {'casadi':>9} {'|grad|':>8}  satisfied")
    rows = zip(out["exact"], out["smooth"], out["casadi_exact"], out["grad_norm"], out["satisfied"])
    for i, (e, sm, c, g, ok) in enumerate(rows):
        print(f"{i:>4} {e:>9.4f} {sm:>11.4f} {c:>9.4f} {g:>8.3f}  {ok}")
