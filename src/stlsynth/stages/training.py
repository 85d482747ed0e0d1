"""The training of a set of controllers, shared by the train and refine stages: in this
process, or in worker processes of a :class:`~stlsynth.parallel.LocalExecutor`.

Each controller is one :class:`ControllerJob`, a pure function of its fields (seeded), so
its weights are the same wherever and in whatever order it trains. In worker processes a
controller reports progress through its checkpoint, which it rewrites after every epoch:
the bars here follow the epoch in its header.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stlsynth.checkpoints import checkpoint_meta, load_module
from stlsynth.config import ScenarioConfig
from stlsynth.models import Controller, controller_class
from stlsynth.parallel import LocalExecutor
from stlsynth.progress import Progress
from stlsynth.results import ControllerTraining
from stlsynth.rundir import RunDir
from stlsynth.stages.base import Bars, epoch_callback, progress_bar
from stlsynth.train import ControllerOptions, fit_controller, training_device

__all__ = ["ControllerJob", "train_controller", "train_controllers"]


@dataclass(frozen=True, eq=False)
class ControllerJob:
    """One controller to train (picklable, for a worker process).

    Attributes
    ----------
    name
        The controller's name (``"single"``, ``"cluster-<c>"``, ...): it seeds the epoch
        shuffles and names the epoch log.
    scenario
        The scenario it is trained on.
    x0, params
        Its training instances, (N, n_x) and (N, N_rows, width).
    options
        How it is trained.
    checkpoint
        Its checkpoint, saved after every epoch and resumed from.
    key
        The configuration hash its checkpoint must carry.
    init
        The checkpoint of a trained controller to fine-tune a copy of (None: a new
        controller of ``options.controller_class``, its input statistics fitted to ``x0``).
    """

    name: str
    scenario: ScenarioConfig
    x0: np.ndarray
    params: np.ndarray
    options: ControllerOptions
    checkpoint: Path
    key: str
    init: Path | None = None


def train_controller(
    job: ControllerJob, progress: Progress | None = None
) -> tuple[ControllerTraining, str]:
    """Train the controller of ``job`` (in this process or a worker).

    Returns
    -------
    tuple
        Its row of ``train.json``, and its epoch log as JSON lines.
    """
    scenario = job.scenario.build()
    if job.init is not None:
        model = load_module(job.init, kind=Controller)[0]
    else:
        kind = controller_class(job.options.controller_class)
        model = kind.for_system(scenario.system, job.options, scenario.environment())
    _, log = fit_controller(
        model,
        scenario,
        job.x0,
        job.params,
        job.options,
        normalize=job.init is None,
        checkpoint=job.checkpoint,
        config_hash=job.key,
        name=job.name,
        progress=None if progress is None else epoch_callback(progress),
    )
    row = ControllerTraining(
        n_instances=len(job.x0),
        epochs=len(log.epochs),
        train_time_s=float(sum(e.wall_time for e in log.epochs)),
        final_satisfied=log.epochs[-1].satisfied,
        final_robustness=log.epochs[-1].robustness,
        fine_tuned_from_single=job.init is not None,
        device=training_device(job.options.device).type,
    )
    return row, log.to_json_lines()


def train_controllers(
    rundir: RunDir,
    jobs: Sequence[ControllerJob],
    workers: int,
    progress: Bars | None = None,
) -> Iterator[tuple[str, ControllerTraining]]:
    """Train independent controllers, up to ``workers`` at a time; yield ``(name, row)``
    as each finishes, once its epoch log is recorded in ``rundir``.

    Parameters
    ----------
    rundir
        Where the epoch logs go (``rundir.log(job.name)``).
    jobs
        The controllers.
    workers
        Processes; with 1, or a single job, they train one after the other here.
    progress
        Makes one bar per controller, counting epochs.
    """
    with contextlib.ExitStack() as stack:
        bars = {j.name: stack.enter_context(progress_bar(progress, j.name, "epoch")) for j in jobs}
        if workers <= 1 or len(jobs) <= 1:
            results = ((job, train_controller(job, bars[job.name])) for job in jobs)
        else:
            results = _in_workers(jobs, min(workers, len(jobs)), bars)
        for job, (row, lines) in results:
            rundir.write(rundir.log(job.name), lines.encode())
            bars[job.name].update(row.epochs, job.options.epochs)
            yield job.name, row


def _in_workers(
    jobs: Sequence[ControllerJob], workers: int, bars: dict[str, Progress]
) -> Iterator[tuple[ControllerJob, tuple[ControllerTraining, str]]]:
    """Train ``jobs`` in ``workers`` processes, largest first (so that the longest does not
    start last), the bars following their checkpoints."""
    order = sorted(jobs, key=lambda j: -len(j.x0))

    def follow() -> None:
        for job in order:
            epoch = checkpoint_meta(job.checkpoint).get("epoch")
            if epoch:
                bars[job.name].update(epoch, job.options.epochs)

    with LocalExecutor(workers) as pool:
        tasks = [(job,) for job in order]
        for i, result in pool.map_unordered(train_controller, tasks, while_waiting=follow):
            yield order[i], result
