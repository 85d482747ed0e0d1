"""Training: the classifier (Algorithm 2), the per-cluster split (Algorithm 3) and the RNN
controllers by backpropagation through time (Algorithm 4), with resumable checkpoints.

Checkpoints are safetensors files whose JSON header holds the architecture, the epoch, the
training log so far and a hash of the configuration; the optimiser's state is stored as
tensors beside the weights, so a training killed midway resumes from its last finished
epoch and ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from stlsynth.checkpoints import checkpoint_meta, load_module, restore_optimizer, save_module
from stlsynth.data import instance_rng
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import DeepSetsClassifier, RNNController, SinglePolicy, SwitchingPolicy
from stlsynth.models.policy import _rollout_controller
from stlsynth.stl import Exact, Smooth, robustness
from stlsynth.validation import (
    FieldError,
    at_least,
    between,
    check_fields,
    each,
    non_empty,
    option,
    positive,
    seed_option,
)

__all__ = [
    "ClassifierOptions",
    "ControllerOptions",
    "EpochLog",
    "TrainLog",
    "checkpoint_meta",
    "fit_classifier",
    "fit_controller",
    "load_module",
    "load_policy",
    "lr_scale",
    "save_module",
    "split_by_cluster",
]


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (``None``: unchanged), then restore them.

    The per-step tensors of controller training are too small for several threads: on two
    cores, two threads were about 2.3x slower than one.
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
    training instances (after the epoch), or for the classifier the accuracies."""

    epoch: int
    loss: float
    robustness: float = float("nan")
    satisfied: float = float("nan")
    train_accuracy: float = float("nan")
    val_accuracy: float = float("nan")
    wall_time: float = 0.0


@dataclass(frozen=True)
class TrainLog:
    """Every epoch's :class:`EpochLog`, and the total wall time in seconds."""

    epochs: tuple[EpochLog, ...] = ()
    wall_time: float = 0.0

    def to_json_lines(self) -> str:
        """One JSON object per epoch."""
        return "".join(json.dumps(asdict(e)) + "\n" for e in self.epochs)


@dataclass(frozen=True)
class ClassifierOptions:
    """Algorithm 2 (paper Table II): Adam, cross-entropy, a held-out split."""

    lr: float = option(1e-3, positive())
    epochs: int = option(500, at_least(1))
    batch_size: int = option(32, at_least(1))
    val_fraction: float = option(0.2, between(0, 1, hi_open=True))
    hidden_a: tuple[int, ...] = option((128, 128), non_empty(), each(at_least(1)))
    hidden_b: tuple[int, ...] = option((64, 64), each(at_least(1)))
    seed: int = seed_option()
    threads: int | None = option(1, at_least(1))

    def __post_init__(self) -> None:
        check_fields(self, "classify")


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
    """

    lr: float = option(1e-2, positive())
    epochs: int = option(30, at_least(1))
    batch_size: int = option(8, at_least(1))
    hidden: int = option(32, at_least(1))
    cell: Literal["lstm", "gru", "rnn"] = "lstm"
    grad_clip: float = option(1.0, positive())
    temperature_start: float = option(5.0, positive())
    temperature_end: float = option(20.0, positive())
    control_eps: float = option(1e-4, positive())
    seed: int = seed_option()
    lr_schedule: Literal["constant", "cosine"] = "constant"
    threads: int | None = option(1, at_least(1))
    warmup_epochs: float = option(0.0, at_least(0))

    def __post_init__(self) -> None:
        check_fields(self, "train")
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


def fit_classifier(
    x0: np.ndarray,
    params: np.ndarray,
    labels: np.ndarray,
    options: ClassifierOptions = ClassifierOptions(),
    **kwargs: Any,
) -> tuple[DeepSetsClassifier, TrainLog]:
    """Algorithm 2: train the DeepSets classifier on ``(x0, params) -> label``.

    Parameters
    ----------
    x0, params, labels
        (N, n_x), (N, N_obs, 3), (N,) with labels in ``0..n_c-1``.
    options
        Hyperparameters; a random ``val_fraction`` of the instances is held out.
    checkpoint
        File to save after every epoch and to resume from.
    config_hash
        Stored in the checkpoint; a checkpoint of another configuration is refused.
    progress
        Called as ``progress(epoch, epochs, info)`` after every epoch.

    Returns
    -------
    tuple
        The classifier and its :class:`TrainLog` (held-out accuracy per epoch).
    """
    with torch_threads(options.threads):
        return _fit_classifier(x0, params, labels, options, **kwargs)


def _fit_classifier(
    x0: np.ndarray,
    params: np.ndarray,
    labels: np.ndarray,
    options: ClassifierOptions,
    *,
    checkpoint: str | Path | None = None,
    config_hash: str = "",
    progress: Callable[[int, int, dict], None] | None = None,
) -> tuple[DeepSetsClassifier, TrainLog]:
    """:func:`fit_classifier` without the thread setting."""
    labels = np.asarray(labels, dtype=np.int64)
    n = len(labels)
    if n < 2 or labels.min() < 0:
        raise StlsynthError(f"need at least 2 labelled instances with labels >= 0, got {n}")
    n_classes = int(labels.max()) + 1
    rng = np.random.default_rng(options.seed)
    order = rng.permutation(n)
    n_val = round(options.val_fraction * n)
    val, tr = order[:n_val], order[n_val:]
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    Y = torch.as_tensor(labels)
    torch.manual_seed(options.seed)
    model = DeepSetsClassifier(
        X0.shape[1], n_classes, P.shape[2], options.hidden_a, options.hidden_b
    )
    model.fit_normalization(X0[tr], P[tr])
    opt = torch.optim.Adam(model.parameters(), lr=options.lr)
    path = Path(checkpoint) if checkpoint else None
    start, log = _resume(path, model, opt, config_hash)
    t0 = time.perf_counter()
    for epoch in range(start, options.epochs):
        te = time.perf_counter()
        perm = instance_rng(options.seed, "classify-epoch", epoch).permutation(tr)
        total = 0.0
        for lo in range(0, len(perm), options.batch_size):
            b = torch.as_tensor(perm[lo : lo + options.batch_size])
            loss = torch.nn.functional.cross_entropy(model(X0[b], P[b]), Y[b])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        with torch.no_grad():
            acc_tr = (model.predict(X0[tr], P[tr]) == Y[tr]).float().mean().item()
            acc_val = (
                (model.predict(X0[val], P[val]) == Y[val]).float().mean().item()
                if n_val
                else float("nan")
            )
        log.append(
            EpochLog(
                epoch + 1,
                total / len(tr),
                train_accuracy=acc_tr,
                val_accuracy=acc_val,
                wall_time=time.perf_counter() - te,
            )
        )
        if path is not None:
            save_module(
                path,
                model,
                {"epoch": epoch + 1, "config_hash": config_hash, "log": [asdict(e) for e in log]},
                opt,
            )
        if progress is not None:
            progress(epoch + 1, options.epochs, {"val_acc": acc_val})
    return model, TrainLog(tuple(log), time.perf_counter() - t0)


def split_by_cluster(
    classifier: DeepSetsClassifier, x0: np.ndarray, params: np.ndarray
) -> list[np.ndarray]:
    """Algorithm 3: the indices of the instances the classifier sends to each cluster."""
    with torch.no_grad():
        pred = classifier.predict(
            torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(params, dtype=torch.float32)
        ).numpy()
    return [np.nonzero(pred == c)[0] for c in range(classifier.n_classes)]


def fit_controller(
    scenario: Any,
    x0: np.ndarray,
    params: np.ndarray,
    options: ControllerOptions = ControllerOptions(),
    **kwargs: Any,
) -> tuple[RNNController, TrainLog]:
    """Algorithm 4: train an RNN controller on instances by BPTT through the dynamics.

    Loss per batch: ``-mean smooth robustness + gamma * mean control cost`` (paper eq.
    (16)), the smooth temperature following the schedule; Adam with gradient clipping.

    Parameters
    ----------
    scenario
        Provides ``system``, ``horizon``, ``gamma``, ``spec(params)`` and ``control_cost``.
    x0, params
        Training instances (N, n_x), (N, N_obs, 3).
    options
        Hyperparameters.
    checkpoint
        File saved after every epoch and resumed from.
    config_hash
        Stored in the checkpoint; a checkpoint of another configuration is refused.
    name
        Seeds the epoch shuffles, so different controllers see different orders.
    progress
        Called as ``progress(epoch, epochs, info)`` after every epoch.
    init
        A trained controller of the same architecture to start from (fine-tuning) instead
        of a random initialisation.

    Returns
    -------
    tuple
        The controller and its :class:`TrainLog` (exact robustness and fraction satisfied on
        the training instances after every epoch).
    """
    with torch_threads(options.threads):
        return _fit_controller(scenario, x0, params, options, **kwargs)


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


def _fit_controller(
    scenario: Any,
    x0: np.ndarray,
    params: np.ndarray,
    options: ControllerOptions = ControllerOptions(),
    *,
    checkpoint: str | Path | None = None,
    config_hash: str = "",
    name: str = "controller",
    progress: Callable[[int, int, dict], None] | None = None,
    init: RNNController | None = None,
) -> tuple[RNNController, TrainLog]:
    """:func:`fit_controller` without the thread setting."""
    n = len(x0)
    if n < 1:
        raise StlsynthError(f"{name}: no training instances")
    system = scenario.system
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    P = torch.as_tensor(params, dtype=torch.float32)
    torch.manual_seed(options.seed)
    model = RNNController(
        system.n_x,
        system.n_u,
        system.u_min,
        system.u_max,
        options.hidden,
        options.cell,
        P.shape[2],
        system.position_dims,
        angle_dims=getattr(system, "angle_dims", ()),
        heading_dim=getattr(system, "heading_dim", None),
    )
    if init is not None:
        # Fine-tune a copy of a trained controller (its normalisation included).
        model.load_state_dict(init.state_dict())
    else:
        model.fit_normalization(X0, P)
    opt = torch.optim.Adam(model.parameters(), lr=options.lr)
    path = Path(checkpoint) if checkpoint else None
    start, log = _resume(path, model, opt, config_hash)
    ratio = options.temperature_end / options.temperature_start
    t0 = time.perf_counter()
    for epoch in range(start, options.epochs):
        te = time.perf_counter()
        frac = epoch / max(options.epochs - 1, 1)
        sem = Smooth(options.temperature_start * ratio**frac)
        perm = instance_rng(options.seed, f"train-{name}", epoch).permutation(n)
        total = 0.0
        for lo in range(0, n, options.batch_size):
            if options.lr_schedule == "cosine" or options.warmup_epochs:
                for group in opt.param_groups:
                    group["lr"] = options.lr * lr_scale(options, epoch + lo / n, n)
            b = torch.as_tensor(perm[lo : lo + options.batch_size])
            X, U = _rollout_controller(model, system, X0[b], P[b], scenario.horizon)
            rho = robustness(scenario.spec(P[b]), X, sem)
            cost = scenario.control_cost(U, options.control_eps)
            loss = -rho.mean() + scenario.gamma * cost.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
            opt.step()
            total += loss.item() * len(b)
        with torch.no_grad():
            X, _ = _rollout_controller(model, system, X0, P, scenario.horizon)
            exact = robustness(scenario.spec(P), X, Exact())
        entry = EpochLog(
            epoch + 1,
            total / n,
            robustness=exact.mean().item(),
            satisfied=(exact > 0).float().mean().item(),
            wall_time=time.perf_counter() - te,
        )
        log.append(entry)
        if path is not None:
            save_module(
                path,
                model,
                {
                    "epoch": epoch + 1,
                    "config_hash": config_hash,
                    "name": name,
                    "log": [asdict(e) for e in log],
                },
                opt,
            )
        if progress is not None:
            progress(epoch + 1, options.epochs, {"satisfied": entry.satisfied})
    return model, TrainLog(tuple(log), time.perf_counter() - t0)


def load_policy(
    run_dir: str | Path,
    name: str,
    select: str = "classifier",
    rounds: int | None = None,
    **switching: Any,
) -> SinglePolicy | SwitchingPolicy:
    """Rebuild a trained policy from a run folder, without pickle.

    ``name="single"`` loads ``models/single.safetensors``; ``name="switching"`` loads
    ``models/classifier.safetensors`` and ``models/cluster-<c>.safetensors`` for every
    cluster; ``name="refined"`` the same files under ``models/refined/`` (the refine stage);
    ``name="refined_rounds"`` (``select="simulate"`` only) every controller the refine stage
    went through, a library without a classifier: the train stage's cluster controllers and
    ``models/refined/round<r>-cluster-<c>.safetensors`` for ``r = 1..rounds`` (those a
    round did not retrain are absent and skipped). ``select`` and ``switching`` (``rule``,
    ``control_cost``, ``gamma``) are passed to :class:`~stlsynth.models.SwitchingPolicy`.
    """
    models = Path(run_dir) / "models"
    if name == "refined_rounds":
        if select != "simulate":
            raise ConfigError("policy 'refined_rounds' has no classifier: use select='simulate'")
        if rounds is None or rounds < 0:
            raise ConfigError(f"policy 'refined_rounds' needs rounds >= 0, got {rounds!r}")
        n_c = load_module(models / "classifier.safetensors", kind=DeepSetsClassifier)[0].n_classes
        paths = [models / f"cluster-{c + 1}.safetensors" for c in range(n_c)]
        paths += [
            p
            for r in range(1, rounds + 1)
            for c in range(n_c)
            if (p := models / "refined" / f"round{r}-cluster-{c + 1}.safetensors").is_file()
        ]
        controllers = [load_module(p, kind=RNNController)[0] for p in paths]
        return SwitchingPolicy(None, controllers, select=select, **switching)
    if name == "refined":
        models, name = models / "refined", "switching"
    if name == "single":
        controller, _, _ = load_module(models / "single.safetensors", kind=RNNController)
        return SinglePolicy(controller)
    if name == "switching":
        classifier, _, _ = load_module(models / "classifier.safetensors", kind=DeepSetsClassifier)
        controllers = [
            load_module(models / f"cluster-{c + 1}.safetensors", kind=RNNController)[0]
            for c in range(classifier.n_classes)
        ]
        return SwitchingPolicy(classifier, controllers, select=select, **switching)
    raise ConfigError(
        f"unknown policy {name!r} (known: single, switching, refined, refined_rounds)"
    )
