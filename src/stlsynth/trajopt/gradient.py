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

import numpy as np
import torch

from stlsynth.options import BatchedOptions, IpoptOptions
from stlsynth.scenarios import Scenario
from stlsynth.stl import Exact, Smooth, robustness
from stlsynth.systems import trajectory
from stlsynth.trajopt.common import Solver, random_controls
from stlsynth.trajopt.ipopt import IpoptSolver
from stlsynth.trajopt.result import SolveResult, StartResult, best_result, failed_result
from stlsynth.validation import at_least, check_fields, option

__all__ = ["BatchedSolver", "HybridOptions", "HybridSolver", "Screening"]


@dataclass(frozen=True)
class Screening:
    """What the batched optimisation found for one instance, one entry per start.

    Attributes
    ----------
    starts
        Names of the instance's starts (S,); empty when it has none.
    U
        Each start's best controls, shape (S, T, n_u).
    objective
        Their exact objectives, shape (S,).
    solve_time
        The instance's share of the wall time of its chunk, in seconds.
    """

    starts: tuple[str, ...]
    U: np.ndarray
    objective: np.ndarray
    solve_time: float


class BatchedSolver(Solver):
    """Adam on many instances and starts at once (see the module docstring).

    Constructed as :class:`~stlsynth.trajopt.common.Solver`, with :class:`BatchedOptions`.
    """

    method = "batched"

    def __init__(self, scenario: Scenario, options: BatchedOptions = BatchedOptions()):
        super().__init__(scenario, options)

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
        if opt.heuristic_starts:
            g_names, guesses, keep = sc.batch_guesses(x0, params)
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
        u0 = np.concatenate(parts)[order] if parts else np.zeros((0, T, nu))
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
        if r == 0:
            return rows, names, u0, np.zeros(0), time.perf_counter() - t0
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
            k, lr = _annealed(opt, it)
            for group in adam.param_groups:
                group["lr"] = lr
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

    def screen(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> list[Screening]:
        """Optimise instances ``x0`` (B, n_x), ``params`` (B, N_rows, width), in chunks.

        ``rngs`` holds one generator per instance (for its random starts).

        Returns
        -------
        list of Screening
            One per instance, in order.
        """
        out: list[Screening] = []
        for lo in range(0, len(x0), self.options.chunk):
            sl = slice(lo, lo + self.options.chunk)
            rows, names, u, obj, elapsed = self.optimise(x0[sl], params[sl], rngs[sl])
            n = len(x0[sl])
            for i in range(n):
                mine = np.nonzero(rows == i)[0]
                out.append(
                    Screening(tuple(names[j] for j in mine), u[mine], obj[mine], elapsed / n)
                )
        return out

    def solve_batch(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> list[SolveResult]:
        """Solve instances ``x0`` (B, n_x), ``params`` (B, N_rows, width), in chunks.

        ``rngs`` holds one generator per instance (for its random starts). An instance
        without starts is recorded as failed (``"error: no starts"``).
        """
        its = self.options.iterations
        out: list[SolveResult] = []
        for i, found in enumerate(self.screen(x0, params, rngs)):
            share = found.solve_time / max(len(found.starts), 1)
            controls = dict(zip(found.starts, found.U))
            starts = [StartResult(n, "adam", its, share, math.inf) for n in found.starts]
            out.append(
                best_result(
                    self.scenario, x0[i], params[i], controls, starts, found.solve_time, self.method
                )
            )
        return out


def _annealed(opt: BatchedOptions, it: int) -> tuple[float, float]:
    """The smooth robustness' temperature and Adam's learning rate at step ``it``: geometric
    from ``temperature_start`` to ``temperature_end``, and cosine from ``lr`` to 0."""
    frac = it / max(opt.iterations - 1, 1)
    ratio = opt.temperature_end / opt.temperature_start
    return opt.temperature_start * ratio**frac, opt.lr * 0.5 * (1 + math.cos(math.pi * frac))


@dataclass(frozen=True)
class HybridOptions:
    """Options of :class:`HybridSolver`: the batched screening, the IPOPT polish, and how
    many of each instance's best batched candidates (``polish``) IPOPT starts from."""

    batched: BatchedOptions = field(default_factory=lambda: BatchedOptions(iterations=400))
    ipopt: IpoptOptions = field(default_factory=IpoptOptions)
    polish: int = option(2, at_least(1))

    def __post_init__(self) -> None:
        check_fields(self, "hybrid")


class HybridSolver(Solver):
    """Batched screening, then IPOPT from each instance's ``polish`` best candidates.

    Constructed as :class:`~stlsynth.trajopt.common.Solver`, with :class:`HybridOptions`.
    The kept solution is the best exact objective among the batched candidates and the
    polished ones, so polishing never makes a result worse.
    """

    method = "hybrid"

    def __init__(self, scenario: Scenario, options: HybridOptions = HybridOptions()):
        super().__init__(scenario, options)
        self.batched = BatchedSolver(scenario, options.batched)
        self.ipopt = IpoptSolver(scenario, options.ipopt)

    def solve_batch(
        self, x0: np.ndarray, params: np.ndarray, rngs: list[np.random.Generator]
    ) -> list[SolveResult]:
        """Solve instances ``x0`` (B, n_x), ``params`` (B, N_rows, width).

        ``rngs`` holds one generator per instance (for its random starts). An instance
        without starts is recorded as failed (``"error: no starts"``).
        """
        found = self.batched.screen(x0, params, rngs)
        return [self.polish_instance(x0[i], params[i], f) for i, f in enumerate(found)]

    def polish_instance(self, x0: np.ndarray, params: np.ndarray, found: Screening) -> SolveResult:
        """IPOPT from the best screened starts of one instance; the better of both is kept.

        Parameters
        ----------
        x0, params
            The instance: initial state (n_x,) and obstacles (N_rows, width).
        found
            Its batched screening.
        """
        if not found.starts:
            return failed_result(self.scenario, self.method, "error: no starts", found.solve_time)
        its, per = self.options.batched.iterations, found.solve_time
        order = np.argsort(found.objective, kind="stable")[: self.options.polish]
        guesses = {f"{found.starts[j]}>ipopt": found.U[j] for j in order}
        polished = self.ipopt.solve(x0, params, guesses=guesses)
        j = int(order[0])
        name, objective = found.starts[j], float(found.objective[j])
        keep = polished
        if polished.failed or objective < polished.objective:
            start = StartResult(name, "adam", its, per, math.inf)
            keep = best_result(
                self.scenario, x0, params, {name: found.U[j]}, [start], per, self.method
            )
        return dataclasses.replace(
            keep,
            method=self.method,
            solve_time=per + polished.solve_time,
            starts=(StartResult(name, "adam", its, per, objective), *polished.starts),
        )
