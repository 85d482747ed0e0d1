"""The option types of the solvers and of the training: configuration schemas, without torch.

Each is a frozen dataclass whose fields declare their ranges (see :mod:`stlsynth.validation`),
read from a table of the configuration (:mod:`stlsynth.config`) or built in Python:
:class:`StartOptions`, :class:`IpoptOptions` and :class:`BatchedOptions` of the solvers
(:mod:`stlsynth.trajopt`), :class:`ClassifierOptions` (Algorithm 2),
:class:`ControllerOptions` (Algorithm 4) and :class:`ImitationOptions` of the training
(:mod:`stlsynth.training`). They live below the layers that use them, so that reading a
configuration imports neither torch nor CasADi. What only the machine or the plugins can
tell (a CUDA device, an importable ``controller_class``) is checked where the experiment is
loaded, by :func:`stlsynth.experiment.check_config`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from stlsynth.validation import (
    MAX_C_INT,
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
    "BatchedOptions",
    "ClassifierOptions",
    "ControllerOptions",
    "ImitationOptions",
    "IpoptOptions",
    "StartOptions",
]


@dataclass(frozen=True)
class StartOptions:
    """The initial guesses each instance is solved from; the base of the solvers' options.

    Parameters
    ----------
    zero_start
        Start from zero control.
    heuristic_starts
        Start from the scenario's homotopy-aware guesses (one per transit region and
        obstacle side).
    random_starts
        Start from this many random controls.
    random_scale
        Random starts draw each control uniformly in ``random_scale`` times its range.

    Attributes
    ----------
    section
        Where the options belong, named in errors (``"ipopt"``).

    Raises
    ------
    FieldError
        For a field of the wrong type or out of range, or when no start is enabled.
    """

    section: ClassVar[str] = "starts"

    zero_start: bool = True
    heuristic_starts: bool = True
    random_starts: int = option(1, at_least(0))
    random_scale: float = option(0.3, between(0, 1, lo_open=True))

    def __post_init__(self) -> None:
        check_fields(self, self.section)
        if not (self.zero_start or self.heuristic_starts or self.random_starts):
            raise FieldError(
                "",
                "no starts enabled (zero, heuristic and random are all off)",
                self.section,
                colon=True,
            )


@dataclass(frozen=True)
class IpoptOptions(StartOptions):
    """Options of :class:`~stlsynth.trajopt.IpoptSolver`.

    The starts are those of :class:`StartOptions`, at most
    ``max_starts`` of them.

    Parameters
    ----------
    formulation
        ``"smooth"`` (log-sum-exp robustness in the objective) or ``"epigraph"`` (maximise a
        variable ``r`` under an exact, smooth encoding of ``r <= rho``; see
        :mod:`stlsynth.trajopt.epigraph`).
    temperature
        Log-sum-exp temperature of the smooth robustness in the objective.
    control_eps
        ``eps`` under the square root of the control cost (its gradient at ``u = 0``).
    max_iter, tol, acceptable_tol
        IPOPT's iteration limit and tolerances.
    max_starts
        At most this many starts per instance (heuristic ones first, then zero, then random).
    """

    formulation: Literal["smooth", "epigraph"] = "smooth"
    temperature: float = option(10.0, positive(), at_most(1e6))
    control_eps: float = option(1e-4, positive(), at_most(1.0))
    max_iter: int = option(500, at_least(1), at_most(MAX_C_INT))
    tol: float = option(1e-6, positive(), at_most(1.0))
    acceptable_tol: float = option(1e-4, positive(), at_most(1.0))
    max_starts: int = option(12, at_least(1))

    section: ClassVar[str] = "ipopt"


@dataclass(frozen=True)
class BatchedOptions(StartOptions):
    """Options of :class:`~stlsynth.trajopt.gradient.BatchedSolver`.

    The starts are those of :class:`StartOptions`, with two random
    starts by default; every heuristic guess the scenario keeps is used.

    Parameters
    ----------
    iterations
        Adam steps.
    lr
        Adam's learning rate on controls normalised to ``[-1, 1]``; cosine-decayed to 0.
    temperature_start, temperature_end
        Geometric annealing of the smooth robustness' temperature.
    control_eps
        ``eps`` under the square root of the control cost.
    check_every
        Exact objective evaluated every this many steps to keep each row's best.
    chunk
        Instances optimised together (each with all its starts).
    dtype
        ``"float32"`` (fast) or ``"float64"``; results are always re-scored in float64.
    """

    iterations: int = option(1000, at_least(1))
    lr: float = option(0.05, positive(), at_most(1e6))
    temperature_start: float = option(3.0, positive(), at_most(1e6))
    temperature_end: float = option(30.0, positive(), at_most(1e6))
    control_eps: float = option(1e-4, positive(), at_most(1.0))
    random_starts: int = option(2, at_least(0))
    check_every: int = option(25, at_least(1))
    chunk: int = option(256, at_least(1))
    dtype: Literal["float32", "float64"] = "float32"

    section: ClassVar[str] = "batched"


@dataclass(frozen=True)
class ImitationOptions:
    """Imitation of the optimal set (the ``[train.imitation]`` table; off by default, as in
    the paper).

    Parameters
    ----------
    weight
        The imitation term's weight beside the STL loss at the first epoch (0: no term).
    anneal_epochs
        Epochs over which the weight falls linearly to zero (0: it stays at ``weight``).
    pretrain_passes
        Passes of behaviour cloning alone over the demonstrations before the first epoch
        (0: none).
    dagger_rounds
        Rounds of relabelling (DAgger) between the passes of cloning, which they split
        into ``dagger_rounds + 1`` equal parts: in each, the controller is rolled out on
        demonstrated instances and a solver plans the rest of the horizon from a visited
        state; the plans join the demonstrations, for the cloning after them and for the
        imitation term of the epochs (0: none).
    dagger_solves
        The budget: solves per round, at most.
    dagger_seconds
        The solver's wall-time limit per solve.
    """

    weight: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    anneal_epochs: float = option(0.0, at_least(0), omit_default=True)
    pretrain_passes: int = option(0, at_least(0), at_most(100_000), omit_default=True)
    dagger_rounds: int = option(0, at_least(0), at_most(1000), omit_default=True)
    dagger_solves: int = option(100, at_least(1), at_most(1_000_000), omit_default=True)
    dagger_seconds: float = option(1.0, positive(), at_most(1e6), omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "train.imitation")

    @property
    def enabled(self) -> bool:
        """Whether the training imitates at all (a weight, passes of cloning, or DAgger)."""
        return self.weight > 0 or self.pretrain_passes > 0 or self.dagger_rounds > 0


@dataclass(frozen=True)
class ClassifierOptions:
    """Algorithm 2 (paper Table II): Adam, cross-entropy, a held-out split.

    ``keep_epoch``: the weights the training returns and its checkpoint ends with, the last
    epoch's (the paper) or ``"best"``: those of the epoch with the highest held-out accuracy
    (the first of equals; needs a held-out split, ``val_fraction`` > 0). Its held-out
    accuracy then no longer estimates unseen instances', since it chose the epoch.
    ``pooling``: how the classifier reads each object set, the paper's ``"sum"`` of its
    rows' codes or ``"rows"``, the codes side by side in the rows' order (see
    :class:`~stlsynth.models.DeepSetsClassifier`).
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
    pooling: Literal["sum", "rows"] = option("sum", omit_default=True)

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
    ``"package.module:Class"`` (see :func:`~stlsynth.models.controller_class`; checked by
    :func:`stlsynth.experiment.check_config`). ``device``: where the controller trains,
    ``"cpu"``, ``"cuda"`` (refused where torch sees no CUDA device, by
    :func:`stlsynth.experiment.check_config` and by the training) or ``"auto"`` (CUDA where
    there is one); see :func:`~stlsynth.training.training_device`.
    ``compile``: the training rollouts (controller and system over the horizon, forward and
    backward) run as one ``torch.compile`` kernel, compiled for batches of ``batch_size`` (a
    smaller last batch runs eagerly; :func:`~stlsynth.training.rollout_kernel`); the same values
    within float32 rounding. On the CPU it needs a C++ compiler, and training is refused where
    none is installed (:func:`~stlsynth.training.check_compiler`); ``"auto"`` compiles where it
    can and trains eagerly elsewhere (:func:`~stlsynth.training.compiles_rollout`).
    ``rollback``: an epoch after which the scored satisfaction rate
    (:data:`~stlsynth.training.SCORED_INSTANCES`) lies more than this below the best epoch's
    so far is undone, weights and optimiser state, and run again at half the learning rate,
    which stays halved (at most :data:`~stlsynth.training.MAX_ROLLBACKS` times in a training;
    0: never). ``adam_beta2``: the decay of Adam's second-moment estimate (its first,
    ``beta1``, is 0.9): 0.99 remembers about 100 steps, the default 0.999 about 1 000.
    ``keep_epoch``: the weights the training returns and its checkpoint ends with, the last
    epoch's or ``"best"``: those of the epoch with the highest scored satisfaction (the first
    of equals; kept beside the checkpoint while it trains,
    :func:`~stlsynth.training.best_epoch_path`; see :attr:`stlsynth.training.TrainLog.kept`).
    ``pooling``: how the controller reads each object set, ``"sum"`` of its rows' codes
    (invariant to their order) or ``"rows"``, the codes side by side in the rows' order (see
    :class:`~stlsynth.models.RNNController`).
    ``imitation``: beyond the paper, the optimal controls imitated first and beside the STL loss
    (:class:`ImitationOptions`; off by default).
    """

    lr: float = option(1e-2, positive(), at_most(1e6))
    epochs: int = option(30, at_least(1))
    batch_size: int = option(8, at_least(1))
    hidden: int = option(32, at_least(1), at_most(65536))
    cell: Literal["lstm", "gru", "rnn"] = "lstm"
    pooling: Literal["sum", "rows"] = option("sum", omit_default=True)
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
        if self.warmup_epochs > self.epochs:
            raise FieldError(
                "warmup_epochs",
                f"must be in [0, epochs] (epochs = {self.epochs}), got {self.warmup_epochs!r}",
                "train",
            )
