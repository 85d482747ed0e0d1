"""Controller training speed and the effect of the batch size, on reach_via_transit.

1. Throughput of training steps (rollout of T = 25 steps through the vehicle, smooth
   robustness, control cost, backward, Adam) in instance rollouts per second at batch 8, 64
   and 256, for an LSTM controller of 32 units (paper Table III).
2. The time of one epoch at N_train = 48 000: measured at batch 256, and at batch 8 from the
   measured throughput (labelled as such), and the paper-scale training time this implies
   (the clustered controllers share the 48 000 instances, plus the single one: 2 x 30 epochs).
3. The exact fraction satisfied on held-out instances after the same epochs at batch 8, 64
   and 256, at the paper's learning rate (0.01) and at 0.003 (same seed).
4. Candidate rollout kernels against today's eager rollout, at batch 64 and 256, in the
   same process: ``torch.compile`` of the closed-loop rollout (controller and system over
   the horizon; the robustness stays eager, since its parameter checks read tensor values
   and break the graph), with its compile time, its ``speedup`` and the largest gradient
   difference from eager (float32 rounding). Then the grouped candidate: ``--group``
   controllers of the same architecture trained as one batch (``torch.func.vmap`` over
   their stacked weights, each at batch 64 of its own instances, an LSTM cell
   written in elementwise operations since ``vmap`` has no rule for the fused one), eager
   and compiled, in rollouts per second of all controllers together against one
   controller's eager rollouts per second, with the largest gradient difference from the
   controllers' separate eager gradients; then, as the stages run (two worker processes at
   once, one thread each), two compiled groups of half as many controllers against two
   compiled controllers. Where a step's time goes: milliseconds of the compiled rollout's
   forward, the eager loss, the backward, the clipping and Adam. Last, the ceiling: the
   matrix-product FLOPs of one training step per rollout (``torch.utils.flop_counter``), and
   the rollouts per second a step would reach if it did nothing but those products, at the
   rate measured for the LSTM step's product (batch x 54 by 54 x 128) and for a 512 x 512
   product, on the same thread.

5. Time to accuracy (``--time-to-accuracy``): the single RNN of the quick configuration
   (N_train = 8 000, LSTM of 64, 30 epochs at batch 64, lr 0.003 cosine) trained under
   several schedules, each from ``--seeds`` seeds (initial weights and shuffles), the
   held-out fraction satisfied (1 000 instances, exact robustness) after every epoch
   against the wall seconds of training so far (compilation included, the held-out
   scoring not). One ``time_to_accuracy`` line per epoch, seed and schedule, then a
   ``time_to_accuracy_summary`` line per schedule: each seed's seconds to reach 95% of
   today's mean final held-out fraction, and the final fraction's mean and range;
   ``--figure PATH`` draws the mean curves and the ranges. ``--only LABEL`` (repeatable)
   runs those schedules alone, against ``--target``.

Run: ``python benchmarks/bench_train.py [--n-compare 4000] [--epochs-compare 10]
[--device cpu|cuda] [--kernels-only | --time-to-accuracy [--figure PATH]]`` (``cuda``:
every measurement on the GPU, where torch sees one; ``--kernels-only``: item 4 alone;
``--time-to-accuracy``: item 5 alone).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from stlsynth.models import RNNController, rollout
from stlsynth.options import ControllerOptions
from stlsynth.scenarios import ReachViaTransit
from stlsynth.stl import Smooth, robustness
from stlsynth.training import fit_controller


def throughput(
    sc: ReachViaTransit, batch: int, steps: int, device: str = "cpu", kernel: str = "eager"
) -> float:
    """Instance rollouts per second of full training steps at ``batch`` on ``device``;
    ``kernel``: ``"eager"`` (today's rollout) or ``"compile"`` (``torch.compile`` of it)."""
    inst = sc.instances(0, "bench", range(batch))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32, device=device)
    p = torch.as_tensor(inst.params, dtype=torch.float32, device=device)
    torch.manual_seed(0)
    veh = sc.system
    ctl = RNNController(
        5, 2, veh.u_min, veh.u_max, angle_dims=veh.angle_dims, heading_dim=veh.heading_dim
    )
    ctl.to(device).fit_normalization(x0, p)
    opt = torch.optim.Adam(ctl.parameters(), lr=1e-2)
    spec = sc.spec(p)

    def closed_loop(x0: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return rollout(ctl, sc.system, x0, p, sc.horizon)

    roll = torch.compile(closed_loop) if kernel == "compile" else closed_loop

    def step() -> None:
        X, U = roll(x0, p)
        loss = (
            -robustness(spec, X, Smooth(10.0)).mean() + sc.gamma * sc.control_cost(U, 1e-4).mean()
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ctl.parameters(), 1.0)
        opt.step()

    def done() -> None:  # CUDA runs asynchronously: wait for it before reading the clock
        if device == "cuda":
            torch.cuda.synchronize()

    for _ in range(3):
        step()
    done()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    done()
    return batch * steps / (time.perf_counter() - t0)


def kernel_comparison(sc: ReachViaTransit, batch: int, steps: int, device: str) -> dict:
    """Eager and compiled training throughput at ``batch``, alternated in one process,
    with the compile time and the largest gradient difference between the two."""
    t0 = time.perf_counter()
    throughput(sc, batch, 1, device, "compile")  # compiles (and warms) the kernel
    compile_s = time.perf_counter() - t0
    eager = max(throughput(sc, batch, steps, device) for _ in range(2))
    compiled = max(throughput(sc, batch, steps, device, "compile") for _ in range(2))
    return {
        "bench": "train_kernel",
        "batch": batch,
        "device": device,
        "baseline": "eager rollout",
        "candidate": "torch.compile(rollout)",
        "eager_rollouts_per_s": round(eager, 1),
        "candidate_rollouts_per_s": round(compiled, 1),
        "speedup": round(compiled / eager, 2),
        "compile_s": round(compile_s, 1),
        "max_grad_difference": gradient_difference(sc, batch, device),
    }


def gradient_difference(sc: ReachViaTransit, batch: int, device: str) -> float:
    """The largest difference between the eager and compiled loss gradients, same weights."""
    inst = sc.instances(0, "bench", range(batch))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32, device=device)
    p = torch.as_tensor(inst.params, dtype=torch.float32, device=device)
    torch.manual_seed(0)
    ctl = RNNController.for_system(sc.system, ControllerOptions(seed=0), p.shape[2]).to(device)
    ctl.fit_normalization(x0, p)
    spec = sc.spec(p)

    def grads(roll) -> list[torch.Tensor]:
        X, U = roll(ctl, sc.system, x0, p, sc.horizon)
        loss = (
            -robustness(spec, X, Smooth(10.0)).mean() + sc.gamma * sc.control_cost(U, 1e-4).mean()
        )
        return torch.autograd.grad(loss, list(ctl.parameters()))

    eager, compiled = grads(rollout), grads(torch.compile(rollout))
    return max(float((a - b).abs().max()) for a, b in zip(eager, compiled, strict=True))


class ExplicitLSTMCell(torch.nn.LSTMCell):
    """``nn.LSTMCell`` in elementwise operations (same parameters): ``torch.func.vmap`` has
    no batching rule for the fused ``lstm_cell``."""

    def forward(self, inp: torch.Tensor, hx: tuple[torch.Tensor, torch.Tensor]) -> tuple:
        h, c = hx
        gates = inp @ self.weight_ih.T + self.bias_ih + h @ self.weight_hh.T + self.bias_hh
        i, f, g, o = gates.chunk(4, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c


class ClosedLoop(torch.nn.Module):
    """A controller's rollout over the scenario's horizon as a module's forward."""

    def __init__(self, controller: RNNController, sc: ReachViaTransit):
        super().__init__()
        self.controller, self.sc = controller, sc

    def forward(self, x0: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return rollout(self.controller, self.sc.system, x0, p, self.sc.horizon)


def grouped_rollout(controllers: list[RNNController], sc: ReachViaTransit) -> tuple:
    """``(roll, leaves)``: ``roll(X0 (K, B, n_x), P (K, B, rows, width))`` gives the K
    controllers' ``(X, U)`` (K, B, ...) as one vmapped batch; ``leaves`` are their stacked
    weights (K, ...), the tensors to train."""
    params, buffers = torch.func.stack_module_state(controllers)
    base = copy.deepcopy(controllers[0]).to("meta")
    base.cell = ExplicitLSTMCell(base.cell.input_size, base.cell.hidden_size, device="meta")
    loop = ClosedLoop(base, sc)
    pr = {f"controller.{k}": v for k, v in params.items()}
    bu = {f"controller.{k}": v for k, v in buffers.items()}

    def one(a: dict, b: dict, x0: torch.Tensor, p: torch.Tensor) -> tuple:
        return torch.func.functional_call(loop, (a, b), (x0, p))

    def roll(X0: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.func.vmap(one)(pr, bu, X0, P)

    return roll, list(params.values())


def grouped_setup(sc: ReachViaTransit, batch: int, k: int) -> tuple:
    """K seeded controllers, their (K, batch) instances and the batched formula."""
    inst = sc.instances(0, "bench", range(batch * k))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    p = torch.as_tensor(inst.params, dtype=torch.float32)
    controllers = []
    for seed in range(k):
        torch.manual_seed(seed)
        ctl = RNNController.for_system(sc.system, ControllerOptions(seed=seed), p.shape[2])
        ctl.fit_normalization(x0, p)
        controllers.append(ctl)
    shaped = (x0.reshape(k, batch, -1), p.reshape(k, batch, *p.shape[1:]))
    return controllers, shaped, sc.spec(p)


def grouped_loss(sc: ReachViaTransit, spec, X: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    """The sum over controllers of each one's mean training loss: each controller's weights
    get the gradient of its own mean loss."""
    k, b = X.shape[:2]
    flat_x, flat_u = X.reshape(k * b, *X.shape[2:]), U.reshape(k * b, *U.shape[2:])
    loss = -robustness(spec, flat_x, Smooth(10.0)) + sc.gamma * sc.control_cost(flat_u, 1e-4)
    return loss.reshape(k, b).mean(1).sum()


def clip_per_controller(leaves: list[torch.Tensor], max_norm: float) -> None:
    """``clip_grad_norm_`` applied to each controller's slice (dim 0) of the stacked grads."""
    norms = sum(g.grad.flatten(1).pow(2).sum(1) for g in leaves).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in leaves:
        g.grad.mul_(scale.view(-1, *([1] * (g.ndim - 1))))


def grouped_throughput(
    sc: ReachViaTransit, batch: int, k: int, steps: int, kernel: str
) -> tuple[float, float]:
    """Rollouts per second (all K controllers) of grouped training steps on the CPU, best of
    two timings, and the seconds of the first step (the compilation, when compiled)."""
    controllers, (X0, P), spec = grouped_setup(sc, batch, k)
    roll, leaves = grouped_rollout(controllers, sc)
    roll = torch.compile(roll) if kernel == "compile" else roll
    opt = torch.optim.Adam(leaves, lr=1e-2)

    def step() -> None:
        loss = grouped_loss(sc, spec, *roll(X0, P))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        clip_per_controller(leaves, 1.0)
        opt.step()

    t0 = time.perf_counter()
    step()
    first_s = time.perf_counter() - t0
    for _ in range(2):
        step()
    rates = []
    for _ in range(2):
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        rates.append(batch * k * steps / (time.perf_counter() - t0))
    return max(rates), first_s


def grouped_gradient_difference(sc: ReachViaTransit, batch: int, k: int) -> float:
    """The largest difference between the grouped gradients and each controller's own."""
    controllers, (X0, P), spec = grouped_setup(sc, batch, k)
    roll, leaves = grouped_rollout(controllers, sc)
    grouped = torch.autograd.grad(grouped_loss(sc, spec, *roll(X0, P)), leaves)
    worst = 0.0
    for i, ctl in enumerate(controllers):
        X, U = rollout(ctl, sc.system, X0[i], P[i], sc.horizon)
        own = grouped_loss(sc, sc.spec(P[i]), X[None], U[None])
        for a, g in zip(torch.autograd.grad(own, list(ctl.parameters())), grouped, strict=True):
            worst = max(worst, float((a - g[i]).abs().max()))
    return worst


def grouped_comparison(sc: ReachViaTransit, batch: int, k: int, steps: int) -> dict:
    """Grouped training of ``k`` controllers, eager and compiled, against one controller's
    eager training, in one process on the CPU."""
    single = max(throughput(sc, batch, steps) for _ in range(2))
    eager, _ = grouped_throughput(sc, batch, k, steps, "eager")
    compiled, compile_s = grouped_throughput(sc, batch, k, steps, "compile")
    return {
        "bench": "train_kernel_grouped",
        "batch": batch,
        "controllers": k,
        "baseline": "one controller, eager rollout",
        "baseline_rollouts_per_s": round(single, 1),
        "grouped_eager_rollouts_per_s": round(eager, 1),
        "grouped_compiled_rollouts_per_s": round(compiled, 1),
        "speedup_eager": round(eager / single, 2),
        "speedup_compiled": round(compiled / single, 2),
        "compile_s": round(compile_s, 1),
        "max_grad_difference": grouped_gradient_difference(sc, batch, k),
    }


def paired_rates(k: int, barrier, rounds: int = 3) -> list[tuple[float, float]]:
    """One of two worker processes of :func:`grouped_on_two_cores`, on one thread: per round,
    the rollouts per second of one compiled controller, then of a compiled group of ``k``,
    each timed once both workers are ready (both kernels compiled first)."""
    torch.set_num_threads(1)
    sc = ReachViaTransit()

    def one(steps: int) -> float:
        return throughput(sc, 64, steps, "cpu", "compile")

    def group(steps: int) -> float:
        return grouped_throughput(sc, 64, k, steps, "compile")[0]

    one(1)  # compile (and warm) both kernels first
    group(1)
    rates = []
    for _ in range(rounds):
        barrier.wait()
        single = one(200)
        barrier.wait()
        rates.append((single, group(100 // k)))
    return rates


def grouped_on_two_cores(k: int) -> dict:
    """Two worker processes at once, one thread each, as the stages run them: each with one
    compiled controller against each with a compiled group of ``k``, alternated; the best
    round's total of each."""
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(2, mp_context=context) as pool:
        barrier = manager.Barrier(2)
        first, second = pool.map(paired_rates, [k, k], [barrier, barrier])
    totals = [(a[0] + b[0], a[1] + b[1]) for a, b in zip(first, second, strict=True)]
    baseline, candidate = max(t[0] for t in totals), max(t[1] for t in totals)
    return {
        "bench": "train_kernel_grouped_two_cores",
        "batch": 64,
        "workers": 2,
        "baseline": "two processes, one compiled controller each",
        "baseline_rollouts_per_s": round(baseline, 1),
        "candidate": f"two processes, a compiled group of {k} controllers each",
        "candidate_rollouts_per_s": round(candidate, 1),
        "speedup": round(candidate / baseline, 2),
        "rounds": [[round(t[0], 1), round(t[1], 1)] for t in totals],
    }


def step_breakdown(sc: ReachViaTransit, batch: int, steps: int) -> dict:
    """Milliseconds per phase of one training step with the compiled rollout: the rollout's
    forward, the loss's forward (smooth robustness and control cost, eager), the backward
    through both, the gradient clipping and Adam; the mean over ``steps`` steps."""
    controllers, (X0, P), spec = grouped_setup(sc, batch, 1)
    ctl, x0, p = controllers[0], X0[0], P[0]
    opt = torch.optim.Adam(ctl.parameters(), lr=1e-3)
    roll = torch.compile(lambda a, b: rollout(ctl, sc.system, a, b, sc.horizon))
    phases = ("rollout_forward", "loss_forward", "backward", "clip", "adam")
    spent = dict.fromkeys(phases, 0.0)
    for i in range(steps + 3):  # three warm-up steps, not counted
        marks = [time.perf_counter()]
        X, U = roll(x0, p)
        marks.append(time.perf_counter())
        loss = grouped_loss(sc, spec, X[None], U[None])
        marks.append(time.perf_counter())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        marks.append(time.perf_counter())
        torch.nn.utils.clip_grad_norm_(ctl.parameters(), 1.0)
        marks.append(time.perf_counter())
        opt.step()
        marks.append(time.perf_counter())
        if i >= 3:
            for name, a, b in zip(phases, marks, marks[1:], strict=False):
                spent[name] += b - a
    ms = {f"{name}_ms": round(1000 * v / steps, 2) for name, v in spent.items()}
    return {"bench": "train_step_breakdown", "batch": batch, "kernel": "compiled rollout", **ms}


def matmul_flops_per_rollout(sc: ReachViaTransit, batch: int) -> float:
    """Matrix-product FLOPs of one training step's forward and backward, per rollout."""
    controllers, (X0, P), spec = grouped_setup(sc, batch, 1)
    ctl = controllers[0]
    with FlopCounterMode(display=False) as counter:
        X, U = rollout(ctl, sc.system, X0[0], P[0], sc.horizon)
        grouped_loss(sc, spec, X[None], U[None]).backward()
    return counter.get_total_flops() / batch


def matmul_rate(m: int, k: int, n: int, seconds: float = 1.0) -> float:
    """GFLOP/s of ``(m, k) @ (k, n)`` float32 products in a loop."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            torch.mm(a, b)
        reps += 50
    return 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9


def matmul_ceiling(sc: ReachViaTransit, batch: int) -> dict:
    """The rollouts per second of a training step made of nothing but its matrix products,
    against today's eager rollouts per second (the same thread)."""
    flops = matmul_flops_per_rollout(sc, batch)
    lstm, large = matmul_rate(batch, 54, 128), matmul_rate(512, 512, 512)
    eager = max(throughput(sc, batch, 40) for _ in range(2))
    return {
        "bench": "train_ceiling",
        "batch": batch,
        "matmul_flops_per_rollout": round(flops),
        "lstm_product_gflops": round(lstm, 2),
        "large_product_gflops": round(large, 2),
        "eager_rollouts_per_s": round(eager, 1),
        "eager_matmul_gflops": round(eager * flops / 1e9, 2),
        "ceiling_rollouts_per_s_lstm_rate": round(lstm * 1e9 / flops, 1),
        "ceiling_rollouts_per_s_large_rate": round(large * 1e9 / flops, 1),
        "ceiling_vs_eager_lstm_rate": round(lstm * 1e9 / flops / eager, 2),
        "ceiling_vs_eager_large_rate": round(large * 1e9 / flops / eager, 2),
    }


def held_out_satisfied(sc: ReachViaTransit, ctl: RNNController, n: int) -> float:
    inst = sc.instances(0, "bench-test", range(n))
    device = next(ctl.parameters()).device  # on the training device while it trains
    with torch.no_grad():
        p = torch.as_tensor(inst.params, dtype=torch.float32, device=device)
        x0 = torch.as_tensor(inst.x0, dtype=torch.float32, device=device)
        X, _ = rollout(ctl, sc.system, x0, p, sc.horizon)
        return (robustness(sc.spec(p), X) > 0).float().mean().item()


#: The schedules of item 5: ControllerOptions fields over the quick configuration's.
SCHEDULES = {
    "today (quick, eager)": {},
    "today, compiled": {"compile": True},
    "20 epochs, compiled": {"epochs": 20, "compile": True},
    "45 epochs, compiled": {"epochs": 45, "compile": True},
}
# Tried, one seed, left out: batch 256 at lr 0.006 for 40 epochs, compiled (its compilation
# alone takes about half of today's eager training; docs/benchmarks.md).
QUICK = {"epochs": 30, "batch_size": 64, "lr": 0.003, "lr_schedule": "cosine", "hidden": 64}


def accuracy_curve(
    sc: ReachViaTransit, n_train: int, options: ControllerOptions
) -> list[tuple[float, float]]:
    """``(wall seconds of training so far, held-out fraction satisfied)`` after each epoch."""
    inst = sc.instances(0, "bench-train", range(n_train))
    model = RNNController.for_system(sc.system, options, inst.params.shape[2])
    torch.compiler.reset()  # each compiled schedule pays its own compilation
    points: list[tuple[float, float]] = []
    scoring = [0.0]  # seconds spent scoring, not training
    start = time.perf_counter()

    def score(epoch: int, epochs: int, info: dict) -> None:
        t = time.perf_counter()
        points.append((t - start - scoring[0], held_out_satisfied(sc, model, 1000)))
        scoring[0] += time.perf_counter() - t

    fit_controller(model, sc, inst.x0, inst.params, options, name="bench", progress=score)
    return points


def time_to_accuracy(
    sc: ReachViaTransit,
    n_train: int,
    device: str,
    seeds: int,
    figure: str | None,
    only: list[str] | None = None,
    target: float | None = None,
) -> None:
    """Item 5: print the curves (one per seed) and summary of every schedule, or of those in
    ``only``; draw them. ``target``: the held-out fraction to reach (None: 95% of today's
    mean final fraction, and today's schedule runs)."""
    unknown = set(only or ()) - set(SCHEDULES)
    if unknown or (target is None and only and next(iter(SCHEDULES)) not in only):
        raise SystemExit(f"--only: unknown schedules {sorted(unknown)}, or --target missing")
    curves: dict[str, list[list[tuple[float, float]]]] = {}
    for label, changes in SCHEDULES.items():
        if only and label not in only:
            continue
        curves[label] = []
        for seed in range(seeds):
            options = ControllerOptions(**QUICK, seed=seed, device=device)
            curves[label].append(
                accuracy_curve(sc, n_train, dataclasses.replace(options, **changes))
            )
            for epoch, (seconds, held_out) in enumerate(curves[label][-1], 1):
                line = {"bench": "time_to_accuracy", "schedule": label, "seed": seed}
                line |= {"epoch": epoch, "train_s": round(seconds, 1)}
                print(json.dumps(line | {"held_out_satisfied": round(held_out, 4)}), flush=True)
    if target is None:
        target = 0.95 * float(np.mean([c[-1][1] for c in curves[next(iter(SCHEDULES))]]))
    for label, runs in curves.items():
        print(json.dumps(_summary(label, runs, target, n_train)), flush=True)
    if figure:
        _draw(curves, target, Path(figure))


def _summary(label: str, runs: list[list[tuple[float, float]]], target: float, n: int) -> dict:
    """A schedule's seconds to ``target`` and final held-out fraction, over its seeds."""
    reached = [next((round(s, 1) for s, h in run if h >= target), None) for run in runs]
    finals = [run[-1][1] for run in runs]
    summary = {"bench": "time_to_accuracy_summary", "schedule": label, "n_train": n}
    summary |= {"seeds": len(runs), "target": round(target, 4), "seconds_to_target": reached}
    summary |= {"final_held_out_mean": round(float(np.mean(finals)), 4)}
    summary |= {"final_held_out_range": [round(min(finals), 4), round(max(finals), 4)]}
    return summary | {"train_s_mean": round(float(np.mean([r[-1][0] for r in runs])), 1)}


def _draw(curves: dict[str, list[list[tuple[float, float]]]], target: float, path: Path) -> None:
    """Each schedule's mean curve over its seeds, and the range of the held-out fraction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, runs in curves.items():
        points = np.array(runs)  # (seeds, epochs, 2)
        seconds, held_out = points[..., 0].mean(0), points[..., 1]
        ax.plot(seconds, held_out.mean(0), marker=".", label=f"{label} ({len(runs)} seeds)")
        ax.fill_between(seconds, held_out.min(0), held_out.max(0), alpha=0.2)
    ax.axhline(target, color="gray", linewidth=0.8, linestyle="--", label="target")
    ax.set(xlabel="training wall time (s), mean over seeds", ylabel="held-out fraction satisfied")
    ax.set_title("Single RNN of the quick configuration: time to accuracy")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-compare", type=int, default=4000)
    parser.add_argument("--epochs-compare", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--kernels-only", action="store_true")
    parser.add_argument("--group", type=int, default=4, help="item 4: grouped controllers")
    parser.add_argument("--time-to-accuracy", action="store_true")
    parser.add_argument("--n-train", type=int, default=8000, help="item 5's instances")
    parser.add_argument("--figure", help="item 5: draw the curves to this PNG")
    parser.add_argument("--seeds", type=int, default=3, help="item 5: seeds per schedule")
    parser.add_argument("--only", action="append", help="item 5: this schedule (repeatable)")
    parser.add_argument("--target", type=float, help="item 5: held-out fraction to reach")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sc = ReachViaTransit()
    if args.time_to_accuracy:
        time_to_accuracy(
            sc, args.n_train, args.device, args.seeds, args.figure, args.only, args.target
        )
        return
    for batch in (64, 256):
        print(json.dumps(kernel_comparison(sc, batch, 40, args.device)), flush=True)
    if args.device == "cpu":
        print(json.dumps(step_breakdown(sc, 64, 60)), flush=True)
    if args.device == "cpu" and args.group > 1:
        print(json.dumps(grouped_comparison(sc, 64, args.group, 20)), flush=True)
    if args.device == "cpu" and args.group >= 4:
        print(json.dumps(grouped_on_two_cores(args.group // 2)), flush=True)
    if args.device == "cpu":
        print(json.dumps(matmul_ceiling(sc, 64)), flush=True)
    if args.kernels_only:
        return
    rates = {}
    for batch, steps in ((8, 300), (64, 100), (256, 40)):
        rates[batch] = throughput(sc, batch, steps, args.device)
        print(
            json.dumps(
                {
                    "bench": "train_throughput",
                    "batch": batch,
                    "threads": args.threads,
                    "device": args.device,
                    "rollouts_per_s": round(rates[batch], 1),
                }
            ),
            flush=True,
        )
    n_train, epochs = 48_000, 30
    for batch in (8, 256):
        epoch_s = n_train / rates[batch]
        print(
            json.dumps(
                {
                    "bench": "train_epoch",
                    "n_train": n_train,
                    "batch": batch,
                    "epoch_s": round(epoch_s, 1),
                    "from": "measured throughput",
                    "paper_scale_hours": round(2 * epochs * epoch_s / 3600, 2),
                }
            ),
            flush=True,
        )
    inst = sc.instances(0, "bench-train", range(args.n_compare))
    for lr, batch in ((0.01, 8), (0.01, 256), (0.003, 8), (0.003, 64), (0.003, 256)):
        opts = ControllerOptions(
            epochs=args.epochs_compare, batch_size=batch, lr=lr, seed=0, device=args.device
        )
        t0 = time.perf_counter()
        model = RNNController.for_system(sc.system, opts, inst.params.shape[2])
        ctl, log = fit_controller(model, sc, inst.x0, inst.params, opts, name="bench")
        print(
            json.dumps(
                {
                    "bench": "train_batch_effect",
                    "batch": batch,
                    "n_train": args.n_compare,
                    "epochs": args.epochs_compare,
                    "lr": opts.lr,
                    "train_s": round(time.perf_counter() - t0, 1),
                    "train_satisfied": round(log.epochs[-1].satisfied, 4),
                    "held_out_satisfied": round(held_out_satisfied(sc, ctl, 1000), 4),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
