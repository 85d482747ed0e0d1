"""Batch size at a run's own scale: retrain its single controller at other batch sizes.

Reads a finished run folder (``stlsynth run``) and trains the single-RNN baseline again on
the same ``train.n_train`` instances, once per ``--batch`` (with the matching ``--lr`` and
``--schedule``), all for the same number of epochs (``--epochs``, default the run's). Each
controller's exact fraction satisfied is measured on the run's own test instances
(``evaluate.n_test``, the test seed). The first setting is the baseline; with the run's
epochs, the run's own controller is printed as well. Every number comes from this command.

Run: ``python benchmarks/bench_batch_run.py --run runs/paper-b64 --epochs 10
--batch 8 256 --lr 0.01 0.012 --schedule constant cosine``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from stlsynth.checkpoints import load_module
from stlsynth.config import load_config
from stlsynth.models import RNNController, rollout
from stlsynth.scenarios import build_scenario
from stlsynth.stl import robustness
from stlsynth.training import fit_controller


def satisfied(scenario, controller, inst) -> float:
    """Exact fraction satisfied of ``controller`` on ``inst``."""
    with torch.no_grad():
        X, _ = rollout(controller, scenario.system, inst.x0, inst.params, scenario.horizon)
        p = torch.as_tensor(inst.params, dtype=torch.float32)
        return (robustness(scenario.spec(p), X) > 0).float().mean().item()


def _per_setting(values: list, n: int, name: str) -> list:
    """Broadcast a one-element option list to ``n`` settings."""
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise SystemExit(f"--{name}: give 1 or {n} values, got {len(values)}")
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished run folder")
    parser.add_argument("--batch", type=int, nargs="+", default=[256])
    parser.add_argument("--lr", type=float, nargs="+", default=None, help="default: the run's")
    parser.add_argument("--schedule", nargs="+", default=None, help="default: the run's")
    parser.add_argument("--epochs", type=int, default=None, help="default: the run's")
    parser.add_argument("--warmup", type=float, default=0.0, help="warm-up epochs")
    parser.add_argument("--grad-clip", type=float, default=None, help="default: the run's")
    parser.add_argument(
        "--seed", type=int, nargs="+", default=None, help="weight seeds (default: the run's)"
    )
    args = parser.parse_args()
    run = Path(args.run)
    config = load_config(run / "config.toml")
    scenario = build_scenario(config.scenario)
    options = config.train.controller
    epochs = args.epochs or options.epochs
    n = len(args.batch)
    lrs = _per_setting(args.lr or [options.lr], n, "lr")
    schedules = _per_setting(args.schedule or [options.lr_schedule], n, "schedule")
    seeds = _per_setting(args.seed or [options.seed], n, "seed")
    inst = scenario.instances(config.train.seed, "train", range(config.train.n_train))
    test = scenario.instances(config.evaluate.seed, "test", range(config.evaluate.n_test))

    def report(label: str, model, opts, secs: float) -> None:
        print(
            json.dumps(
                {
                    "bench": "batch_at_run_scale",
                    "controller": label,
                    "n_train": config.train.n_train,
                    "epochs": opts.epochs,
                    "batch": opts.batch_size,
                    "lr": opts.lr,
                    "lr_schedule": opts.lr_schedule,
                    "warmup_epochs": opts.warmup_epochs,
                    "grad_clip": opts.grad_clip,
                    "seed": opts.seed,
                    "train_s": round(secs, 1),
                    "n_test": config.evaluate.n_test,
                    "test_satisfied": round(satisfied(scenario, model, test), 4),
                }
            ),
            flush=True,
        )

    if epochs == options.epochs:
        base, meta, _ = load_module(run / "models" / "single.safetensors")
        if meta.get("epoch") != options.epochs:
            raise SystemExit(f"{run}: the single controller has not finished training")
        summary = json.loads((run / "train.json").read_text())["controllers"]["single"]
        report("run", base, options, summary["train_time_s"])
    for batch, lr, schedule, seed in zip(args.batch, lrs, schedules, seeds):
        changed = dataclasses.replace(
            options,
            batch_size=batch,
            lr=lr,
            lr_schedule=schedule,
            epochs=epochs,
            warmup_epochs=args.warmup,
            grad_clip=args.grad_clip or options.grad_clip,
            seed=seed,
        )
        t0 = time.perf_counter()
        model = RNNController.for_system(scenario.system, changed, inst.params.shape[2])
        ctl, _ = fit_controller(model, scenario, inst.x0, inst.params, changed, name="single")
        report(f"batch {batch}", ctl, changed, time.perf_counter() - t0)


if __name__ == "__main__":
    main()
