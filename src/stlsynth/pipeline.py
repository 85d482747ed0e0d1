"""The experiment's stages, each reading the artifacts of the one before from a run folder.

So far: the solve stage (Algorithm 1, lines 1-4). Layout of a run folder::

    runs/NAME/config.toml         the resolved configuration
    runs/NAME/solve/              shards and manifest.json of the solve stage
    runs/NAME/optimal.npz         the OptimalSet, once every shard is done
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import numpy as np

from stlsynth.config import ExperimentConfig, dump_config
from stlsynth.data import OptimalSet, ShardStore, atomic_write_text
from stlsynth.parallel import Executor, make_executor
from stlsynth.progress import NullProgress, Progress
from stlsynth.trajopt.run import solve_shard

__all__ = ["solve_stage"]

log = logging.getLogger(__name__)


def solve_stage(
    config: ExperimentConfig,
    run_dir: str | Path,
    *,
    force: bool = False,
    progress: Progress | None = None,
    executor: Executor | None = None,
) -> OptimalSet:
    """Solve ``config.solve.n`` instances into ``run_dir/optimal.npz``, resumably.

    Finished shards are kept: a run interrupted at any point continues where it stopped and
    gives the same arrays (up to the wall times) as one that was never interrupted. With
    ``force`` the stage's previous results are deleted first.

    Parameters
    ----------
    config
        The experiment configuration (``scenario`` and ``solve`` sections are used).
    run_dir
        The run folder.
    force
        Recompute even if results for this configuration exist.
    progress
        Receives ``update(solved, n, satisfied=fraction)`` after each shard.
    executor
        Where shards run (default: from ``config.solve``).

    Returns
    -------
    OptimalSet
        ``n`` rows ordered by instance number.
    """
    run_dir = Path(run_dir)
    progress = progress or NullProgress()
    cfg = config.solve
    shard_dir = run_dir / "solve"
    if force and shard_dir.exists():
        shutil.rmtree(shard_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.toml", dump_config(config))
    store = ShardStore(shard_dir, cfg.results_hash(config.scenario), cfg.n, cfg.shard_size)
    done = sorted(store.done())
    solved = sum(len(store.shard_items(s)) for s in done)
    satisfied = sum(_n_satisfied(store.read(s)) for s in done)
    progress.update(solved, cfg.n, satisfied=f"{satisfied / max(solved, 1):.1%}")
    pending = store.pending()
    if pending:
        log.info("solve: %d of %d shards to compute", len(pending), store.n_shards)
        tasks = [(config.scenario, cfg, store.shard_items(s)) for s in pending]
        own = executor is None
        executor = executor or make_executor(cfg.executor, cfg.n_workers, cfg.ray_address)
        try:
            for i, arrays in executor.map_unordered(solve_shard, tasks):
                store.write(pending[i], arrays)
                solved += len(store.shard_items(pending[i]))
                satisfied += _n_satisfied(arrays)
                progress.update(solved, cfg.n, satisfied=f"{satisfied / solved:.1%}")
        finally:
            if own:
                executor.close()
    parts = [OptimalSet.from_arrays(a) for a in store.read_all(range(store.n_shards))]
    result = OptimalSet.concatenate(parts).sorted()
    keep = result.index < cfg.n
    result = dataclasses.replace(
        result, **{f.name: getattr(result, f.name)[keep] for f in dataclasses.fields(result)}
    )
    result.save(run_dir / "optimal.npz")
    return result


def _n_satisfied(arrays: dict[str, np.ndarray]) -> int:
    return int(np.sum((arrays["robustness"] > 0) & ~arrays["failed"]))
