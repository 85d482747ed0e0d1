"""Throughput of STL robustness: stlsynth against RTAMT and stlcg++ in the same process.

The paper's specification (docs/scenario.md, T = 25) on B random vehicle trajectories with
per-instance obstacles; exact and smooth (log-sum-exp, k = 20) semantics, forward and
forward+backward. Prints one JSON line per measurement with throughput in trajectories/s and
the ratio to each baseline measured in the same run.

RTAMT evaluates one trajectory at a time, so it loops over (a subset of) the batch, and it is
given the predicate values precomputed (it has no disc or box predicates); stlcg++ gets the
raw states and obstacle parameters and runs under ``torch.vmap`` as its authors recommend.
Exact values agree to rounding. Smooth values differ from stlcg++'s by definition, not by
error: stlsynth also smooths the min inside a box predicate and its And/Or are n-ary, while
stlcg++ nests binary log-sum-exps over an exact box.

Run: ``python benchmarks/bench_robustness.py [--sizes 1 100 10000] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from stlsynth.stl import Box, Circle, Exact, Smooth, parse, robustness

T = 25
GOAL = ((6.0, 14.0), (10.0, 16.0))
TRANSIT1 = ((0.0, 7.0), (3.0, 10.0))
TRANSIT2 = ((13.0, 7.0), (16.0, 10.0))
TEMPERATURE = 20.0


def vehicle_trajectories(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random controls rolled through the paper's vehicle: states (B, T+1, 5), obstacles
    (B, 2, 3)."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack(
        [
            2 + 10 * u(batch),
            1 + u(batch),
            math.pi * (2 * u(batch) - 1),
            0.5 + 0.5 * u(batch),
            torch.zeros(batch, dtype=torch.float64),
        ],
        dim=-1,
    )
    controls = torch.stack([4 * u(batch, T) - 2, 20 * u(batch, T) - 10], dim=-1)
    states = [x]
    for k in range(T):
        p1, p2, th, v, om = x.unbind(-1)
        f, tau = controls[:, k].unbind(-1)
        x = torch.stack(
            [p1 + v * torch.cos(th), p2 + v * torch.sin(th), th + om, v + f / 10, om + tau / 100],
            -1,
        )
        states.append(x)
    obstacles = torch.stack(
        [2 + 12 * u(batch, 2), 3 + 11 * u(batch, 2), 1.5 + 0.5 * u(batch, 2)], dim=-1
    )
    return torch.stack(states, 1), obstacles


def stlsynth_spec(obstacles: torch.Tensor):
    preds = {
        "goal": Box(*GOAL),
        "transit1": Box(*TRANSIT1),
        "transit2": Box(*TRANSIT2),
        "obs1": Circle(obstacles[:, 0, :2], obstacles[:, 0, 2]),
        "obs2": Circle(obstacles[:, 1, :2], obstacles[:, 1, 2]),
    }
    text = (
        f"(F[0,{T}] transit1 | F[0,{T}] transit2) & F[0,{T}] goal & G[0,{T}] !obs1 & G[0,{T}] !obs2"
    )
    return parse(text, predicates=preds)


def _box_h(p: torch.Tensor, box) -> torch.Tensor:
    lo = torch.tensor(box[0], dtype=p.dtype)
    hi = torch.tensor(box[1], dtype=p.dtype)
    return torch.cat([p - lo, hi - p], -1).amin(-1)


def stlcg_spec():
    """The same formula in stlcg++; its signal is [p1, p2, c11, c12, r1, c21, c22, r2]."""
    import stlcgpp.formula as sf

    def pred(name, fn):
        return sf.Predicate(name, fn) > 0.0

    goal = pred("goal", lambda s: _box_h(s[..., :2], GOAL))
    t1 = pred("t1", lambda s: _box_h(s[..., :2], TRANSIT1))
    t2 = pred("t2", lambda s: _box_h(s[..., :2], TRANSIT2))
    free1 = pred("free1", lambda s: (s[..., :2] - s[..., 2:4]).norm(dim=-1) - s[..., 4])
    free2 = pred("free2", lambda s: (s[..., :2] - s[..., 5:7]).norm(dim=-1) - s[..., 7])
    iv = [0, T]
    return sf.And(
        sf.And(
            sf.Or(sf.Eventually(t1, interval=iv), sf.Eventually(t2, interval=iv)),
            sf.Eventually(goal, interval=iv),
        ),
        sf.And(sf.Always(free1, interval=iv), sf.Always(free2, interval=iv)),
    )


def _time(fn, repeats: int) -> float:
    fn()  # warm up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure_stlsynth(states, obstacles, semantics, backward, repeats):
    spec = stlsynth_spec(obstacles)

    def run():
        s = states.detach().requires_grad_(backward)
        r = robustness(spec, s, semantics)
        if backward:
            r.sum().backward()
        return r

    return _time(run, repeats), run().detach()


def measure_stlcg(states, obstacles, semantics, backward, repeats):
    phi = stlcg_spec()
    b = states.shape[0]
    params = obstacles.reshape(b, 1, 6).expand(b, T + 1, 6)
    signal = torch.cat([states[..., :2], params], -1)
    kwargs = (
        {"approx_method": "true"}
        if isinstance(semantics, Exact)
        else {"approx_method": "logsumexp", "temperature": TEMPERATURE}
    )
    batched = torch.vmap(lambda s: phi.robustness(s, **kwargs))

    def run():
        s = signal.detach().requires_grad_(backward)
        r = batched(s)
        if backward:
            r.sum().backward()
        return r

    return _time(run, repeats), run().detach()


def measure_rtamt(states, obstacles, count):
    import rtamt

    spec = rtamt.StlDiscreteTimeSpecification()
    for name in ("goal", "t1", "t2", "f1", "f2"):
        spec.declare_var(name, "float")
    spec.spec = (
        f"((eventually[0:{T}](t1 > 0) or eventually[0:{T}](t2 > 0)) and "
        f"eventually[0:{T}](goal > 0)) and (always[0:{T}](f1 > 0) and always[0:{T}](f2 > 0))"
    )
    spec.parse()
    p = states[:count, :, :2]
    obs = obstacles[:count]
    channels = {
        "goal": _box_h(p, GOAL),
        "t1": _box_h(p, TRANSIT1),
        "t2": _box_h(p, TRANSIT2),
        "f1": (p - obs[:, None, 0, :2]).norm(dim=-1) - obs[:, None, 0, 2],
        "f2": (p - obs[:, None, 1, :2]).norm(dim=-1) - obs[:, None, 1, 2],
    }
    channels = {k: v.numpy() for k, v in channels.items()}
    out = np.empty(count)
    t0 = time.perf_counter()
    for i in range(count):
        data = {"time": list(range(T + 1))}
        data.update({k: v[i].tolist() for k, v in channels.items()})
        out[i] = spec.evaluate(data)[0][1]
    return time.perf_counter() - t0, torch.from_numpy(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 100, 10_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rtamt-max", type=int, default=300, help="trajectories RTAMT runs")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for b in args.sizes:
        states, obstacles = (t.float() for t in vehicle_trajectories(b))
        n_rt = min(b, args.rtamt_max)
        rt_time, rt_values = measure_rtamt(states, obstacles, n_rt)
        rt_rate = n_rt / rt_time
        for semantics in (Exact(), Smooth(TEMPERATURE)):
            for backward in (False, True):
                ours_t, ours_v = measure_stlsynth(
                    states, obstacles, semantics, backward, args.repeats
                )
                cg_t, cg_v = measure_stlcg(states, obstacles, semantics, backward, args.repeats)
                ours_rate, cg_rate = b / ours_t, b / cg_t
                row = {
                    "bench": "robustness",
                    "batch": b,
                    "semantics": "exact"
                    if isinstance(semantics, Exact)
                    else f"smooth(k={TEMPERATURE:g})",
                    "pass": "forward+backward" if backward else "forward",
                    "threads": args.threads,
                    "stlsynth_traj_per_s": round(ours_rate, 1),
                    "stlcgpp_traj_per_s": round(cg_rate, 1),
                    "ratio_vs_stlcgpp": round(ours_rate / cg_rate, 2),
                    "max_abs_diff_vs_stlcgpp": float((ours_v - cg_v).abs().max()),
                }
                if isinstance(semantics, Exact) and not backward:
                    row["rtamt_traj_per_s"] = round(rt_rate, 1)
                    row["rtamt_trajectories_timed"] = n_rt
                    row["ratio_vs_rtamt"] = round(ours_rate / rt_rate, 1)
                    row["max_abs_diff_vs_rtamt"] = float((ours_v[:n_rt] - rt_values).abs().max())
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
