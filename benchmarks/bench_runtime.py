"""Seconds per control step of the deployment path, against named baselines in one process.

On the paper's scenario (docs/scenario.md, T = 25, two obstacles), for one instance at a
time as a control loop runs it:

- ``monitor``: :class:`stlsynth.stl.OnlineMonitor` update + interval per step, against the
  baseline of recomputing the offline robustness of the prefix so far at every step
  (:func:`stlsynth.stl.robustness` on the states seen, windows cut there);
- ``runtime``: :meth:`stlsynth.runtime.Runtime.step` (the controller and the monitor),
  without and with a :class:`~stlsynth.runtime.Backup` (a look-ahead of every controller
  on the model at each step where the active one's prediction fails), and with the
  backup's shrinking-horizon IPOPT solve, against the bare ``controller.step`` of the
  same controller;
- ``onnx``: the exported policy's ``session.run`` for one step against the torch eager
  ``controller.step`` (the policy's arithmetic alone), and
  :class:`stlsynth.runtime.OnnxRuntime` (onnxruntime and the monitor) against the torch
  runtime without backup.

Controllers are untrained (only the arithmetic is timed): their predictions fail, so the
backups search and solve far more often than a trained policy's do (the evaluation's
flown rows time those). One JSON line per measurement:
median and worst microseconds per step and the ratio to its baseline's median.

Run: ``python benchmarks/bench_runtime.py [--episodes 20]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from stlsynth.models import ClassifierSwitch, DeepSetsClassifier, RNNController
from stlsynth.options import ControllerOptions
from stlsynth.runtime import Backup, OnnxRuntime, Runtime
from stlsynth.scenarios import make_scenario
from stlsynth.stl import OnlineMonitor, robustness
from stlsynth.trajopt.shrinking import ShrinkingHorizon


def _policy(scenario, x0, params):
    controllers = []
    for seed in range(4):
        options = ControllerOptions(seed=seed, hidden=32)
        c = RNNController.for_system(scenario.system, options, params.shape[2])
        c.fit_normalization(x0, params)
        controllers.append(c.eval())
    classifier = DeepSetsClassifier(scenario.system.n_x, 4, params.shape[2])
    classifier.fit_normalization(x0, params)
    return ClassifierSwitch(classifier.eval(), controllers)


def _fly(runtime, scenario, x0):
    x = x0
    for _ in range(scenario.horizon):
        u = runtime.step(x)
        x = scenario.system.step(torch.as_tensor(x)[None], torch.as_tensor(u)[None])[0].numpy()
    return x


def _line(name, seconds, baseline, base_median):
    us = np.asarray(seconds) * 1e6
    row = {"bench": "runtime", "case": name, "median_us": round(float(np.median(us)), 1)}
    row |= {"worst_us": round(float(us.max()), 1), "baseline": baseline}
    row["ratio_to_baseline"] = round(float(np.median(us)) / base_median, 3) if base_median else 1.0
    print(json.dumps(row), flush=True)
    return float(np.median(us))


def _monitor_times(scenario, X, params):
    ours, base = [], []
    for i in range(len(X)):
        spec = scenario.spec(params[i : i + 1])
        monitor = OnlineMonitor(spec, scenario.horizon + 1)
        for k in range(scenario.horizon + 1):
            t = time.perf_counter()
            monitor.update(X[i : i + 1, k]).interval()
            ours.append(time.perf_counter() - t)
            if k >= spec.min_horizon:
                t = time.perf_counter()
                robustness(spec, torch.as_tensor(X[i : i + 1, : k + 1]))
                base.append(time.perf_counter() - t)
    return ours, base


def _session_times(path, x0, params):
    """Seconds of one ``session.run`` step of the exported policy, per step of each episode."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options)
    size = int(session.get_modelmeta().custom_metadata_map["state_size"])
    times = []
    for i in range(len(x0)):
        state = np.zeros((1, size), np.float32)
        feed = {"x": x0[i : i + 1].numpy(), "environment": params[i : i + 1].numpy()}
        for _ in range(25):
            t = time.perf_counter()
            _, state = session.run(None, {**feed, "state": state})
            times.append(time.perf_counter() - t)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = make_scenario("reach_via_transit")
    inst = scenario.sample(args.episodes, np.random.default_rng(0))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    params = torch.as_tensor(inst.params, dtype=torch.float32)
    policy = _policy(scenario, x0, params)
    X = np.stack([np.asarray(x0)] * (scenario.horizon + 1), 1)  # states: any will do
    ours, base = _monitor_times(scenario, X, inst.params)
    base_median = _line("offline robustness of the prefix", base, "", 0.0)
    _line("monitor", ours, "offline robustness of the prefix", base_median)

    bare = []
    controller = policy.controllers[0]
    with torch.no_grad():
        for i in range(args.episodes):
            state = controller.initial_state(x0[i : i + 1], params[i : i + 1])
            for _ in range(scenario.horizon):
                t = time.perf_counter()
                _, state = controller.step(x0[i : i + 1], params[i : i + 1], state)
                bare.append(time.perf_counter() - t)
    bare_median = _line("controller.step", bare, "", 0.0)
    runtimes = {}
    solver = ShrinkingHorizon(scenario, seconds=0.025)
    cases = (
        ("runtime", None),
        ("runtime with backup", Backup(margin=0.0)),
        ("runtime with backup and solve", Backup(margin=0.0, solve_seconds=0.025)),
    )
    for name, backup in cases:
        times = []
        for i in range(args.episodes):
            rt = Runtime(policy, scenario, inst.params[i], inst.x0[i], backup=backup, solver=solver)
            _fly(rt, scenario, inst.x0[i].astype(np.float32))
            times += rt.step_seconds
        runtimes[name] = _line(name, times, "controller.step", bare_median)

    from stlsynth.export import to_onnx

    with tempfile.TemporaryDirectory() as tmp:
        path = to_onnx(policy, Path(tmp) / "p.onnx", n_x=5, n_param=3)
        _line("onnx session.run", _session_times(path, x0, params), "controller.step", bare_median)
        times = []
        for i in range(args.episodes):
            rt = OnnxRuntime(path, scenario, inst.params[i])
            _fly(rt, scenario, inst.x0[i].astype(np.float32))
            times += rt.step_seconds
    _line("onnx runtime", times, "runtime", runtimes["runtime"])


if __name__ == "__main__":
    main()
