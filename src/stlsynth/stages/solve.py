"""The solve stage (Algorithm 1, lines 1-4): the optimal control of ``solve.n`` random
instances, in shards, resumably.

Its result is the :class:`~stlsynth.data.OptimalSet` itself (the data every later stage
reads, ``optimal.npz``); :meth:`SolveSummary.from_optimal
<stlsynth.results.SolveSummary.from_optimal>` gives the little the report says of it.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil

import numpy as np

from stlsynth.config import ExperimentConfig, dump_config
from stlsynth.data import OptimalSet
from stlsynth.errors import ConfigError
from stlsynth.io import atomic_write_text
from stlsynth.parallel import Executor, make_executor
from stlsynth.progress import Progress
from stlsynth.rundir import RunDir, locked
from stlsynth.scenarios import build_scenario, check_sampling
from stlsynth.shards import ShardStore
from stlsynth.stages.base import Argument, Bars, Folder, Stage, checked, progress_bar
from stlsynth.stages.keys import stage_key
from stlsynth.trajopt.run import solve_shard

__all__ = ["STAGE", "describe", "run"]

log = logging.getLogger(__name__)


@checked
@locked(create=True)
def run(
    config: ExperimentConfig,
    rundir: Folder,
    *,
    force: bool = False,
    progress: Bars | None = None,
    executor: Executor | None = None,
) -> OptimalSet:
    """Solve ``config.solve.n`` instances into ``rundir.optimal``, resumably.

    Finished shards are kept: a run interrupted at any point continues where it stopped and
    gives the same arrays (up to the wall times) as one that was never interrupted. With
    ``force`` the stage's previous results are deleted first. Shards are checked against
    the hashes and instance numbers their manifest records; ``config.toml`` is written
    once the shards on disk are known to belong to ``config`` and to be intact, so a
    refused call leaves the folder as it was.

    Parameters
    ----------
    config
        The experiment configuration (``scenario`` and ``solve`` sections are used).
    rundir
        The run folder, created if it does not exist.
    force
        Recompute even if results for this configuration exist.
    progress
        Makes the bar ``"solve"``, updated as ``update(solved, n, satisfied=fraction)``
        after each shard.
    executor
        Where shards run (default: from ``config.solve``).

    Returns
    -------
    OptimalSet
        ``n`` rows ordered by instance number.
    """
    rundir = RunDir(rundir)
    cfg = config.solve
    # A sampler that cannot always draw an instance is refused before anything is written.
    check_sampling(build_scenario(config.scenario), cfg.seed)
    if force and rundir.shards.exists():
        shutil.rmtree(rundir.shards)
    store = ShardStore(
        rundir.shards, stage_key(config, "solve_shard"), cfg.n, cfg.resolved_shard_size
    )
    with progress_bar(progress, "solve", "solved") as bar:
        counts = _verified_counts(store)  # each shard is read and verified
        atomic_write_text(rundir.config, dump_config(config))
        _solve_pending(config, store, counts, bar, executor)
    result = _gathered(store, cfg.n)
    rundir.write_npz(rundir.optimal, result.to_arrays(), stage_key(config, "solve"))
    _check_not_all_failed(result, rundir)
    return result


def _check_not_all_failed(result: OptimalSet, rundir: RunDir) -> None:
    """Raise when every instance failed (what was computed is already written)."""
    if len(result) and bool(result.failed.all()):
        first = str(result.status[0])
        raise ConfigError(
            f"solve: every one of the {len(result)} instances failed "
            f"(first: {first!r}); check the scenario and solver options "
            f"(results written to {rundir.optimal})"
        )


def _n_satisfied(arrays: dict[str, np.ndarray]) -> int:
    return int(np.sum((arrays["robustness"] > 0) & ~arrays["failed"]))


def _verified_counts(store: ShardStore) -> list[int]:
    """``[solved, satisfied]`` over the shards done, each read (and so verified)."""
    done = sorted(store.done())
    solved = sum(len(store.shard_items(s)) for s in done)
    return [solved, sum(_n_satisfied(store.read(s)) for s in done)]


def _solve_pending(
    config: ExperimentConfig,
    store: ShardStore,
    counts: list[int],
    bar: Progress,
    executor: Executor | None,
) -> None:
    """Solve the shards not done, recording each; ``counts`` (solved, satisfied) grow."""
    n = config.solve.n
    bar.update(counts[0], n, satisfied=f"{counts[1] / max(counts[0], 1):.1%}")
    pending = store.pending()
    if not pending:
        return
    log.info("solve: %d of %d shards to compute", len(pending), store.n_shards)
    tasks = [(config.scenario, config.solve, store.shard_items(s)) for s in pending]
    cfg = config.solve
    own = executor is None
    executor = executor or make_executor(
        cfg.executor, cfg.n_workers, cfg.ray_address, "solve.ray_address"
    )
    try:
        for i, arrays in executor.map_unordered(solve_shard, tasks):
            store.write(pending[i], arrays)
            counts[0] += len(store.shard_items(pending[i]))
            counts[1] += _n_satisfied(arrays)
            bar.update(counts[0], n, satisfied=f"{counts[1] / counts[0]:.1%}")
    finally:
        if own:
            executor.close()


def _gathered(store: ShardStore, n: int) -> OptimalSet:
    """The solutions of every shard, instances ``0..n-1`` in order."""
    parts = [OptimalSet.from_arrays(a) for a in store.read_all(range(store.n_shards))]
    result = OptimalSet.concatenate(parts).sorted()
    keep = result.index < n
    return dataclasses.replace(
        result, **{f.name: getattr(result, f.name)[keep] for f in dataclasses.fields(result)}
    )


def describe(result: OptimalSet, config: ExperimentConfig, rundir: RunDir) -> str:
    """What the command line says of a solved set."""
    return (
        f"solved {len(result)} instances with {config.solve.solver}: "
        f"{result.satisfied.mean():.1%} satisfied, "
        f"median robustness {np.median(result.robustness):.3f}, "
        f"median control cost {np.median(result.control_cost):.2f}, "
        f"median objective {np.median(result.objective):.3f}, "
        f"{int(result.failed.sum())} failed\n"
        f"wrote {rundir.optimal}"
    )


STAGE = Stage(
    name="solve",
    help="solve the optimal-control problem for many random instances",
    description="Solve paper eq. (12) for random instances of the configured scenario, in "
    "parallel and resumably (rerunning continues an interrupted run).",
    run=run,
    describe=describe,
    folder_help="run folder, e.g. runs/NAME",
    force_help="discard previous results",
    arguments=(
        Argument("--n", "number of instances (overrides solve.n)", int, overrides="solve.n"),
        Argument(
            "--solver",
            "ipopt, batched or hybrid (overrides solve.solver)",
            overrides="solve.solver",
        ),
        Argument(
            "--executor", "local or ray (overrides solve.executor)", overrides="solve.executor"
        ),
        Argument("--workers", "local processes, 0 = all cores", int, overrides="solve.workers"),
        Argument("--ray-address", "Ray cluster address", overrides="solve.ray_address"),
    ),
    creates_folder=True,
    sections=("scenario", "solve"),
    part="solve_shard",
)
