"""Batched trajectory optimisation in PyTorch, and a hybrid that polishes with IPOPT.

Thousands of instances, each from several starts, are optimised at once: the controls of
every (instance, start) pair are one row of a batch, normalised to ``[-1, 1]`` and kept there
by projection after each Adam step. The loss is the problem's objective with the smooth
robustness, whose temperature is annealed geometrically from ``temperature_start`` to
``temperature_end``; the best exact objective seen for each row is kept.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from stlsynth.errors import ConfigError
from stlsynth.scenarios import Scenario
from stlsynth.stl import Exact, Smooth, robustness
from stlsynth.systems import trajectory
from stlsynth.trajopt.common import random_controls
from stlsynth.trajopt.ipopt import IpoptOptions, IpoptSolver, _best
from stlsynth.trajopt.result import SolveResult, StartResult
from stlsynth.validation import FieldError, at_least, between, check_fields, option, positive

__all__ = ["BatchedOptions", "BatchedSolver", "HybridOptions", "HybridSolver"]


@dataclass(frozen=True)
class BatchedOptions:
    """Options of :class:`BatchedSolver`.

    Parameters
    ----------
    iterations
        Adam steps.
    lr
        Adam's learning rate on controls normalised to ``[-1, 1]``; cosine-decayed to 0.
    temperature_start, temperature_end
        Geometric annealing of the smooth robustness' temperature.
    control_eps
        ``eps`` under the square root of the control cost.
    heuristic_starts, zero_start, random_starts, random_scale
        The starts of each instance (as for IPOPT; all heuristic guesses are used).
    check_every
        Exact objective evaluated every this many steps to keep each row's best.
    chunk
        Instances optimised together (each with all its starts).
    dtype
        ``"float32"`` (fast) or ``"float64"``; results are always re-scored in float64.
    """

    iterations: int = option(1000, at_least(1))
    lr: float = option(0.05, positive())
    temperature_start: float = option(3.0, positive())
    temperature_end: float = option(30.0, positive())
    control_eps: float = option(1e-4, positive())
    heuristic_starts: bool = True
    zero_start: bool = True
    random_starts: int = option(2, at_least(0))
    random_scale: float = option(0.3, between(0, 1, lo_open=True))
    check_every: int = option(25, at_least(1))
    chunk: int = option(256, at_least(1))
    dtype: Literal["float32", "float64"] = "float32"

    def __post_init__(self) -> None:
        check_fields(self, "batched")
        if not (self.zero_start or self.heuristic_starts or self.random_starts):
            raise FieldError(
                "",
                "no starts enabled (zero, heuristic and random are all off)",
                "batched",
                colon=True,
            )


class BatchedSolver:
    """Adam on many instances and starts at once (see the module docstring).

    Parameters
    ----------
    scenario
        The problem family.
    options
        Solver options.
    """

    method = "batched"

    def __init__(self, scenario: Scenario, options: BatchedOptions = BatchedOptions()):
        self.scenario = scenario
        self.options = options

    def start_controls(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> tuple[np.ndarray, list[str], np.ndarray]:
        """The starts of every instance, one row each.

        Heuristic detours are kept only where their obstacle lies near the undetoured path
        (as for IPOPT), so instances have different numbers of starts.

        Returns
        -------
        tuple
            Instance of each row (R,), start names (R,), initial controls (R, T, n_u).
        """
        sc, opt = self.scenario, self.options
        b, T, nu = len(x0), sc.horizon, sc.system.n_u
        rows: list[int] = []
        names: list[str] = []
        parts: list[np.ndarray] = []
        if opt.heuristic_starts and hasattr(sc, "guess_waypoints"):
            g_names, wps, keep = sc.guess_waypoints(x0, params)
            xs = torch.as_tensor(x0)[:, None].expand(-1, len(g_names), -1)
            with torch.no_grad():
                guesses = sc.follow_waypoints(xs, torch.as_tensor(wps)).numpy()
            inst, start = np.nonzero(keep)
            rows += inst.tolist()
            names += [g_names[j] for j in start]
            parts.append(guesses[inst, start])
        if opt.zero_start:
            rows += list(range(b))
            names += ["zero"] * b
            parts.append(np.zeros((b, T, nu)))
        for i in range(opt.random_starts):
            rows += list(range(b))
            names += [f"random{i}"] * b
        if opt.random_starts:
            rand = np.stack(
                [
                    random_controls(sc.system, T, r, opt.random_starts, opt.random_scale)
                    for r in rngs
                ]
            )
            parts.append(rand.transpose(1, 0, 2, 3).reshape(-1, T, nu))
        rows_a = np.asarray(rows, dtype=np.int64)
        order = np.argsort(rows_a, kind="stable")  # group each instance's rows together
        u0 = np.concatenate(parts)[order]
        return rows_a[order], [names[k] for k in order], u0

    def optimise(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray, float]:
        """Optimise every start of every instance.

        Returns
        -------
        tuple
            Instance of each row (R,), start names (R,), best controls (R, T, n_u), their
            exact objectives (R,), and the wall time in seconds.
        """
        t0 = time.perf_counter()
        sc, opt = self.scenario, self.options
        dtype = torch.float32 if opt.dtype == "float32" else torch.float64
        rows, names, u0 = self.start_controls(x0, params, rngs)
        r = u0.shape[0]
        lo, hi = (t.to(dtype) for t in sc.system.u_bounds())
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        z = ((torch.as_tensor(u0, dtype=dtype) - mid) / half).clamp(-1, 1)
        z.requires_grad_(True)
        xs = torch.as_tensor(x0, dtype=dtype)[rows]
        ps = torch.as_tensor(params, dtype=dtype)[rows]
        spec = sc.spec(ps)
        spec64 = sc.spec(ps.double())
        adam = torch.optim.Adam([z], lr=opt.lr)
        best_obj = torch.full((r,), math.inf, dtype=torch.float64)
        best_u = (mid + half * z.detach()).double().clone()
        ratio = opt.temperature_end / opt.temperature_start

        def check() -> None:
            with torch.no_grad():
                u = (mid + half * z.detach()).double()
                X = trajectory(sc.system, xs.double(), u)
                obj = sc.objective(robustness(spec64, X, Exact()), sc.control_cost(u))
                better = obj < best_obj
                best_obj[better] = obj[better]
                best_u[better] = u[better]

        for it in range(opt.iterations):
            if it % opt.check_every == 0:
                check()
            frac = it / max(opt.iterations - 1, 1)
            k = opt.temperature_start * ratio**frac
            for group in adam.param_groups:
                group["lr"] = opt.lr * 0.5 * (1 + math.cos(math.pi * frac))
            u = mid + half * z
            X = trajectory(sc.system, xs, u)
            rho = robustness(spec, X, Smooth(k))
            loss = sc.objective(rho, sc.control_cost(u, opt.control_eps)).sum()
            adam.zero_grad(set_to_none=True)
            loss.backward()
            adam.step()
            with torch.no_grad():
                z.clamp_(-1, 1)
        check()
        return rows, names, best_u.numpy(), best_obj.numpy(), time.perf_counter() - t0

    def solve_batch(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> list[SolveResult]:
        """Solve instances ``x0`` (B, n_x), ``params`` (B, N_obs, 3), in chunks.

        ``rngs`` holds one generator per instance (for its random starts).
        """
        out: list[SolveResult] = []
        its = self.options.iterations
        for lo in range(0, len(x0), self.options.chunk):
            sl = slice(lo, lo + self.options.chunk)
            rows, names, u, _, elapsed = self.optimise(x0[sl], params[sl], rngs[sl])
            per = elapsed / (rows.max() + 1)
            for i in range(rows.max() + 1):
                mine = np.nonzero(rows == i)[0]
                candidates = [(names[j], u[j], "adam", its) for j in mine]
                records = [[names[j], "adam", its, per / len(mine)] for j in mine]
                out.append(
                    _best(
                        self.scenario,
                        x0[sl][i],
                        params[sl][i],
                        candidates,
                        records,
                        per,
                        self.method,
                    )
                )
        return out


@dataclass(frozen=True)
class HybridOptions:
    """Options of :class:`HybridSolver`: the batched screening, the IPOPT polish, and how
    many of each instance's best batched candidates (``polish``) IPOPT starts from."""

    batched: BatchedOptions = field(default_factory=lambda: BatchedOptions(iterations=400))
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)
    polish: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.polish, int) or self.polish < 1:
            raise ConfigError(f"hybrid.polish must be an integer >= 1, got {self.polish!r}")


class HybridSolver:
    """Batched screening, then IPOPT from each instance's ``polish`` best candidates.

    The kept solution is the best exact objective among the batched candidates and the
    polished ones, so polishing never makes a result worse.
    """

    method = "hybrid"

    def __init__(self, scenario: Scenario, options: HybridOptions = HybridOptions()):
        self.scenario = scenario
        self.options = options
        self.batched = BatchedSolver(scenario, options.batched)
        self.ipopt = IpoptSolver(scenario, options.ipopt)

    def solve_batch(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> list[SolveResult]:
        """Solve instances ``x0`` (B, n_x), ``params`` (B, N_obs, 3)."""
        out: list[SolveResult] = []
        chunk = self.options.batched.chunk
        its = self.options.batched.iterations
        for lo in range(0, len(x0), chunk):
            sl = slice(lo, lo + chunk)
            rows, names, u, obj, elapsed = self.batched.optimise(x0[sl], params[sl], rngs[sl])
            per = elapsed / (rows.max() + 1)
            for i in range(rows.max() + 1):
                mine = np.nonzero(rows == i)[0]
                order = mine[np.argsort(obj[mine], kind="stable")][: self.options.polish]
                guesses = {f"{names[j]}>ipopt": u[j] for j in order}
                polished = self.ipopt.solve(x0[sl][i], params[sl][i], guesses=guesses)
                j = int(order[0])
                screened = StartResult(names[j], "adam", its, per, float(obj[j]))
                if polished.failed or obj[j] < polished.objective:
                    keep = _best(
                        self.scenario,
                        x0[sl][i],
                        params[sl][i],
                        [(names[j], u[j], "adam", its)],
                        [[names[j], "adam", its, per]],
                        per,
                        self.method,
                    )
                else:
                    keep = polished
                out.append(
                    dataclasses.replace(
                        keep,
                        method=self.method,
                        solve_time=per + polished.solve_time,
                        starts=(screened, *polished.starts),
                    )
                )
        return out
