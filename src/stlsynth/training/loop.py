"""The epoch loop every training shares: resume from a matching checkpoint, run the
epochs left with checks that loss and weights stay finite, undo an epoch whose score falls
(rollback), keep the best epoch's weights, and the learning-rate schedule (:func:`lr_scale`).

:func:`train_epochs`, :func:`resume`, :func:`epoch_with_rollback`, :class:`BestEpoch`,
:func:`check_loss`, :func:`descend` and :func:`check_finite` are shared by the classifier's
and the controllers' training; the public API is :func:`lr_scale`.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from stlsynth.checkpoints import checkpoint_meta, load_module, restore_optimizer, save_module
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import Controller
from stlsynth.options import ControllerOptions
from stlsynth.training.checkpointing import Checkpointing, best_epoch_path
from stlsynth.training.log import MAX_ROLLBACKS, EpochLog, TrainLog

__all__ = [
    "lr_scale",
]


def resume(
    path: Path | None, module: torch.nn.Module, optimizer: torch.optim.Optimizer, key: str
) -> tuple[int, list[EpochLog]]:
    """Load a matching checkpoint into ``module`` and ``optimizer``: (next epoch, log).

    The checkpoint is verified (:func:`~stlsynth.checkpoints.load_module`) and must hold
    the same kind and architecture as ``module`` and the configuration hash ``key``.
    """
    if path is None or not path.is_file():
        return 0, []
    saved, meta, optim = load_module(path, kind=type(module))
    if meta.get("config_hash") != key:
        raise ConfigError(
            f"{path} was trained with another configuration; delete it to train afresh"
        )
    have, want = saved.architecture(), module.architecture()
    if have != want:
        diff = ", ".join(
            f"{k} {have.get(k)!r}, not {want.get(k)!r}"
            for k in sorted(have)
            if have[k] != want.get(k)
        )
        raise StlsynthError(
            f"model file {str(path)!r} holds another architecture than the one being trained: "
            f"{diff}"
        )
    module.load_state_dict(saved.state_dict())
    restore_optimizer(optimizer, optim, path)
    try:
        return int(meta["epoch"]), [EpochLog(**e) for e in meta.get("log", [])]
    except (KeyError, TypeError, ValueError) as err:
        raise StlsynthError(
            f"model file {str(path)!r}: its epoch or log is malformed ({err})"
        ) from None


def train_epochs(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    epochs: int,
    run_epoch: Callable[[int, tuple[EpochLog, ...]], EpochLog],
    saving: Checkpointing,
) -> TrainLog:
    """Run ``run_epoch(epoch, log so far)`` for the epochs a matching checkpoint has not
    done, saving after each.

    A checkpoint at ``saving.path`` is resumed from (see :func:`resume`); after every epoch
    the model, the optimiser and the log so far are saved there and ``saving.progress`` is
    called.
    """
    start, log = resume(saving.path, model, opt, saving.config_hash)
    t0 = time.perf_counter()
    for epoch in range(start, epochs):
        entry = run_epoch(epoch, tuple(log))
        check_finite(model, entry, epoch)
        log.append(entry)
        if saving.path is not None:
            saving.save(model, opt, log)
        if saving.progress is not None:
            key, attribute = saving.shown
            saving.progress(epoch + 1, epochs, {key: getattr(entry, attribute)})
    return TrainLog(tuple(log), time.perf_counter() - t0)


_DIVERGED_HINT = "a smaller learning rate may help"


def check_loss(loss: torch.Tensor | float, epoch: int) -> None:
    """Refuse a batch or epoch loss that is not finite, before the step or save it would feed."""
    if not math.isfinite(float(loss)):
        raise StlsynthError(
            f"training diverged: the loss is not finite at epoch {epoch + 1}; {_DIVERGED_HINT}"
        )


def descend(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    loss: torch.Tensor,
    epoch: int,
    grad_clip: float | None = None,
) -> None:
    """One step of ``opt`` on a batch's ``loss``: refused where the loss is not finite
    (:func:`check_loss`), the gradients of ``model`` clipped to norm ``grad_clip`` where
    one is given."""
    check_loss(loss.detach(), epoch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()


def check_finite(model: torch.nn.Module, entry: EpochLog, epoch: int) -> None:
    """Refuse an epoch whose loss or resulting weights are not finite (before it is saved)."""
    hint = _DIVERGED_HINT
    check_loss(entry.loss, epoch)
    with torch.no_grad():
        if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
            raise StlsynthError(
                f"training diverged: the weights are not finite after epoch {epoch + 1}; {hint}"
            )


def epoch_with_rollback(
    model: Controller,
    opt: torch.optim.Optimizer,
    options: ControllerOptions,
    run: Callable[[int, float], EpochLog],
    epoch: int,
    log: tuple[EpochLog, ...],
) -> EpochLog:
    """``run(epoch, lr_factor)`` at ``0.5 ** rollbacks``, undone (the model and optimiser
    restored) and run again at half the rate while its scored satisfaction lies more than
    ``options.rollback`` below the best of ``log``; its entry's wall time is that of every
    attempt. A fine-tuning's first epoch has no earlier score to fall below."""
    rollbacks, spent = (log[-1].rollbacks if log else 0), 0.0
    saved = copy.deepcopy((model.state_dict(), opt.state_dict())) if options.rollback else None
    while True:
        entry = run(epoch, 0.5**rollbacks)
        spent += entry.wall_time
        entry = replace(entry, rollbacks=rollbacks, wall_time=spent)
        floor = max(e.satisfied for e in log) - options.rollback if log else -math.inf
        if saved is None or rollbacks >= MAX_ROLLBACKS or not entry.satisfied < floor:
            return entry
        weights, state = copy.deepcopy(saved)
        model.load_state_dict(weights)
        opt.load_state_dict(state)
        rollbacks += 1


@dataclass
class BestEpoch:
    """The weights of the best-scoring epoch so far (by its log entry's ``score``: the
    controllers' ``satisfied``, the classifier's ``val_accuracy``), where ``enabled``: in
    memory, and in a file beside the checkpoint (its name and ``.best``) until the training
    has finished."""

    enabled: bool
    saving: Checkpointing
    score: str = "satisfied"
    weights: dict | None = None
    ran: bool = False

    @property
    def path(self) -> Path | None:
        """The file of the best epoch's weights, if the training has a checkpoint."""
        return None if self.saving.path is None else best_epoch_path(self.saving.path)

    def offer(self, model: torch.nn.Module, entry: EpochLog, log: tuple[EpochLog, ...]) -> None:
        """Keep ``model``'s weights if ``entry`` scores above every earlier epoch."""
        self.ran = True
        score = getattr(entry, self.score)
        if self.enabled and all(score > getattr(e, self.score) for e in log):
            self.weights = copy.deepcopy(model.state_dict())
            if self.path is not None:
                meta = {"epoch": entry.epoch, "config_hash": self.saving.config_hash}
                save_module(self.path, model, meta)

    def finish(self, model: torch.nn.Module, opt: torch.optim.Optimizer, log: TrainLog) -> TrainLog:
        """Load the best epoch's weights into ``model`` and end the checkpoint with them."""
        if not self.enabled or not log.epochs:
            return log
        scores = [getattr(e, self.score) for e in log.epochs]
        kept = 1 + scores.index(max(scores))
        if self.weights is None and self._finished(kept):
            self.path.unlink(missing_ok=True)  # type: ignore[union-attr]
            return replace(log, kept=kept)
        if self.weights is None:
            self.weights = self._read(model, kept)
        model.load_state_dict(self.weights)
        if self.saving.path is not None:
            self.saving.save(model, opt, list(log.epochs), kept=kept)
            self.path.unlink(missing_ok=True)  # type: ignore[union-attr]
        return replace(log, kept=kept)

    def _finished(self, kept: int) -> bool:
        """Whether the checkpoint, untouched by this process, already ends with epoch
        ``kept``'s weights."""
        path = self.saving.path
        return not self.ran and path is not None and checkpoint_meta(path).get("kept") == kept

    def _read(self, model: torch.nn.Module, kept: int) -> dict:
        """The weights in the best epoch's file, which must be of epoch ``kept``."""
        if self.path is None or not self.path.is_file():
            raise StlsynthError(
                f"{self.path}: the best epoch's weights are missing; delete "
                f"{self.saving.path} to train afresh"
            )
        saved, meta, _ = load_module(self.path, kind=type(model))
        if meta.get("config_hash") != self.saving.config_hash or meta.get("epoch") != kept:
            raise StlsynthError(
                f"{self.path} holds epoch {meta.get('epoch')} of a training, not the best epoch "
                f"{kept} of {self.saving.path}'s; delete both to train afresh"
            )
        return saved.state_dict()


def lr_scale(options: ControllerOptions, epochs_done: float, n: int) -> float:
    """The factor on ``options.lr`` for the batch that starts after ``epochs_done`` epochs.

    Parameters
    ----------
    options
        ``lr_schedule``, ``epochs``, ``warmup_epochs`` and ``batch_size`` are read.
    epochs_done
        Epochs completed before this batch, fractional (``epoch + first_index / n``).
    n
        Training instances per epoch.

    Returns
    -------
    float
        Cosine: ``0.05 + 0.95 (1 + cos(pi epochs_done / epochs)) / 2`` (1 at the start, 0.05
        at the end), constant: 1; times ``(epochs_done + batch_size / n) / warmup_epochs``
        while ``epochs_done < warmup_epochs`` (the batch's end, so the first step moves).
    """
    scale = 1.0
    if options.lr_schedule == "cosine":
        scale = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epochs_done / options.epochs))
    if epochs_done < options.warmup_epochs:
        scale *= min(1.0, (epochs_done + options.batch_size / n) / options.warmup_epochs)
    return scale
