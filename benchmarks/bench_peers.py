"""stlsynth's policies against reinforcement learning and IPOPT, on the same test instances.

For each scenario (a built-in configuration's name, ``--configs``), on the test instances
of its evaluate stage (``scenario.instances(evaluate.seed, "test", range(n_test))``, the
1 000 that ``stlsynth evaluate`` scores), and with the evaluate stage's metrics
(:func:`stlsynth.evaluate.compare`: satisfaction with its 95% Wilson interval, mean exact
robustness), one JSON line per method:

- ``stlsynth:single`` and ``stlsynth:<best>``: the single controller and the policy of the
  highest accuracy in the run's ``evaluate.json``, read from a finished run folder
  (``--run NAME=PATH``; without one, no stlsynth rows for that scenario), timed step by step
  through :class:`stlsynth.runtime.Runtime` (no backup) on the first ``--n-timed``
  instances, its set-up the train stage's (and refine stage's) seconds;
- ``ppo`` and ``sac`` (Stable-Baselines3, ``pip install 'stlsynth[rl]'``), trained on
  :func:`stlsynth.envs.make`'s environment (reward ``--reward``, actions rescaled to
  [-1, 1], observations normalised by ``VecNormalize``) for ``--rl-seconds`` times each of
  ``--rl-factors`` of wall time (``--rl-seconds`` defaults to the set-up seconds of the
  run's best policy, so that factor 1 is equal training wall time), then flown on the test
  instances
  (``reset(options={"instance": ...})``), timed per ``model.predict``;
- ``ipopt_receding``: :func:`stlsynth.trajopt.receding_horizon`, the solve stage's
  multi-start IPOPT at step 0, then a re-solve of the rest of the horizon every step
  within ``--receding-seconds``;
- ``ipopt_open_loop``: :func:`stlsynth.trajopt.plan_open_loop`, the step-0 plan flown as it
  is (the reference the learned policies imitate).

Every line also goes to ``--out`` (appended); a markdown table of them goes to stdout.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_peers.py --configs stlpy_reach_avoid
--run stlpy_reach_avoid=runs/stlpy_reach_avoid [--rl-seconds 600] [--out
benchmarks/results/peers.jsonl]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stlsynth.scenarios import build_scenario

ROOT = Path(__file__).resolve().parents[1]
RL_ALGORITHMS = ("ppo", "sac")
DEFAULT_RL_SECONDS = 600.0  # the RL budget of a scenario without a run folder


def _timing(seconds: np.ndarray) -> dict[str, float | None]:
    """Milliseconds per control step of (N, T) step times: median and worst over the steps
    after the first, and the first step's median and worst."""
    later = seconds[:, 1:]
    return {
        "median_step_ms": float(np.median(later)) * 1e3 if later.size else None,
        "worst_step_ms": float(later.max()) * 1e3 if later.size else None,
        "first_step_ms": float(np.median(seconds[:, 0])) * 1e3,
        "worst_first_step_ms": float(seconds[:, 0].max()) * 1e3,
    }


def _json_value(value: Any) -> Any:
    """``value`` with every non-finite float (a NaN control cost) as ``None``: strict JSON."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, list):
        return [_json_value(v) for v in value]
    return value


def _row(scenario_name: str, method: str, rollouts: Any, gamma: float, **extra: Any) -> dict:
    """The JSON line of one method: the evaluate stage's metrics of its rollouts."""
    from stlsynth.evaluate import compare

    m = compare({method: rollouts}, gamma)[method]
    row = {
        "scenario": scenario_name,
        "method": method,
        "n_test": m.n,
        "satisfied": int(rollouts.satisfied.sum()),
        "satisfaction": m.accuracy,
        "ci": [m.accuracy_ci_low, m.accuracy_ci_high],
        "mean_robustness": m.mean_robustness,
        "mean_control_cost": m.mean_control_cost,
        **extra,
    }
    return {k: _json_value(v) for k, v in row.items()}


# --- stlsynth's policies -------------------------------------------------------------------


def _runtime_seconds(policy: Any, scenario: Any, instances: Any) -> np.ndarray:
    """Step seconds (N, T) of ``policy`` flown through a Runtime; step 0 includes building
    the runtime (a simulate-select policy's choice)."""
    from stlsynth.runtime import Runtime

    out = []
    for x0, params in zip(instances.x0, instances.params, strict=True):
        start = time.perf_counter()
        runtime = Runtime(policy, scenario, params, x0)
        built = time.perf_counter() - start
        x = torch.as_tensor(x0, dtype=torch.float32)[None]
        for _ in range(scenario.horizon):
            u = runtime.step(x[0].numpy())
            with torch.no_grad():
                x = scenario.system.step(x, torch.as_tensor(u)[None])
        runtime.finish(x[0].numpy())
        seconds = np.array(runtime.step_seconds)
        seconds[0] += built
        out.append(seconds)
    return np.stack(out)


def stlsynth_rows(name: str, folder: Path, test: Any, n_timed: int) -> list[dict]:
    """The single and the best policy of run folder ``folder`` on ``test``."""
    from stlsynth.config import load_config
    from stlsynth.data import OptimalSet
    from stlsynth.evaluate import evaluate_policy
    from stlsynth.results import EvaluateResult
    from stlsynth.rundir import RunDir
    from stlsynth.stages import training_seconds
    from stlsynth.stages.evaluate import policies

    rundir = RunDir(folder)
    config = load_config(rundir.config)
    scenario = build_scenario(config.scenario)
    metrics = EvaluateResult.from_json(rundir.read_json(rundir.summary("evaluate"))).metrics
    best = max(metrics, key=lambda k: (metrics[k].accuracy, metrics[k].mean_robustness))
    chosen = policies(config, rundir, scenario)
    solve_s = float(OptimalSet.load(rundir.optimal).solve_time.sum())
    rows = []
    for policy_name in dict.fromkeys(["single", best]):
        policy = chosen[policy_name]
        rollouts = evaluate_policy(scenario, policy, test)
        seconds = _runtime_seconds(policy, scenario, test[: min(n_timed, len(test))])
        extra = {"policy": policy_name, "setup_s": training_seconds(rundir, policy_name)}
        extra |= {"solve_s": solve_s, "n_timed": len(seconds), **_timing(seconds)}
        rows.append(_row(name, f"stlsynth:{policy_name}", rollouts, scenario.gamma, **extra))
    return rows


# --- reinforcement learning ----------------------------------------------------------------


def _budget_callback(seconds: float, max_steps: int) -> Any:
    """A Stable-Baselines3 callback that stops training after ``seconds`` of wall time or
    ``max_steps`` environment steps."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            in_time = time.perf_counter() - self.start < seconds
            return in_time and self.num_timesteps < max_steps

    return Budget()


def _wrapped(scenario: Any, reward: Any) -> Any:
    """The environment an agent sees: actions in [-1, 1], rescaled to the control box."""
    import gymnasium

    import stlsynth.envs

    env = stlsynth.envs.make(scenario, reward=reward)
    one = np.ones(scenario.system.n_u, dtype=np.float32)
    return gymnasium.wrappers.RescaleAction(env, -one, one)


def train_agent(algorithm: str, scenario: Any, reward: Any, args: Any, seconds: float) -> tuple:
    """An agent trained for ``seconds``: the model, its observation normaliser, the
    training wall seconds and the environment steps it took."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    n_envs = args.ppo_envs if algorithm == "ppo" else 1
    vec = DummyVecEnv([lambda: _wrapped(scenario, reward)] * n_envs)
    vec = VecNormalize(vec, norm_obs=True, norm_reward=True, gamma=0.99)
    vec.seed(args.seed)
    cls = PPO if algorithm == "ppo" else SAC
    options = {"seed": args.seed, "device": "cpu", "verbose": 0}
    if args.rl_learning_rate is not None:
        options["learning_rate"] = args.rl_learning_rate
    if args.rl_net is not None:
        options["policy_kwargs"] = {"net_arch": list(args.rl_net)}
    model = cls("MlpPolicy", vec, **options)
    start = time.perf_counter()
    model.learn(args.rl_max_steps, callback=_budget_callback(seconds, args.rl_max_steps))
    vec.training = False
    return model, vec, time.perf_counter() - start, int(model.num_timesteps)


def fly_agent(model: Any, normaliser: Any, scenario: Any, reward: Any, test: Any) -> tuple:
    """The agent on every test instance: its rollouts, scored as the evaluate stage scores,
    and the seconds (N, T) of each ``model.predict``."""
    from stlsynth.evaluate import score

    env, T = _wrapped(scenario, reward), scenario.horizon
    X, U, seconds = [], [], np.zeros((len(test), T))
    for i in range(len(test)):
        obs, _ = env.reset(options={"instance": (test.x0[i], test.params[i])})
        for k in range(T):
            start = time.perf_counter()
            action, _ = model.predict(normaliser.normalize_obs(obs[None]), deterministic=True)
            seconds[i, k] = time.perf_counter() - start
            obs, *_ = env.step(action[0])
        X.append(env.unwrapped.states)
        U.append(env.unwrapped.controls)
    return score(scenario, np.stack(X), np.stack(U), test, np.full(len(test), -1)), seconds


def rl_rows(name: str, scenario: Any, test: Any, args: Any, unit_s: float) -> list[dict]:
    """PPO and SAC, each for ``unit_s`` seconds times every factor of ``args``, on ``test``."""
    from stlsynth.envs import Reward

    reward = Reward(args.reward, control_cost=args.control_cost)
    rows = []
    for algorithm in args.rl:
        for factor in args.rl_factors:
            budget = unit_s * factor
            model, norm, trained_s, steps = train_agent(algorithm, scenario, reward, args, budget)
            rollouts, seconds = fly_agent(model, norm, scenario, reward, test)
            extra = {"budget_s": budget, "setup_s": trained_s, "timesteps": steps}
            extra |= {"reward": args.reward, "control_cost": args.control_cost}
            extra |= {"learning_rate": args.rl_learning_rate, "net_arch": args.rl_net}
            extra |= {"n_timed": len(seconds), **_timing(seconds)}
            method = f"{algorithm}_x{factor:g}"
            rows.append(_row(name, method, rollouts, scenario.gamma, **extra))
    return rows


# --- IPOPT ---------------------------------------------------------------------------------


def ipopt_rows(name: str, config: Any, scenario: Any, test: Any, args: Any) -> list[dict]:
    """The open-loop multi-start plan and the receding-horizon controller on ``test``."""
    from stlsynth.evaluate import score
    from stlsynth.trajopt import RecedingOptions, plan_open_loop, receding_horizon

    ipopt = config.solve.ipopt
    if args.ipopt_starts is not None:
        ipopt = dataclasses.replace(ipopt, max_starts=args.ipopt_starts)
    options = RecedingOptions(args.receding_seconds, ipopt)
    seed = config.solve.seed
    plans = plan_open_loop(scenario, test, options.ipopt, seed)
    flown = receding_horizon(scenario, test, options, seed=seed, plans=plans)
    none = np.full(len(test), -1)
    open_loop = score(scenario, plans.states, plans.controls, test, none)
    receding = score(scenario, flown.states, flown.controls, test, none)
    plan_s = plans.seconds[:, None]
    rows = [
        _row(name, "ipopt_open_loop", open_loop, scenario.gamma, setup_s=0.0,
             n_timed=len(test), seconds_per_plan=float(np.median(plans.seconds)),
             **_timing(plan_s)),
        _row(name, "ipopt_receding", receding, scenario.gamma, setup_s=0.0, n_timed=len(test),
             step_limit_s=args.receding_seconds, replanned=float(flown.replanned[:, 1:].mean()),
             **_timing(flown.step_seconds)),
    ]  # fmt: skip
    return rows


# --- the table and the command line --------------------------------------------------------


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def table(rows: list[dict]) -> str:
    """The markdown table of the JSON lines ``rows``."""
    lines = [
        "| scenario | method | satisfaction [95% CI] | mean robustness | ms/step median / "
        "worst | first step ms median / worst | set-up s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["ci"]
        steps = f"{_ms(r['median_step_ms'])} / {_ms(r['worst_step_ms'])}"
        first = f"{_ms(r['first_step_ms'])} / {_ms(r['worst_first_step_ms'])}"
        sat = f"{r['satisfaction']:.3f} [{lo:.3f}, {hi:.3f}]"
        cells = [r["scenario"], r["method"], sat, f"{r['mean_robustness']:.3f}", steps, first]
        lines.append("| " + " | ".join([*cells, f"{r['setup_s']:.1f}"]) + " |")
    return "\n".join(lines)


def scenario_rows(name: str, args: argparse.Namespace) -> list[dict]:
    """Every method on the test instances of configuration ``name``."""
    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import load_config
    from stlsynth.rundir import RunDir

    folder = args.run.get(name)
    config = load_config(RunDir(folder).config if folder else resolve_config(name))
    scenario = build_scenario(config.scenario)
    n_test = args.n_test if args.n_test is not None else config.evaluate.n_test
    test = scenario.instances(config.evaluate.seed, "test", range(n_test))
    rows = stlsynth_rows(name, folder, test, args.n_timed) if folder else []
    if args.rl:
        seconds = args.rl_seconds
        if seconds is None:  # equal training wall time: the best policy's (the last row)
            seconds = rows[-1]["setup_s"] if rows else DEFAULT_RL_SECONDS
        rows += rl_rows(name, scenario, test, args, seconds)
    if not args.no_ipopt:
        rows += ipopt_rows(name, config, scenario, test, args)
    return rows


def _runs(pairs: list[str]) -> dict[str, Path]:
    out = {}
    for pair in pairs:
        name, sep, path = pair.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--run takes NAME=PATH, got {pair!r}")
        out[name] = Path(path)
    return out


def parser() -> argparse.ArgumentParser:
    """The command line of the benchmark."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["stlpy_reach_avoid"])
    p.add_argument("--run", nargs="*", default=[], metavar="NAME=PATH")
    p.add_argument("--n-test", type=int, default=None, help="default: evaluate.n_test")
    p.add_argument("--n-timed", type=int, default=100, help="stlsynth episodes timed")
    p.add_argument("--rl", nargs="*", default=list(RL_ALGORITHMS), choices=RL_ALGORITHMS)
    p.add_argument("--rl-seconds", type=float, default=None, help="default: the best's set-up")
    p.add_argument("--rl-factors", type=float, nargs="+", default=[1.0, 4.0])
    p.add_argument("--rl-max-steps", type=int, default=10**9)
    p.add_argument("--ppo-envs", type=int, default=4)
    p.add_argument("--rl-learning-rate", type=float, default=None, help="default: SB3's")
    p.add_argument("--rl-net", type=int, nargs="+", default=None, help="hidden layer sizes")
    p.add_argument("--reward", choices=("sparse", "increments"), default="increments")
    p.add_argument("--control-cost", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--receding-seconds", type=float, default=0.05)
    p.add_argument("--ipopt-starts", type=int, default=None, help="default: solve.ipopt's")
    p.add_argument("--no-ipopt", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "peers.jsonl")
    return p


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the benchmark; the JSON lines written."""
    args = parser().parse_args(argv)
    args.run = _runs(args.run)
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    machine = {"machine": platform.node(), "omp_threads": os.environ.get("OMP_NUM_THREADS")}
    rows = []
    for name in args.configs:
        for row in scenario_rows(name, args):
            row |= machine
            with args.out.open("a") as f:
                f.write(json.dumps(row, allow_nan=False) + "\n")
            rows.append(row)
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
