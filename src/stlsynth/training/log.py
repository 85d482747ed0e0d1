"""A training's log (:class:`EpochLog`, :class:`TrainLog`) and its limits; the options
themselves are :class:`~stlsynth.options.ClassifierOptions` and
:class:`~stlsynth.options.ControllerOptions`, below the layers that use them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

__all__ = [
    "MAX_ROLLBACKS",
    "SCORED_INSTANCES",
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


SCORED_INSTANCES = 4096
"""How many training instances (the first) a controller's epoch log scores: scoring all of
them would cost a large share of an epoch, for a monitor."""


MAX_ROLLBACKS = 4
"""How many times one controller training undoes an epoch at most
(``ControllerOptions.rollback``): past it, the learning rate has fallen 16-fold and every
epoch stands."""
