"""The evaluate stage (the paper's section V): every policy on fresh test instances."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from stlsynth.config import EvaluateConfig, ExperimentConfig
from stlsynth.data import Instances
from stlsynth.evaluate import PolicyRollouts, compare, evaluate_policy, score
from stlsynth.models import Policy, SimulateSelect, selection_rule
from stlsynth.report import table_metrics
from stlsynth.results import (
    Case,
    CaseCosts,
    ClusterMetrics,
    EvaluateResult,
    Flown,
    ProvenInfeasible,
)
from stlsynth.rundir import RunDir, locked
from stlsynth.runtime import (
    Backup,
    ControlNoise,
    Flights,
    MovingObstacles,
    ProcessNoise,
    fly,
    fly_open_loop,
)
from stlsynth.scenarios import Scenario, build_scenario
from stlsynth.stages.base import Bars, Folder, Stage, checked, progress_bar
from stlsynth.stages.common import current_result
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import load_policy, policy_keys
from stlsynth.trajopt.shrinking import ShrinkingHorizon

__all__ = ["STAGE", "describe", "policies", "run"]


@checked
@locked()
def run(
    config: ExperimentConfig, rundir: Folder, *, force: bool = False, progress: Bars | None = None
) -> EvaluateResult:
    """Evaluate the policies of ``rundir`` on ``evaluate.n_test`` fresh test instances.

    The policies are those of :func:`policies`. Writes the summary (metrics per policy,
    per case and per cluster) and ``rundir.rollouts`` (every test rollout). Skipped when
    done for the same configuration, unless ``force``. ``progress`` is not used.
    """
    rundir = RunDir(rundir)
    key = stage_key(config, "evaluate")
    if not force and (
        done := current_result(rundir, "evaluate", EvaluateResult, key, rundir.rollouts)
    ):
        return done
    scenario = build_scenario(config.scenario)
    cfg = config.evaluate
    test = scenario.instances(cfg.seed, "test", range(cfg.n_test))
    chosen = policies(config, rundir, scenario)
    runs = {name: evaluate_policy(scenario, p, test, cfg.device) for name, p in chosen.items()}
    infeasible = scenario.proven_infeasible(test.x0, test.params)
    gamma = scenario.gamma
    result = EvaluateResult(
        config_hash=key,
        n_test=cfg.n_test,
        gamma=gamma,
        proven_infeasible=None if infeasible is None else _proof(runs, infeasible),
        # The controllers each simulate-select policy picks from.
        simulate_pools={
            name: len(p.controllers) for name, p in chosen.items() if isinstance(p, SimulateSelect)
        },
        simulate_pool=cfg.simulate_pool,
        metrics=compare(runs, gamma),
        # The paper's pairwise comparison: control over the instances both policies satisfy.
        vs_single={
            name: compare({"single": runs["single"], name: r}, gamma)
            for name, r in runs.items()
            if name != "single"
        },
        cases=_cases(runs, gamma, min(cfg.cases, cfg.n_test)),
        per_cluster=_per_cluster(runs),
        flown=None,
    )
    if cfg.flown:
        flown, flights = _flown(config, scenario, chosen, test, infeasible, progress)
        result = dataclasses.replace(result, flown=flown)
        rundir.write_npz(rundir.flights, flights, key)
    else:
        rundir.flights.unlink(missing_ok=True)  # an earlier evaluation's: not this one
    rundir.write_npz(rundir.rollouts, _arrays(test, runs, infeasible), key)
    rundir.write_json(rundir.summary("evaluate"), result.to_json())
    return result


def policies(config: ExperimentConfig, rundir: RunDir, scenario: Scenario) -> dict[str, Policy]:
    """The policies the stage compares, by their names in the results: ``"single"``,
    ``"clustered"`` and, as configured, ``"clustered_simulate"``, ``"clustered_refined"``,
    ``"clustered_refined_simulate"``, the ablation's ``"ensemble_simulate"``,
    ``"random_partition"``, ``"random_partition_simulate"`` and (with the refine stage)
    ``"random_partition_refined"``, and the mode-conditioned
    controller's ``"conditioned"`` and ``"conditioned_simulate"``."""
    cfg = config.evaluate
    keys = policy_keys(config)
    out = {
        "single": load_policy(rundir, "single", keys=keys),
        "clustered": load_policy(rundir, "clustered", keys=keys),
    }
    rule = selection_rule(cfg.simulate_rule, scenario.gamma, scenario.control_cost)
    if cfg.simulate:
        out["clustered_simulate"] = load_policy(
            rundir, "clustered", "simulate", rule=rule, keys=keys
        )
    if config.refine.enabled:
        out["clustered_refined"] = load_policy(rundir, "refined", keys=keys)
        if cfg.simulate and cfg.simulate_pool == "rounds":
            pool = load_policy(
                rundir, "refined_rounds", "simulate", config.refine.rounds, rule=rule, keys=keys
            )
            out["clustered_refined_simulate"] = pool
        elif cfg.simulate:
            out["clustered_refined_simulate"] = load_policy(
                rundir, "refined", "simulate", rule=rule, keys=keys
            )
    if config.ablation.enabled:
        out["ensemble_simulate"] = load_policy(rundir, "ensemble", "simulate", rule=rule, keys=keys)
        out["random_partition"] = load_policy(rundir, "random", keys=keys)
        if cfg.simulate:
            out["random_partition_simulate"] = load_policy(
                rundir, "random", "simulate", rule=rule, keys=keys
            )
        if config.refine.enabled:
            out["random_partition_refined"] = load_policy(rundir, "random_refined", keys=keys)
    if config.train.conditioned:
        out["conditioned"] = load_policy(rundir, "conditioned", keys=keys)
        if cfg.simulate:
            out["conditioned_simulate"] = load_policy(
                rundir, "conditioned", "simulate", rule=rule, keys=keys
            )
    return out


def _flown(
    config: ExperimentConfig,
    scenario: Scenario,
    chosen: dict[str, Policy],
    test: Instances,
    infeasible: np.ndarray | None,
    progress: Bars | None = None,
) -> tuple[Flown, dict[str, np.ndarray]]:
    """The single, clustered and refined policies flown step by step on the first
    ``evaluate.flown`` test instances, with the backup if configured, in the world of the
    configured disturbances (common to every row), and their controls replayed open loop
    where the world is disturbed; and the arrays of ``flown.npz`` (each flight's states,
    intervals, switches and robustness)."""
    cfg = config.evaluate
    n = cfg.flown
    first = Instances(test.x0[:n], test.params[:n], test.index[:n])
    rows = _flights(cfg, scenario, chosen, first, progress)
    no_cluster = np.full(n, -1)
    scored = {}
    for k, f in rows.items():
        # The monitor's last interval: the exact robustness, in a world that moved too.
        plain = score(scenario, f.X, f.U, first, no_cluster)
        scored[k] = dataclasses.replace(plain, robustness=f.intervals[:, -1, 0])
    arrays = {"params": first.params, "index": first.index}
    for k, f in rows.items():
        arrays |= {f"{k}.X": f.X, f"{k}.intervals": f.intervals, f"{k}.switched": f.switched}
        arrays[f"{k}.robustness"] = scored[k].robustness
    feasible = None if infeasible is None else ~infeasible[:n]
    flown = Flown(
        n=n,
        noise_std=tuple(cfg.noise_std),
        metrics=compare(scored, scenario.gamma),
        switches_per_episode={k: float(f.switches.mean()) for k, f in rows.items()},
        median_step_s={k: float(np.median(f.step_seconds)) for k, f in rows.items()},
        worst_step_s={k: float(f.step_seconds.max()) for k, f in rows.items()},
        moving_speed=cfg.moving_speed,
        control_noise=cfg.control_noise,
        accuracy_feasible={}
        if feasible is None or not feasible.any()
        else {k: float(r.satisfied[feasible].mean()) for k, r in scored.items()},
        worse_with_backup={
            k: int((r.robustness < scored[k.replace("_backup", "_flown")].robustness - 1e-6).sum())
            for k, r in scored.items()
            if k.endswith("_backup")
        },
    )
    return flown, arrays


def _flights(
    cfg: EvaluateConfig,
    scenario: Scenario,
    chosen: dict[str, Policy],
    first: Instances,
    progress: Bars | None,
) -> dict[str, Flights]:
    """Every flown row by name: ``<policy>_flown``, ``<policy>_backup`` and, in a
    disturbed world, ``<policy>_open_loop``; one bar of ``progress`` each."""
    noise = ProcessNoise(cfg.noise_std, cfg.seed) if cfg.noise_std else None
    moving = MovingObstacles(cfg.moving_speed, cfg.moving_start, seed=cfg.seed)
    moving = moving if cfg.moving_speed else None
    actuator = ControlNoise(cfg.control_noise, cfg.seed) if cfg.control_noise else None
    guard = Backup(cfg.backup_margin, solve_seconds=cfg.backup_solve_seconds)
    solver = ShrinkingHorizon(scenario, guard.solve_seconds) if guard.solve_seconds else None
    world = {"noise": noise, "moving": moving, "control_noise": actuator}
    rows = {}

    def flown(row: str, policy: Policy, **how: Any) -> None:
        with progress_bar(progress, row, "episode") as bar:
            rows[row] = fly(policy, scenario, first, progress=bar.update, **how)

    for name in ("single", "clustered", "clustered_refined"):
        if name not in chosen:
            continue
        flown(f"{name}_flown", chosen[name], **world)
        if any(v is not None for v in world.values()):
            nominal = fly(chosen[name], scenario, first)
            rows[f"{name}_open_loop"] = fly_open_loop(nominal.U, scenario, first, **world)
        if cfg.backup and (name != "single" or solver is not None):
            flown(f"{name}_backup", chosen[name], backup=guard, solver=solver, **world)
    return rows


def _cases(runs: dict[str, PolicyRollouts], gamma: float, n: int) -> tuple[Case, ...]:
    """The paper's Table VI: every policy on the first ``n`` test instances."""

    def costs(r: PolicyRollouts, i: int) -> CaseCosts:
        return CaseCosts(
            robustness=float(r.robustness[i]),
            control_cost=float(r.control_cost[i]),
            total=float(-r.robustness[i] + gamma * r.control_cost[i]),
            distance_cost=float(r.distance_cost[i]),
        )

    cluster = runs["clustered"].cluster
    return tuple(
        Case(i + 1, int(cluster[i]) + 1, {name: costs(r, i) for name, r in runs.items()})
        for i in range(n)
    )


def _per_cluster(runs: dict[str, PolicyRollouts]) -> dict[str, dict[str, ClusterMetrics]]:
    """Every policy on the test instances the clustered policy sends to each cluster,
    keyed by the 1-based cluster number."""
    chosen = runs["clustered"].cluster
    out = {}
    for c in np.unique(chosen):
        idx = chosen == c
        out[str(int(c) + 1)] = {
            name: ClusterMetrics(
                n=int(idx.sum()),
                accuracy=float(r.satisfied[idx].mean()),
                mean_robustness=float(r.robustness[idx].mean()),
            )
            for name, r in runs.items()
        }
    return out


def _proof(runs: dict[str, PolicyRollouts], infeasible: np.ndarray) -> ProvenInfeasible:
    """The accuracy that the instances proven infeasible (N,) leave within reach."""
    rest = ~infeasible
    return ProvenInfeasible(
        n_proven=int(infeasible.sum()),
        accuracy_upper_bound=float(rest.mean()),
        accuracy_among_rest={
            name: float(r.satisfied[rest].mean()) if rest.any() else float("nan")
            for name, r in runs.items()
        },
    )


def _arrays(
    test: Instances, runs: dict[str, PolicyRollouts], infeasible: np.ndarray | None
) -> dict[str, np.ndarray]:
    """The content of ``evaluate.npz``: the test instances, and per policy ``<name>.X``,
    ``.robustness``, ``.control_cost`` and ``.cluster``."""
    arrays = {"index": test.index, "x0": test.x0, "params": test.params}
    if infeasible is not None:
        arrays["proven_infeasible"] = infeasible
    for name, r in runs.items():
        arrays[f"{name}.X"] = r.X
        arrays[f"{name}.robustness"] = r.robustness
        arrays[f"{name}.control_cost"] = r.control_cost
        arrays[f"{name}.cluster"] = r.cluster
    return arrays


def describe(result: EvaluateResult, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of the evaluation: Table V."""
    head = f"{result.n_test} test instances, gamma = {result.gamma}\n"
    return head + table_metrics(result.metrics).rstrip("\n")


STAGE = Stage(
    name="evaluate",
    help="evaluate single vs clustering-based controllers on test instances",
    run=run,
    describe=describe,
    force_help="recompute",
    sections=("evaluate",),
    result=EvaluateResult,
)
