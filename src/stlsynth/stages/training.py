"""The training of a set of controllers, shared by the train, refine and ablation stages:
in this process, in worker processes of a :class:`~stlsynth.parallel.LocalExecutor`, or as
tasks of a :class:`~stlsynth.parallel.RayExecutor`.

Each controller is one :class:`ControllerJob`, a pure function of its fields (seeded), so
its weights are the same wherever and in whatever order it trains. In worker processes a
controller reports progress through its checkpoint, which it rewrites after every epoch:
the bars here follow the epoch in its header.

A Ray task may run on a machine that does not see the run folder. It is sent the bytes of
the controller's checkpoint (to resume from) and of the one it fine-tunes, and checks a
marker file to tell whether it sees the folder: then it trains in place, as a local worker
does; otherwise in a folder of its own, and returns its final checkpoint's bytes, which are
written here (a controller interrupted there starts again from its last checkpoint here).
"""

from __future__ import annotations

import contextlib
import dataclasses
import secrets
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stlsynth.checkpoints import checkpoint_meta, load_module
from stlsynth.config import ScenarioConfig, TrainConfig
from stlsynth.io import atomic_write_bytes
from stlsynth.models import (
    Controller,
    DeepSetsClassifier,
    ModeConditionedController,
    controller_class,
)
from stlsynth.options import ControllerOptions
from stlsynth.parallel import Executor, LocalExecutor, make_executor
from stlsynth.progress import Progress
from stlsynth.results import ControllerTraining
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages.base import Bars, epoch_callback, progress_bar
from stlsynth.training import (
    Demonstrations,
    best_epoch_path,
    check_compiler,
    compiles_rollout,
    fit_controller,
    training_device,
)

__all__ = [
    "MARKER",
    "ControllerJob",
    "ShippedJob",
    "local_workers",
    "train_controller",
    "train_controllers",
    "train_shipped",
]

MARKER = ".shared"
"""The file of a run folder that tells a Ray task whether it sees the folder (present while
the folder's controllers train on Ray, holding a random token)."""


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
    demonstrations
        The optimal trajectories it imitates where ``options.imitation`` asks for it.
    conditioned_on
        A classifier: the controller is a new
        :class:`~stlsynth.models.ModeConditionedController` holding it, with a mode per
        cluster (``options.controller_class`` is not read); None: see ``init``.
    """

    name: str
    scenario: ScenarioConfig
    x0: np.ndarray
    params: np.ndarray
    options: ControllerOptions
    checkpoint: Path
    key: str
    init: Path | None = None
    demonstrations: Demonstrations | None = None
    conditioned_on: DeepSetsClassifier | None = None


def train_controller(
    job: ControllerJob, progress: Progress | None = None
) -> tuple[ControllerTraining, str]:
    """Train the controller of ``job`` (in this process or a worker).

    Returns
    -------
    tuple
        Its row of ``train.json``, and its epoch log as JSON lines.
    """
    scenario = build_scenario(job.scenario)
    if job.init is not None:
        model = load_module(job.init, kind=Controller)[0]
    elif job.conditioned_on is not None:
        env = scenario.environment()
        model = ModeConditionedController.conditioned_on(
            job.conditioned_on, scenario.system, job.options, env
        )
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
        demonstrations=job.demonstrations,
    )
    row = ControllerTraining(
        n_instances=len(job.x0),
        epochs=len(log.epochs),
        train_time_s=float(sum(e.wall_time for e in log.epochs)),
        final_satisfied=log.final.satisfied,
        final_robustness=log.final.robustness,
        fine_tuned_from_single=job.init is not None,
        device=training_device(job.options.device).type,
        compiled=compiles_rollout(job.options) and len(job.x0) >= job.options.batch_size,
    )
    return row, log.to_json_lines()


def train_controllers(
    rundir: RunDir,
    jobs: Sequence[ControllerJob],
    train: TrainConfig,
    progress: Bars | None = None,
    processes: LocalExecutor | None = None,
) -> Iterator[tuple[str, ControllerTraining]]:
    """Train independent controllers where ``train`` says; yield ``(name, row)`` as each
    finishes, once its epoch log (and its checkpoint, from a Ray task) is in ``rundir``.

    Parameters
    ----------
    rundir
        Where the epoch logs go (``rundir.log(job.name)``).
    jobs
        The controllers.
    train
        Its ``executor``, ``workers`` and ``ray_address``: with ``"local"`` and one worker,
        or a single job, they train one after the other here (and with no job, nowhere:
        no Ray cluster is contacted).
    progress
        Makes one bar per controller, counting epochs.
    processes
        The worker processes of a local training (from :func:`local_workers`), kept open
        by the caller across calls, so that each compiles its rollout kernel once (for
        controllers with at least a batch of instances); None opens them for this call.

    Raises
    ------
    StlsynthError
        When ``train.executor`` is ``"ray"`` and the cluster cannot be reached.
    FieldError
        When a job compiles its rollout for the CPU and no C++ compiler is installed
        (:func:`~stlsynth.training.check_compiler`), before any training; a Ray task raises
        it on its own machine.
    """
    if not jobs:
        return
    if train.executor == "local":  # a Ray task checks its own machine (fit_controller)
        for job in jobs:
            check_compiler(job.options)
    with contextlib.ExitStack() as stack:
        bars = {j.name: stack.enter_context(progress_bar(progress, j.name, "epoch")) for j in jobs}
        local = train.executor == "local"
        if local and (train.n_workers <= 1 or len(jobs) <= 1):
            results = ((job, train_controller(job, bars[job.name])) for job in jobs)
        elif local:
            pool = processes
            if pool is None:
                pool = stack.enter_context(LocalExecutor(min(train.n_workers, len(jobs))))
            results = _elsewhere(jobs, pool, bars)
        else:
            address, workers = train.ray_address, train.n_workers
            pool = make_executor("ray", workers, address, "train.ray_address")
            marker = stack.enter_context(_marker(rundir))
            results = _elsewhere(jobs, stack.enter_context(pool), bars, marker)
        for job, (row, lines) in results:
            rundir.write(rundir.log(job.name), lines.encode())
            bars[job.name].update(row.epochs, job.options.epochs)
            yield job.name, row


@contextlib.contextmanager
def local_workers(train: TrainConfig) -> Iterator[LocalExecutor | None]:
    """The worker processes that :func:`train_controllers` trains in locally, for the
    ``with`` block (None where it trains in this process or on Ray)."""
    if train.executor != "local" or train.n_workers <= 1:
        yield None
        return
    with LocalExecutor(train.n_workers) as pool:
        yield pool


def _elsewhere(
    jobs: Sequence[ControllerJob],
    pool: Executor,
    bars: dict[str, Progress],
    marker: tuple[Path, str] | None = None,
) -> Iterator[tuple[ControllerJob, tuple[ControllerTraining, str]]]:
    """Train ``jobs`` in ``pool``'s workers, largest first (so that the longest does not
    start last), the bars following their checkpoints; with a ``marker``, as
    :class:`ShippedJob` tasks."""
    order = sorted(jobs, key=lambda j: -len(j.x0))

    def follow() -> None:
        for job in order:
            epoch = checkpoint_meta(job.checkpoint).get("epoch")
            if epoch:
                bars[job.name].update(epoch, job.options.epochs)

    if marker is None:
        tasks = pool.map_unordered(train_controller, [(j,) for j in order], while_waiting=follow)
        yield from ((order[i], result) for i, result in tasks)
        return
    shipped = [(ShippedJob.of(job, marker),) for job in order]
    for i, (row, lines, weights) in pool.map_unordered(
        train_shipped, shipped, while_waiting=follow
    ):
        if weights is not None:
            atomic_write_bytes(order[i].checkpoint, weights)
            best_epoch_path(order[i].checkpoint).unlink(missing_ok=True)  # ended remotely
        yield order[i], (row, lines)


@contextlib.contextmanager
def _marker(rundir: RunDir) -> Iterator[tuple[Path, str]]:
    """A file in ``rundir`` holding a random token, removed afterwards: a task that reads
    the token there sees the run folder."""
    rundir.path.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(16)
    path = rundir.path / MARKER
    path.write_text(token)
    try:
        yield path, token
    finally:
        path.unlink(missing_ok=True)


@dataclass(frozen=True, eq=False)
class ShippedJob:
    """A :class:`ControllerJob` with the bytes of the files it reads, for a task on a
    machine that may not see the run folder.

    Attributes
    ----------
    job
        The controller.
    checkpoint
        Its checkpoint's bytes (None: there is none yet).
    best
        The bytes of its best epoch's file (:func:`~stlsynth.training.best_epoch_path`; None:
        there is none).
    init
        The bytes of ``job.init`` (None where ``job.init`` is None).
    marker
        A file of the run folder and the token it holds.
    """

    job: ControllerJob
    checkpoint: bytes | None
    best: bytes | None
    init: bytes | None
    marker: tuple[Path, str]

    @classmethod
    def of(cls, job: ControllerJob, marker: tuple[Path, str]) -> ShippedJob:
        """``job`` with its files' bytes.

        Raises
        ------
        OSError
            When ``job.init`` cannot be read.
        """
        saved, best = (_bytes_if_any(p) for p in (job.checkpoint, best_epoch_path(job.checkpoint)))
        init = None if job.init is None else job.init.read_bytes()
        return cls(job, saved, best, init, marker)


def _bytes_if_any(path: Path) -> bytes | None:
    """The bytes of the file ``path``, None where there is none."""
    return path.read_bytes() if path.is_file() else None


def train_shipped(shipped: ShippedJob) -> tuple[ControllerTraining, str, bytes | None]:
    """Train a shipped controller (a Ray task): in place where its marker is seen, else in a
    folder of its own.

    Returns
    -------
    tuple
        Its row of ``train.json``, its epoch log as JSON lines, and its final checkpoint's
        bytes (None when it trained in place).
    """
    path, token = shipped.marker
    try:
        seen = path.read_text() == token
    except OSError:  # not there, or not readable: another machine's file system
        seen = False
    if seen:
        return (*train_controller(shipped.job), None)
    with tempfile.TemporaryDirectory() as folder:
        job = shipped.job
        checkpoint = Path(folder) / job.checkpoint.name
        for path, data in zip(
            (checkpoint, best_epoch_path(checkpoint)), (shipped.checkpoint, shipped.best)
        ):
            if data is not None:
                path.write_bytes(data)
        init = None
        if shipped.init is not None:
            init = Path(folder) / "init.safetensors"
            init.write_bytes(shipped.init)
        job = dataclasses.replace(job, checkpoint=checkpoint, init=init)
        return (*train_controller(job), checkpoint.read_bytes())
