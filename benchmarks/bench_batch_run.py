"""Batch size at a run's own scale: retrain its single controller at another batch size.

Reads a finished run folder (``stlsynth run``), trains the single-RNN baseline again on the
same ``train.n_train`` instances for the same epochs with only ``batch_size`` (and,
optionally, ``lr``) changed, and compares the exact fraction satisfied of both controllers
on the run's own test instances (``evaluate.n_test``, the test seed). The run's controller is
the baseline; both numbers come from this command.

Run: ``python benchmarks/bench_batch_run.py --run runs/paper --batch 256 [--lr 0.01]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from stlsynth.config import load_config
from stlsynth.models import SinglePolicy, rollout
from stlsynth.stl import robustness
from stlsynth.train import fit_controller, load_module


def satisfied(scenario, controller, inst) -> float:
    """Exact fraction satisfied of ``controller`` on ``inst``."""
    with torch.no_grad():
        X, _ = rollout(
            scenario.system, SinglePolicy(controller), inst.x0, inst.params, scenario.horizon
        )
        p = torch.as_tensor(inst.params, dtype=torch.float32)
        return (robustness(scenario.spec(p), X) > 0).float().mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished run folder")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=None, help="default: the run's")
    args = parser.parse_args()
    run = Path(args.run)
    config = load_config(run / "config.toml")
    scenario = config.scenario.build()
    base, meta, _ = load_module(run / "models" / "single.safetensors")
    if meta.get("epoch") != config.train.epochs:
        raise SystemExit(f"{run}: the single controller has not finished training")
    options = config.train.controller_options()
    changed = dataclasses.replace(
        options, batch_size=args.batch, lr=args.lr if args.lr is not None else options.lr
    )
    inst = config.scenario.build().instances(
        config.train.seed, "train", range(config.train.n_train)
    )
    test = scenario.instances(config.evaluate.seed, "test", range(config.evaluate.n_test))
    summary = json.loads((run / "train.json").read_text())["controllers"]["single"]
    t0 = time.perf_counter()
    ctl, _ = fit_controller(scenario, inst.x0, inst.params, changed, name="single")
    train_s = time.perf_counter() - t0
    for label, model, opts, secs in (
        ("run", base, options, summary["train_time_s"]),
        ("changed", ctl, changed, train_s),
    ):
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
                    "train_s": round(secs, 1),
                    "n_test": config.evaluate.n_test,
                    "test_satisfied": round(satisfied(scenario, model, test), 4),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
