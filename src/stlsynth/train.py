"""Training: the classifier (Algorithm 2), the per-cluster split (Algorithm 3) and the RNN
controllers by backpropagation through time (Algorithm 4), with resumable checkpoints.

Checkpoints are safetensors files whose JSON header holds the architecture, the epoch, the
training log so far and a hash of the configuration; the optimiser's state is stored as
tensors beside the weights, so a training killed midway resumes from its last finished
epoch and ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from stlsynth.checkpoints import checkpoint_meta, load_module, restore_optimizer, save_module
from stlsynth.data import instance_rng, load_npz, save_npz
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.imitation import (
    Demonstrations,
    ImitationOptions,
    imitation_loss,
    imitation_weight,
    relabel,
    require_demonstrations,
)
from stlsynth.models import (
    Controller,
    DeepSetsClassifier,
    controller_class,
    rollout,
)
from stlsynth.scenarios.environment import Environment
from stlsynth.stl import Exact, Smooth, robustness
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
    "best_epoch_path",
    "check_compiler",
    "check_device",
    "compiles_rollout",
    "cpp_compiler",
    "demonstrations_path",
    "fit_classifier",
    "fit_controller",
    "lr_scale",
    "rollout_kernel",
    "split_by_cluster",
    "training_device",
]


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (``None``: unchanged), then restore them.

    The per-step tensors of controller training are small, so more threads than one
    seldom pay for their synchronisation.
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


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

    ``temperature_start`` -> ``temperature_end``: geometric schedule of the smooth
    robustness over the epochs. ``grad_clip``: maximum gradient norm. ``control_eps``: the
    epsilon under the control cost's square root. ``lr_schedule``: ``"constant"`` (the
    paper) or ``"cosine"`` (decayed per batch to 5% of ``lr`` at the last epoch).
    ``warmup_epochs``: the schedule's rate is multiplied by a ramp rising linearly (per
    batch) from 0 to 1 over this many epochs (0: no warm-up; see :func:`lr_scale`).
    ``threads``: torch threads while training (default 1, see :func:`torch_threads`).
    ``controller_class``: the :class:`~stlsynth.models.Controller` a new controller is built
    as (:meth:`~stlsynth.models.Controller.for_system`), by registered kind or
    ``"package.module:Class"`` (see :func:`~stlsynth.models.controller_class`).
    ``device``: where the controller trains, ``"cpu"``, ``"cuda"`` (refused where torch sees
    no CUDA device) or ``"auto"`` (CUDA where there is one); see :func:`training_device`.
    ``compile``: the training rollouts (controller and system over the horizon, forward
    and backward) run as one ``torch.compile`` kernel, compiled for batches of
    ``batch_size`` (a smaller last batch runs eagerly; :func:`rollout_kernel`); the same
    values within float32 rounding. On the CPU it needs a C++ compiler, and training
    is refused where none is installed (:func:`check_compiler`); ``"auto"`` compiles where
    it can and trains eagerly elsewhere (:func:`compiles_rollout`). ``rollback``: an epoch
    after which the scored satisfaction rate (:data:`SCORED_INSTANCES`) lies more than this
    below the best epoch's so far is undone, weights and optimiser state, and run again at
    half the learning rate, which stays halved (at most :data:`MAX_ROLLBACKS` times in a
    training; 0: never). ``adam_beta2``: the decay of Adam's second-moment estimate (its
    first, ``beta1``, is 0.9): 0.99 remembers about 100 steps, the default 0.999 about
    1 000. ``keep_epoch``: the weights the
    training returns and its checkpoint ends with, the last epoch's or ``"best"``: those of
    the epoch with the highest scored satisfaction (the first of equals; kept beside the
    checkpoint while it trains, :func:`best_epoch_path`; see :attr:`TrainLog.kept`).
    ``imitation``: beyond the paper, the optimal controls imitated first and beside the
    STL loss (:class:`~stlsynth.imitation.ImitationOptions`; off by default).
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


def _resume(
    path: Path | None, module: torch.nn.Module, optimizer: torch.optim.Optimizer, key: str
) -> tuple[int, list[EpochLog]]:
    """Load a matching checkpoint into ``module`` and ``optimizer``: (next epoch, log).

    The checkpoint is verified (:func:`load_module`) and must hold the same kind and
    architecture as ``module`` and the configuration hash ``key``.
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


@dataclass(frozen=True)
class _Checkpointing:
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


def _train_epochs(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    epochs: int,
    run_epoch: Callable[[int, tuple[EpochLog, ...]], EpochLog],
    saving: _Checkpointing,
) -> TrainLog:
    """Run ``run_epoch(epoch, log so far)`` for the epochs a matching checkpoint has not
    done, saving after each.

    A checkpoint at ``saving.path`` is resumed from (see :func:`_resume`); after every epoch
    the model, the optimiser and the log so far are saved there and ``saving.progress`` is
    called.
    """
    start, log = _resume(saving.path, model, opt, saving.config_hash)
    t0 = time.perf_counter()
    for epoch in range(start, epochs):
        entry = run_epoch(epoch, tuple(log))
        _check_finite(model, entry, epoch)
        log.append(entry)
        if saving.path is not None:
            saving.save(model, opt, log)
        if saving.progress is not None:
            key, attribute = saving.shown
            saving.progress(epoch + 1, epochs, {key: getattr(entry, attribute)})
    return TrainLog(tuple(log), time.perf_counter() - t0)


SCORED_INSTANCES = 4096
"""How many training instances (the first) a controller's epoch log scores: scoring all of
them would cost a large share of an epoch, for a monitor."""

_DIVERGED_HINT = "a smaller learning rate may help"


def _check_loss(loss: torch.Tensor | float, epoch: int) -> None:
    """Refuse a batch or epoch loss that is not finite, before the step or save it would feed."""
    if not math.isfinite(float(loss)):
        raise StlsynthError(
            f"training diverged: the loss is not finite at epoch {epoch + 1}; {_DIVERGED_HINT}"
        )


def _check_finite(model: torch.nn.Module, entry: EpochLog, epoch: int) -> None:
    """Refuse an epoch whose loss or resulting weights are not finite (before it is saved)."""
    hint = _DIVERGED_HINT
    _check_loss(entry.loss, epoch)
    with torch.no_grad():
        if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
            raise StlsynthError(
                f"training diverged: the weights are not finite after epoch {epoch + 1}; {hint}"
            )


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
        The classifier and its :class:`TrainLog` (held-out accuracy per epoch).
    """
    labels = np.asarray(labels, dtype=np.int64)
    order, n_val = _held_out(labels, options)
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    saving = _Checkpointing(checkpoint, config_hash, {}, progress, ("val_acc", "val_accuracy"))
    with torch_threads(options.threads):
        torch.manual_seed(options.seed)
        described = environment.describe() if environment is not None else None
        sizes = (X0.shape[1], int(labels.max()) + 1, P.shape[2])
        model = DeepSetsClassifier(
            *sizes, options.hidden_a, options.hidden_b, environment=described
        )
        data = (X0, P, torch.as_tensor(labels), order[n_val:], order[:n_val])
        model.fit_normalization(X0[data[3]], P[data[3]])
        opt = torch.optim.Adam(model.parameters(), lr=options.lr)
        best = _BestEpoch(options.keep_epoch == "best", saving, "val_accuracy")

        def run(epoch: int, log: tuple[EpochLog, ...]) -> EpochLog:
            entry = _classifier_epoch(model, opt, data, options, epoch)
            best.offer(model, entry, log)
            return entry

        return model, best.finish(
            model, opt, _train_epochs(model, opt, options.epochs, run, saving)
        )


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
        _check_loss(loss.detach(), epoch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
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


def check_device(device: str, section: str) -> None:
    """Refuse ``device = "cuda"`` where torch sees no CUDA device.

    Raises
    ------
    FieldError
        Naming ``section.device``.
    """
    if device == "cuda" and not torch.cuda.is_available():
        problem = "is 'cuda' but torch sees no CUDA device here ('cpu', or 'auto': CUDA if any)"
        raise FieldError("device", problem, section, colon=True)


def _cpp_compiler_name() -> str:
    """The name :func:`cpp_compiler` looks for."""
    default = {"darwin": "clang++", "win32": "cl"}.get(sys.platform, "g++")
    return os.environ.get("CXX") or default


def cpp_compiler() -> str | None:
    """The path of the C++ compiler that ``torch.compile`` builds its CPU kernels with, as
    torch's inductor names it (the ``CXX`` environment variable, else ``g++``; ``clang++``
    on macOS, ``cl`` on Windows), or ``None`` where it is not installed."""
    return shutil.which(_cpp_compiler_name())


def check_compiler(options: ControllerOptions) -> None:
    """Refuse ``compile = true`` for training on the CPU where no C++ compiler is installed
    (:func:`cpp_compiler`), before any work: otherwise the first batch fails deep inside
    the compiler. ``device = "auto"`` is resolved on this machine; on CUDA, and with
    ``compile = "auto"`` (:func:`compiles_rollout`), nothing is checked.

    Raises
    ------
    FieldError
        Naming ``train.compile``.
    """
    on_cpu = training_device(options.device).type == "cpu"
    if options.compile is True and on_cpu and not cpp_compiler():
        problem = (
            f"is true, but compiling the rollout for the CPU needs a C++ compiler and "
            f"{_cpp_compiler_name()!r} (the CXX environment variable, or the default) is not "
            f"installed here; false trains the same values eagerly"
        )
        raise FieldError("compile", problem, "train", colon=True)


def compiles_rollout(options: ControllerOptions) -> bool:
    """Whether training with ``options`` on this machine compiles its rollout: with
    ``compile = true``, and with ``"auto"`` on CUDA or where a C++ compiler is installed
    (:func:`cpp_compiler`; a compiler that then fails to build the kernel leaves the
    training eager, see :func:`rollout_kernel`)."""
    if options.compile == "auto":
        return training_device(options.device).type == "cuda" or cpp_compiler() is not None
    return bool(options.compile)


def training_device(device: str) -> torch.device:
    """The torch device that a ``device`` option names: ``"auto"`` is CUDA where torch sees
    a CUDA device and the CPU elsewhere."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device)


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
    imitation term at its annealed weight (:mod:`stlsynth.imitation`).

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
        ``model`` (on the CPU) and its :class:`TrainLog` (the first epoch's time includes
        the cloning before it).
    """
    require_demonstrations(options.imitation, demonstrations, name)
    data = _training_data(model, x0, params, options, name)
    saving = _Checkpointing(checkpoint, config_hash, {"name": name}, progress, ("satisfied",) * 2)
    with torch_threads(options.threads):
        torch.manual_seed(options.seed)
        if normalize:
            model.fit_normalization(*data)
        demos = _imitate_first(model, scenario, demonstrations, options, name, saving)
        opt = torch.optim.Adam(model.parameters(), lr=options.lr, betas=(0.9, options.adam_beta2))
        run, best = _epoch_runner(model, opt, scenario, data, options, name, saving, demos)
        log = best.finish(model, opt, _train_epochs(model, opt, options.epochs, run, saving))
        return model.to("cpu"), log


@dataclass(frozen=True)
class _Imitated:
    """The demonstrations a training imitates, as tensors ``(params, X, U, labelled)`` on
    the model's device, and the seconds its cloning took (added to the first epoch's)."""

    tensors: tuple[torch.Tensor, ...]
    seconds: float


def demonstrations_path(checkpoint: str | Path) -> Path:
    """The file beside a controller's ``checkpoint`` that keeps the demonstrations its
    DAgger rounds gathered, so that a resumed training imitates the same ones."""
    return Path(f"{checkpoint}.demos.npz")


def _imitate_first(
    model: Controller,
    scenario: Any,
    demonstrations: Demonstrations | None,
    options: ControllerOptions,
    name: str,
    saving: _Checkpointing,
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
        arrays = dict(zip(("params", "X", "U", "labelled"), demos.arrays(), strict=True))
        save_npz(side, {**arrays, "config_hash": np.array(saving.config_hash)})
    return _Imitated(_as_tensors(model, demos), time.perf_counter() - t0)


def _gathered(path: Path | None, key: str) -> Demonstrations:
    """The demonstrations a training's DAgger rounds gathered, from ``path``."""
    arrays = load_npz(path) if path is not None and path.is_file() else {}
    if str(arrays.get("config_hash", "")) != key:
        raise StlsynthError(
            f"{path}: the demonstrations of the checkpoint beside it are missing or of another "
            f"configuration; delete the checkpoint to train afresh"
        )
    return Demonstrations(arrays["params"], arrays["X"], arrays["U"], arrays["labelled"])


def _as_tensors(model: Controller, demos: Demonstrations) -> tuple[torch.Tensor, ...]:
    """``demos`` as tensors of the model's dtype and device (``labelled`` bool)."""
    like = next(model.parameters())
    out = [torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in demos.arrays()[:3]]
    return (*out, torch.as_tensor(demos.labelled, dtype=torch.bool, device=like.device))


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
            _check_loss(loss.detach(), 0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
            opt.step()


def _epoch_runner(
    model: Controller,
    opt: torch.optim.Optimizer,
    scenario: Any,
    data: tuple[torch.Tensor, torch.Tensor],
    options: ControllerOptions,
    name: str,
    saving: _Checkpointing,
    demos: _Imitated | None = None,
) -> tuple[Callable[[int, tuple[EpochLog, ...]], EpochLog], _BestEpoch]:
    """``(epoch, log so far) -> entry``: one epoch of ``model``'s training, with the rollout
    kernel ``options`` ask for and their rollbacks (:func:`_epoch_with_rollback`); and the
    keeper of its best epoch, which sees every entry. The first epoch's wall time includes
    the cloning of ``demos``."""
    roll = _training_kernel(model, scenario, options)
    imitated = None if demos is None else demos.tensors
    one = functools.partial(
        _controller_epoch, model, opt, scenario, data, options, name, roll, imitated
    )
    best = _BestEpoch(options.keep_epoch == "best", saving)

    def run(epoch: int, log: tuple[EpochLog, ...]) -> EpochLog:
        entry = _epoch_with_rollback(model, opt, options, one, epoch, log)
        if demos is not None and not log:
            entry = replace(entry, wall_time=entry.wall_time + demos.seconds)
        best.offer(model, entry, log)
        return entry

    return run, best


@dataclass
class _BestEpoch:
    """The weights of the best-scoring epoch so far (by its log entry's ``score``: the
    controllers' ``satisfied``, the classifier's ``val_accuracy``), where ``enabled``: in
    memory, and in a file beside the checkpoint (its name and ``.best``) until the training
    has finished."""

    enabled: bool
    saving: _Checkpointing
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


def best_epoch_path(checkpoint: str | Path) -> Path:
    """The file beside a controller's ``checkpoint`` that holds its best epoch's weights
    while a training with ``keep_epoch = "best"`` runs (deleted when it ends)."""
    return Path(f"{checkpoint}.best")


def _training_data(
    model: Controller, x0: np.ndarray, params: np.ndarray, options: ControllerOptions, name: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """``x0`` and ``params`` as tensors of the model's dtype and device, the model moved to
    the training device first; both checked, and the compiler too (:func:`check_compiler`)."""
    check_compiler(options)
    like = next(model.to(training_device(options.device)).parameters(), None)
    if like is None:
        raise ValueError(f"{name}: the {type(model).__name__} has no parameters to train")
    if len(x0) < 1:
        raise StlsynthError(f"{name}: no training instances")
    X0 = torch.as_tensor(x0, dtype=like.dtype, device=like.device)
    return X0, torch.as_tensor(params, dtype=like.dtype, device=like.device)


def _training_kernel(model: Controller, scenario: Any, options: ControllerOptions) -> Callable:
    """:func:`rollout_kernel` as ``options`` ask for it on this machine."""
    compiled, auto = compiles_rollout(options), options.compile == "auto"
    return rollout_kernel(model, scenario, compiled, batch_size=options.batch_size, fallback=auto)


def rollout_kernel(
    model: Controller,
    scenario: Any,
    compiled: bool,
    *,
    batch_size: int | None = None,
    fallback: bool = False,
) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``(x0, params) -> (X, U)``: ``model``'s closed-loop rollout over the scenario's
    horizon (:func:`~stlsynth.models.rollout`), as a ``torch.compile`` kernel if
    ``compiled``: compiled for batches of ``batch_size`` instances (None: the first batch's
    size), while batches of another size (an epoch's last, smaller one) run eagerly rather
    than compile a kernel each. With ``fallback``, a kernel that fails (a compiler that
    cannot build it) leaves this and every later batch to run eagerly instead of raising."""

    def closed_loop(x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return rollout(model, scenario.system, x0, params, scenario.horizon)

    if not compiled:
        return closed_loop
    kernel = torch.compile(closed_loop, dynamic=False)
    state: dict[str, Any] = {"size": batch_size, "kernel": kernel}

    def dispatch(x0: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        state["size"] = state["size"] or len(x0)
        if state["kernel"] is None or len(x0) != state["size"]:
            return closed_loop(x0, params)
        try:
            return state["kernel"](x0, params)
        except Exception:
            if not fallback:
                raise
            state["kernel"] = None  # eager from here on: a real error raises there too
            return closed_loop(x0, params)

    return dispatch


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
    its weight (:func:`~stlsynth.imitation.imitation_weight`) times the imitation loss of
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


MAX_ROLLBACKS = 4
"""How many times one controller training undoes an epoch at most
(``ControllerOptions.rollback``): past it, the learning rate has fallen 16-fold and every
epoch stands."""


def _epoch_with_rollback(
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


def _controller_epoch(
    model: Controller,
    opt: torch.optim.Optimizer,
    scenario: Any,
    data: tuple[torch.Tensor, torch.Tensor],
    options: ControllerOptions,
    name: str,
    roll: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    demos: tuple[torch.Tensor, ...] | None,
    epoch: int,
    lr_factor: float = 1.0,
) -> EpochLog:
    """One epoch of Algorithm 4 on ``data = (X0, P)``, the learning rate scaled by
    ``lr_factor`` besides its schedule, each batch's loss with the imitation term of
    ``demos`` at its weight (:func:`_imitation_term`); its log (exact scores after it)."""
    te = time.perf_counter()
    X0, P = data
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
        _check_loss(loss.detach(), epoch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
        opt.step()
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
