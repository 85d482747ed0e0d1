"""The classifier's training (Algorithm 2) and the per-cluster split of new instances by
its prediction (Algorithm 3).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from stlsynth.environment import Environment
from stlsynth.errors import StlsynthError
from stlsynth.models import DeepSetsClassifier
from stlsynth.options import ClassifierOptions
from stlsynth.seeding import instance_rng
from stlsynth.training.checkpointing import Checkpointing
from stlsynth.training.device import torch_threads
from stlsynth.training.log import EpochLog, TrainLog
from stlsynth.training.loop import BestEpoch, descend, train_epochs

__all__ = [
    "fit_classifier",
    "split_by_cluster",
]


def fit_classifier(
    x0: np.ndarray,
    params: np.ndarray,
    labels: np.ndarray,
    options: ClassifierOptions = ClassifierOptions(),
    *,
    checkpoint: str | Path | None = None,
    config_hash: str = "",
    progress: Callable[[int, int, dict], None] | None = None,
    environment: Environment | None = None,
) -> tuple[DeepSetsClassifier, TrainLog]:
    """Algorithm 2: train the DeepSets classifier on ``(x0, params) -> label``.

    Parameters
    ----------
    x0, params, labels
        (N, n_x), (N, N_rows, width), (N,) with labels in ``0..n_c-1``.
    options
        Hyperparameters; a random ``val_fraction`` of the instances is held out.
    checkpoint
        File to save after every epoch and to resume from.
    config_hash
        Stored in the checkpoint; a checkpoint of another configuration is refused.
    progress
        Called as ``progress(epoch, epochs, info)`` after every epoch.
    environment
        The scenario's environment schema (each object set pooled on its own); by default
        one set of discs, or of vectors, of the parameters' width.

    Returns
    -------
    tuple
        The classifier and its :class:`~stlsynth.training.TrainLog` (held-out accuracy per epoch).
    """
    labels = np.asarray(labels, dtype=np.int64)
    order, n_val = _held_out(labels, options)
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    saving = Checkpointing(checkpoint, config_hash, {}, progress, ("val_acc", "val_accuracy"))
    with torch_threads(options.threads):
        torch.manual_seed(options.seed)
        model = _classifier(X0, P, labels, options, environment)
        data = (X0, P, torch.as_tensor(labels), order[n_val:], order[:n_val])
        model.fit_normalization(X0[data[3]], P[data[3]])
        opt = torch.optim.Adam(model.parameters(), lr=options.lr)
        best = BestEpoch(options.keep_epoch == "best", saving, "val_accuracy")

        def run(epoch: int, log: tuple[EpochLog, ...]) -> EpochLog:
            entry = _classifier_epoch(model, opt, data, options, epoch)
            best.offer(model, entry, log)
            return entry

        return model, best.finish(model, opt, train_epochs(model, opt, options.epochs, run, saving))


def _classifier(
    X0: torch.Tensor,
    P: torch.Tensor,
    labels: np.ndarray,
    options: ClassifierOptions,
    environment: Environment | None,
) -> DeepSetsClassifier:
    """A fresh classifier for instances ``X0``, ``P`` and ``labels``, as ``options`` set."""
    described = environment.describe() if environment is not None else None
    sizes = (X0.shape[1], int(labels.max()) + 1, P.shape[2])
    hidden = (options.hidden_a, options.hidden_b)
    return DeepSetsClassifier(*sizes, *hidden, environment=described, pooling=options.pooling)


def _held_out(labels: np.ndarray, options: ClassifierOptions) -> tuple[np.ndarray, int]:
    """A random order of the instances and how many of its first are held out."""
    n = len(labels)
    if n < 2 or labels.min() < 0:
        raise StlsynthError(f"need at least 2 labelled instances with labels >= 0, got {n}")
    n_val = round(options.val_fraction * n)
    if n_val >= n:
        raise StlsynthError(
            f"no instance is left to train on: val_fraction {options.val_fraction} holds out "
            f"{n_val} of the {n} labelled instances"
        )
    return np.random.default_rng(options.seed).permutation(n), n_val


def _accuracy(model: DeepSetsClassifier, data: tuple, idx: np.ndarray) -> float:
    """The fraction of the instances ``idx`` of ``data`` classified right (NaN if none)."""
    if not len(idx):
        return float("nan")
    X0, P, Y = data[:3]
    with torch.no_grad():
        return (model.predict(X0[idx], P[idx]) == Y[idx]).float().mean().item()


def _classifier_epoch(
    model: DeepSetsClassifier,
    opt: torch.optim.Optimizer,
    data: tuple,
    options: ClassifierOptions,
    epoch: int,
) -> EpochLog:
    """One epoch of Algorithm 2 on ``data = (X0, P, Y, train, held_out)``; its log."""
    te = time.perf_counter()
    X0, P, Y, tr, val = data
    perm = instance_rng(options.seed, "classify-epoch", epoch).permutation(tr)
    total = 0.0
    for lo in range(0, len(perm), options.batch_size):
        b = torch.as_tensor(perm[lo : lo + options.batch_size], device=X0.device)
        loss = torch.nn.functional.cross_entropy(model(X0[b], P[b]), Y[b])
        descend(model, opt, loss, epoch)
        total += loss.item() * len(b)
    return EpochLog(
        epoch + 1,
        total / len(tr),
        train_accuracy=_accuracy(model, data, tr),
        val_accuracy=_accuracy(model, data, val),
        wall_time=time.perf_counter() - te,
    )


def split_by_cluster(
    classifier: DeepSetsClassifier, x0: np.ndarray, params: np.ndarray
) -> list[np.ndarray]:
    """Algorithm 3: the indices of the instances the classifier sends to each cluster."""
    with torch.no_grad():
        pred = classifier.predict(
            torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(params, dtype=torch.float32)
        ).numpy()
    return [np.nonzero(pred == c)[0] for c in range(classifier.n_classes)]
