"""The controllers' training by backpropagation through time (Algorithm 4): the epochs
of the STL loss, and beyond the paper the imitation of demonstrations, cloned before the
epochs (with DAgger's relabellings) and kept as a term beside the loss
(:mod:`stlsynth.training.imitation`).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stlsynth.errors import StlsynthError
from stlsynth.io import load_npz, save_npz
from stlsynth.models import Controller, rollout
from stlsynth.options import ControllerOptions
from stlsynth.seeding import instance_rng
from stlsynth.stl import Exact, Smooth, robustness
from stlsynth.training.checkpointing import Checkpointing, demonstrations_path
from stlsynth.training.device import (
    check_compiler,
    check_device,
    torch_threads,
    training_device,
)
from stlsynth.training.imitation import (
    Demonstrations,
    imitation_loss,
    imitation_weight,
    relabel,
    require_demonstrations,
)
from stlsynth.training.kernel import training_kernel
from stlsynth.training.log import SCORED_INSTANCES, EpochLog, TrainLog
from stlsynth.training.loop import (
    BestEpoch,
    descend,
    epoch_with_rollback,
    lr_scale,
    train_epochs,
)

__all__ = [
    "fit_controller",
]


def fit_controller(
    model: Controller,
    scenario: Any,
    x0: np.ndarray,
    params: np.ndarray,
    options: ControllerOptions = ControllerOptions(),
    *,
    normalize: bool = True,
    checkpoint: str | Path | None = None,
    config_hash: str = "",
    name: str = "controller",
    progress: Callable[[int, int, dict], None] | None = None,
    demonstrations: Demonstrations | None = None,
) -> tuple[Controller, TrainLog]:
    """Algorithm 4: train a controller on instances by BPTT through the dynamics.

    Loss per batch: ``-mean smooth robustness + gamma * mean control cost`` (eq. (16)), the
    smooth temperature following the schedule; Adam, clipped gradients; seeded first. With
    ``options.imitation`` (beyond the paper) the controller first clones
    ``demonstrations`` (with DAgger's relabellings), and each batch's loss adds their
    imitation term at its annealed weight (:mod:`stlsynth.training.imitation`).

    Parameters
    ----------
    model
        Any :class:`~stlsynth.models.Controller`, trained in place: a fresh one, or a copy
        of a trained one to fine-tune (with ``normalize=False``).
    scenario
        Provides ``system``, ``horizon``, ``gamma``, ``spec(params)`` and ``control_cost``.
    x0, params
        Training instances (N, n_x), (N, N_rows, width).
    options, normalize
        Hyperparameters; whether to fit the model's input statistics on ``x0, params``.
    checkpoint, config_hash, name
        File saved after every epoch and resumed from, the hash it must carry, and the
        name that seeds the epoch shuffles.
    progress
        Called as ``progress(epoch, epochs, info)`` after every epoch.
    demonstrations
        What to imitate where ``options.imitation`` asks (none: a StlsynthError).

    Returns
    -------
    tuple
        ``model`` (on the CPU) and its :class:`~stlsynth.training.TrainLog` (the first
        epoch's time includes the cloning before it).
    """
    require_demonstrations(options.imitation, demonstrations, name)
    data = _training_data(model, x0, params, options, name)
    saving = Checkpointing(checkpoint, config_hash, {"name": name}, progress, ("satisfied",) * 2)
    with torch_threads(options.threads):
        torch.manual_seed(options.seed)
        if normalize:
            model.fit_normalization(*data)
        demos = _imitate_first(model, scenario, demonstrations, options, name, saving)
        opt = torch.optim.Adam(model.parameters(), lr=options.lr, betas=(0.9, options.adam_beta2))
        run, best = _epoch_runner(_Fit(model, opt, scenario, data, options, name), saving, demos)
        log = best.finish(model, opt, train_epochs(model, opt, options.epochs, run, saving))
        return model.to("cpu"), log


@dataclass(frozen=True)
class _Fit:
    """What every epoch of one controller's training works on: the model, its optimiser,
    the scenario, the training data ``(X0, P)`` as tensors, the options, and the name that
    seeds the epoch shuffles."""

    model: Controller
    opt: torch.optim.Optimizer
    scenario: Any
    data: tuple[torch.Tensor, torch.Tensor]
    options: ControllerOptions
    name: str


_DEMO_ARRAYS = ("params", "X", "U", "labelled", "modes")
"""The arrays of :class:`Demonstrations`, in order, by their names in a demonstrations file."""


@dataclass(frozen=True)
class _Imitated:
    """The demonstrations a training imitates, as tensors ``(params, X, U, labelled, modes)`` on
    the model's device, and the seconds its cloning took (added to the first epoch's)."""

    tensors: tuple[torch.Tensor, ...]
    seconds: float


def _imitate_first(
    model: Controller,
    scenario: Any,
    demonstrations: Demonstrations | None,
    options: ControllerOptions,
    name: str,
    saving: Checkpointing,
) -> _Imitated | None:
    """Clone ``demonstrations`` before the first epoch, between DAgger rounds; a training
    that resumes from a checkpoint skips this and reads the gathered demonstrations."""
    imitation = options.imitation
    if not imitation.enabled or demonstrations is None:
        return None
    t0 = time.perf_counter()
    side = None if saving.path is None else demonstrations_path(saving.path)
    if saving.path is not None and saving.path.is_file():
        demos = _gathered(side, saving.config_hash) if imitation.dagger_rounds else demonstrations
        return _Imitated(_as_tensors(model, demos), 0.0)
    demos, rng = demonstrations, instance_rng(options.seed, f"dagger-{name}", 0)
    passes = np.diff(np.linspace(0, imitation.pretrain_passes, imitation.dagger_rounds + 2))
    for r, n_passes in enumerate(passes.round().astype(int)):
        _clone(model, _as_tensors(model, demos), int(n_passes), options, f"{name}-{r}")
        if r < imitation.dagger_rounds:
            demos = demos.join(relabel(model, scenario, demonstrations, imitation, rng)[0])
    if side is not None and imitation.dagger_rounds:
        arrays = dict(zip(_DEMO_ARRAYS, demos.arrays(), strict=True))
        save_npz(side, {**arrays, "config_hash": np.array(saving.config_hash)})
    return _Imitated(_as_tensors(model, demos), time.perf_counter() - t0)


def _gathered(path: Path | None, key: str) -> Demonstrations:
    """The demonstrations a training's DAgger rounds gathered, from ``path``."""
    arrays = load_npz(path) if path is not None and path.is_file() else {}
    if str(arrays.get("config_hash", "")) != key or not set(_DEMO_ARRAYS) <= arrays.keys():
        raise StlsynthError(
            f"{path}: the demonstrations of the checkpoint beside it are missing or of another "
            f"configuration; delete the checkpoint to train afresh"
        )
    return Demonstrations(*(arrays[name] for name in _DEMO_ARRAYS))


def _as_tensors(model: Controller, demos: Demonstrations) -> tuple[torch.Tensor, ...]:
    """``demos`` as tensors of the model's dtype and device (``labelled`` bool, ``modes``
    integer)."""
    like = next(model.parameters())
    out = [torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in demos.arrays()[:3]]
    labelled = torch.as_tensor(demos.labelled, dtype=torch.bool, device=like.device)
    return (*out, labelled, torch.as_tensor(demos.modes, dtype=torch.long, device=like.device))


def _clone(
    model: Controller,
    demos: tuple[torch.Tensor, ...],
    passes: int,
    options: ControllerOptions,
    name: str,
) -> None:
    """``passes`` passes of behaviour cloning over ``demos`` (Adam at ``options.lr``, in
    batches of ``options.batch_size``, clipped gradients)."""
    opt = torch.optim.Adam(model.parameters(), lr=options.lr)
    m = len(demos[0])
    for p in range(passes):
        perm = instance_rng(options.seed, f"clone-{name}", p).permutation(m)
        for lo in range(0, m, options.batch_size):
            b = torch.as_tensor(perm[lo : lo + options.batch_size], device=demos[0].device)
            loss = imitation_loss(model, *(t[b] for t in demos))
            descend(model, opt, loss, 0, options.grad_clip)


def _epoch_runner(
    fit: _Fit, saving: Checkpointing, demos: _Imitated | None = None
) -> tuple[Callable[[int, tuple[EpochLog, ...]], EpochLog], BestEpoch]:
    """``(epoch, log so far) -> entry``: one epoch of ``fit.model``'s training, with the
    rollout kernel ``fit.options`` ask for and their rollbacks
    (:func:`~stlsynth.training.loop.epoch_with_rollback`); and the keeper of its best epoch,
    which sees every entry. The first epoch's wall time includes the cloning of ``demos``."""
    model, opt, options = fit.model, fit.opt, fit.options
    roll = training_kernel(model, fit.scenario, options)
    imitated = None if demos is None else demos.tensors
    one = functools.partial(_controller_epoch, fit, roll, imitated)
    best = BestEpoch(options.keep_epoch == "best", saving)

    def run(epoch: int, log: tuple[EpochLog, ...]) -> EpochLog:
        entry = epoch_with_rollback(model, opt, options, one, epoch, log)
        if demos is not None and not log:
            entry = replace(entry, wall_time=entry.wall_time + demos.seconds)
        best.offer(model, entry, log)
        return entry

    return run, best


def _training_data(
    model: Controller, x0: np.ndarray, params: np.ndarray, options: ControllerOptions, name: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """``x0`` and ``params`` as tensors of the model's dtype and device, the model moved to
    the training device first; both checked, and the compiler too
    (:func:`~stlsynth.training.check_compiler`) and the device
    (:func:`~stlsynth.training.check_device`)."""
    check_device(options.device, "train")
    check_compiler(options)
    like = next(model.to(training_device(options.device)).parameters(), None)
    if like is None:
        raise ValueError(f"{name}: the {type(model).__name__} has no parameters to train")
    if len(x0) < 1:
        raise StlsynthError(f"{name}: no training instances")
    X0 = torch.as_tensor(x0, dtype=like.dtype, device=like.device)
    return X0, torch.as_tensor(params, dtype=like.dtype, device=like.device)


def _imitation_term(
    model: Controller,
    demos: tuple[torch.Tensor, ...] | None,
    options: ControllerOptions,
    name: str,
    epoch: int,
    lo: int,
    n: int,
) -> torch.Tensor | float:
    """The imitation term of the batch starting at instance ``lo`` of ``n`` in ``epoch``:
    its weight (:func:`~stlsynth.training.imitation.imitation_weight`) times the imitation loss of
    a batch of ``demos`` (in an order drawn per epoch, wrapping around); 0 where the weight
    is."""
    weight = imitation_weight(options.imitation, epoch + lo / n)
    if demos is None or weight == 0:
        return 0.0
    m, size = len(demos[0]), options.batch_size
    perm = instance_rng(options.seed, f"imitate-{name}", epoch).permutation(m)
    rows = perm[np.arange(lo, lo + size) % m]
    b = torch.as_tensor(rows, device=demos[0].device)
    return weight * imitation_loss(model, *(t[b] for t in demos))


def _controller_epoch(
    fit: _Fit,
    roll: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    demos: tuple[torch.Tensor, ...] | None,
    epoch: int,
    lr_factor: float = 1.0,
) -> EpochLog:
    """One epoch of Algorithm 4 on ``fit.data = (X0, P)``, the learning rate scaled by
    ``lr_factor`` besides its schedule, each batch's loss with the imitation term of
    ``demos`` at its weight (:func:`_imitation_term`); its log (exact scores after it)."""
    te = time.perf_counter()
    model, opt, scenario, options, name = fit.model, fit.opt, fit.scenario, fit.options, fit.name
    X0, P = fit.data
    n = len(X0)
    ratio = options.temperature_end / options.temperature_start
    sem = Smooth(options.temperature_start * ratio ** (epoch / max(options.epochs - 1, 1)))
    perm = instance_rng(options.seed, f"train-{name}", epoch).permutation(n)
    total = 0.0
    for lo in range(0, n, options.batch_size):
        for group in opt.param_groups:
            group["lr"] = options.lr * lr_factor * lr_scale(options, epoch + lo / n, n)
        b = torch.as_tensor(perm[lo : lo + options.batch_size], device=X0.device)
        X, U = roll(X0[b], P[b])
        rho = robustness(scenario.spec(P[b]), X, sem)
        cost = scenario.control_cost(U, options.control_eps)
        loss = -rho.mean() + scenario.gamma * cost.mean()
        loss = loss + _imitation_term(model, demos, options, name, epoch, lo, n)
        descend(model, opt, loss, epoch, options.grad_clip)
        total += loss.item() * len(b)
    with torch.no_grad():
        x0, p = X0[:SCORED_INSTANCES], P[:SCORED_INSTANCES]
        X, _ = rollout(model, scenario.system, x0, p, scenario.horizon)
        exact = robustness(scenario.spec(p), X, Exact())
    return EpochLog(
        epoch + 1,
        total / n,
        robustness=exact.mean().item(),
        satisfied=(exact > 0).float().mean().item(),
        wall_time=time.perf_counter() - te,
    )
