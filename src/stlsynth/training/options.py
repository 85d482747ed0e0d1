"""The options of a training and its log: :class:`ClassifierOptions` (Algorithm 2),
:class:`ControllerOptions` (Algorithm 4), :class:`EpochLog` and :class:`TrainLog`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Literal

from stlsynth.models import controller_class
from stlsynth.training.device import check_device
from stlsynth.training.imitation import ImitationOptions
from stlsynth.validation import (
    FieldError,
    at_least,
    at_most,
    between,
    check_fields,
    each,
    nested,
    non_empty,
    option,
    positive,
    seed_option,
)

__all__ = [
    "MAX_ROLLBACKS",
    "SCORED_INSTANCES",
    "ClassifierOptions",
    "ControllerOptions",
    "EpochLog",
    "TrainLog",
]


@dataclass(frozen=True)
class EpochLog:
    """One epoch: mean loss, and for controllers the exact robustness and satisfaction on the
    training instances after the epoch (the first :data:`SCORED_INSTANCES` of them at most),
    or for the classifier the accuracies; ``rollbacks``: how many times a controller's
    training has undone an epoch so far (``ControllerOptions.rollback``), this one's
    undone attempts included; ``wall_time`` counts those attempts too."""

    epoch: int
    loss: float
    robustness: float = float("nan")
    satisfied: float = float("nan")
    train_accuracy: float = float("nan")
    val_accuracy: float = float("nan")
    wall_time: float = 0.0
    rollbacks: int = 0


@dataclass(frozen=True)
class TrainLog:
    """Every epoch's :class:`EpochLog`, the total wall time in seconds, and ``kept``: the
    epoch (from 1) whose weights the training returned where it kept the best one
    (``ControllerOptions.keep_epoch``; None: the last)."""

    epochs: tuple[EpochLog, ...] = ()
    wall_time: float = 0.0
    kept: int | None = None

    @property
    def final(self) -> EpochLog:
        """The entry of the epoch whose weights the training returned."""
        return self.epochs[(self.kept or len(self.epochs)) - 1]

    def to_json_lines(self) -> str:
        """One JSON object per epoch."""
        return "".join(json.dumps(asdict(e)) + "\n" for e in self.epochs)


@dataclass(frozen=True)
class ClassifierOptions:
    """Algorithm 2 (paper Table II): Adam, cross-entropy, a held-out split.

    ``keep_epoch``: the weights the training returns and its checkpoint ends with, the last
    epoch's (the paper) or ``"best"``: those of the epoch with the highest held-out accuracy
    (the first of equals; needs a held-out split, ``val_fraction`` > 0). Its held-out
    accuracy then no longer estimates unseen instances', since it chose the epoch.
    """

    lr: float = option(1e-3, positive(), at_most(1e6))
    epochs: int = option(500, at_least(1))
    batch_size: int = option(32, at_least(1))
    val_fraction: float = option(0.2, between(0, 1, hi_open=True))
    hidden_a: tuple[int, ...] = option((128, 128), non_empty(), each(at_least(1), at_most(65536)))
    hidden_b: tuple[int, ...] = option((64, 64), each(at_least(1), at_most(65536)))
    seed: int = seed_option()
    threads: int | None = option(1, at_least(1), at_most(1024))
    keep_epoch: Literal["last", "best"] = option("last", omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "classify")
        if self.keep_epoch == "best" and self.val_fraction == 0:
            raise FieldError(
                "keep_epoch",
                'must be "last" without a held-out split (val_fraction = 0), got "best"',
                "classify",
            )


@dataclass(frozen=True)
class ControllerOptions:
    """Algorithm 4 (paper Table III: lr 1e-2, 30 epochs, batch 8, 1 layer of 32).

    ``temperature_start`` -> ``temperature_end``: geometric schedule of the smooth robustness over
    the epochs. ``grad_clip``: maximum gradient norm. ``control_eps``: the epsilon under the
    control cost's square root. ``lr_schedule``: ``"constant"`` (the paper) or ``"cosine"``
    (decayed per batch to 5% of ``lr`` at the last epoch). ``warmup_epochs``: the schedule's
    rate is multiplied by a ramp rising linearly (per batch) from 0 to 1 over this many epochs
    (0: no warm-up; see :func:`~stlsynth.training.lr_scale`). ``threads``: torch threads while
    training (default 1, see :func:`~stlsynth.training.torch_threads`). ``controller_class``:
    the :class:`~stlsynth.models.Controller` a new controller is built as
    (:meth:`~stlsynth.models.Controller.for_system`), by registered kind or
    ``"package.module:Class"`` (see :func:`~stlsynth.models.controller_class`). ``device``:
    where the controller trains, ``"cpu"``, ``"cuda"`` (refused where torch sees no CUDA device)
    or ``"auto"`` (CUDA where there is one); see :func:`~stlsynth.training.training_device`.
    ``compile``: the training rollouts (controller and system over the horizon, forward and
    backward) run as one ``torch.compile`` kernel, compiled for batches of ``batch_size`` (a
    smaller last batch runs eagerly; :func:`~stlsynth.training.rollout_kernel`); the same values
    within float32 rounding. On the CPU it needs a C++ compiler, and training is refused where
    none is installed (:func:`~stlsynth.training.check_compiler`); ``"auto"`` compiles where it
    can and trains eagerly elsewhere (:func:`~stlsynth.training.compiles_rollout`).
    ``rollback``: an epoch after which the scored satisfaction rate (:data:`SCORED_INSTANCES`)
    lies more than this below the best epoch's so far is undone, weights and optimiser state,
    and run again at half the learning rate, which stays halved (at most :data:`MAX_ROLLBACKS`
    times in a training; 0: never). ``adam_beta2``: the decay of Adam's second-moment estimate
    (its first, ``beta1``, is 0.9): 0.99 remembers about 100 steps, the default 0.999 about
    1 000. ``keep_epoch``: the weights the training returns and its checkpoint ends with, the
    last epoch's or ``"best"``: those of the epoch with the highest scored satisfaction (the
    first of equals; kept beside the checkpoint while it trains,
    :func:`~stlsynth.training.best_epoch_path`; see :attr:`TrainLog.kept`). ``imitation``:
    beyond the paper, the optimal controls imitated first and beside the STL loss
    (:class:`~stlsynth.training.imitation.ImitationOptions`; off by default).
    """

    lr: float = option(1e-2, positive(), at_most(1e6))
    epochs: int = option(30, at_least(1))
    batch_size: int = option(8, at_least(1))
    hidden: int = option(32, at_least(1), at_most(65536))
    cell: Literal["lstm", "gru", "rnn"] = "lstm"
    grad_clip: float = option(1.0, positive(), at_most(1e6))
    temperature_start: float = option(5.0, positive(), at_most(1e6))
    temperature_end: float = option(20.0, positive(), at_most(1e6))
    control_eps: float = option(1e-4, positive(), at_most(1.0))
    seed: int = seed_option()
    lr_schedule: Literal["constant", "cosine"] = "constant"
    threads: int | None = option(1, at_least(1), at_most(1024))
    warmup_epochs: float = option(0.0, at_least(0))
    controller_class: str = option("RNNController", omit_default=True)
    device: Literal["cpu", "cuda", "auto"] = option("cpu", omit_default=True)
    compile: bool | Literal["auto"] = option(False, omit_default=True)
    rollback: float = option(0.0, between(0, 1, hi_open=True), omit_default=True)
    keep_epoch: Literal["last", "best"] = option("last", omit_default=True)
    adam_beta2: float = option(0.999, between(0, 1, hi_open=True), omit_default=True)
    imitation: ImitationOptions = field(default_factory=ImitationOptions, metadata=nested())

    def __post_init__(self) -> None:
        check_fields(self, "train")
        check_device(self.device, "train")
        try:
            controller_class(self.controller_class)
        except ValueError as exc:
            raise FieldError("controller_class", str(exc), "train", colon=True) from None
        if self.warmup_epochs > self.epochs:
            raise FieldError(
                "warmup_epochs",
                f"must be in [0, epochs] (epochs = {self.epochs}), got {self.warmup_epochs!r}",
                "train",
            )


SCORED_INSTANCES = 4096
"""How many training instances (the first) a controller's epoch log scores: scoring all of
them would cost a large share of an epoch, for a monitor."""


MAX_ROLLBACKS = 4
"""How many times one controller training undoes an epoch at most
(``ControllerOptions.rollback``): past it, the learning rate has fallen 16-fold and every
epoch stands."""
