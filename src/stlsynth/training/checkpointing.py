"""Where a training saves itself, and the files beside a controller's checkpoint.

Checkpoints are safetensors files whose JSON header holds the architecture, the epoch, the
training log so far and a hash of the configuration; the optimiser's state is stored as
tensors beside the weights, so a training killed midway resumes from its last finished
epoch and ends with the same weights as an uninterrupted one. :class:`Checkpointing` is
shared by the training modules; the public API is :func:`best_epoch_path` and
:func:`demonstrations_path`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from stlsynth.checkpoints import save_module
from stlsynth.training.log import EpochLog

__all__ = [
    "best_epoch_path",
    "demonstrations_path",
]


@dataclass(frozen=True)
class Checkpointing:
    """Where a training saves every epoch (``checkpoint``, with ``config_hash`` and ``meta``
    in the file's metadata), and what ``progress`` is shown: ``{shown[0]: entry.<shown[1]>}``
    of each epoch's log entry."""

    checkpoint: str | Path | None
    config_hash: str
    meta: dict
    progress: Callable[[int, int, dict], None] | None
    shown: tuple[str, str]

    @property
    def path(self) -> Path | None:
        """The checkpoint file, if any."""
        return Path(self.checkpoint) if self.checkpoint else None

    def save(
        self, model: torch.nn.Module, opt: torch.optim.Optimizer, log: list[EpochLog], **extra: Any
    ) -> None:
        """Write the checkpoint after the epochs of ``log`` (``extra`` added to its metadata)."""
        meta = {"epoch": len(log), "config_hash": self.config_hash, **self.meta, **extra}
        save_module(self.path, model, {**meta, "log": [asdict(e) for e in log]}, opt)


def best_epoch_path(checkpoint: str | Path) -> Path:
    """The file beside a controller's ``checkpoint`` that holds its best epoch's weights
    while a training with ``keep_epoch = "best"`` runs (deleted when it ends)."""
    return Path(f"{checkpoint}.best")


def demonstrations_path(checkpoint: str | Path) -> Path:
    """The file beside a controller's ``checkpoint`` that keeps the demonstrations its
    DAgger rounds gathered, so that a resumed training imitates the same ones."""
    return Path(f"{checkpoint}.demos.npz")
