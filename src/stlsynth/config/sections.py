"""The sections of an experiment's configuration: one frozen dataclass per stage, every
field checked with the rules it declares (see :mod:`stlsynth.validation`)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Literal

from stlsynth.options import (
    BatchedOptions,
    ClassifierOptions,
    ControllerOptions,
    ImitationOptions,
    IpoptOptions,
)
from stlsynth.validation import (
    FieldError,
    Interval,
    at_least,
    at_most,
    between,
    check_fields,
    each,
    nested,
    option,
    positive,
    seed_option,
    show,
)

__all__ = [
    "AblationConfig",
    "ClusterConfig",
    "EvaluateConfig",
    "ExperimentConfig",
    "RefineConfig",
    "ScenarioConfig",
    "SolveConfig",
    "TrainConfig",
]


@dataclass(frozen=True)
class ScenarioConfig:
    """Which scenario, and its options (any field of the scenario class).

    ``options`` is a sorted tuple of ``(key, value)`` pairs so the config stays hashable.
    The scenario class defines which options there are: the section is checked against it,
    and the scenario built, by :func:`stlsynth.scenarios.build_scenario` (which
    :func:`stlsynth.experiment.check_config` calls where an experiment is loaded).
    """

    name: str = "reach_via_transit"
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_fields(self, "scenario")


@dataclass(frozen=True)
class SolveConfig:
    """The optimal-control stage (Algorithm 1, lines 1-4).

    Parameters
    ----------
    n
        Number of instances to solve (it enters the keys of the solve stage's set, not
        those of its shards: more instances add shards).
    seed
        Seed of the instances and of the solvers' random starts.
    solver
        ``"ipopt"`` (multi-start), ``"batched"`` (PyTorch) or ``"hybrid"`` (batched, then
        IPOPT from the best candidates). The options of a solver not in use (``ipopt``,
        ``batched``, ``polish``) do not enter the cache keys.
    executor, workers, ray_address
        Where shards run, never what they hold: ``"local"`` (a process pool of
        ``workers`` processes, 0 for one per CPU core) or ``"ray"`` (the Ray cluster at
        ``ray_address``; ``""`` starts a local one).
    shard_size
        Instances per task and per stored shard (the unit of resumption); 0 (default)
        means 10 for IPOPT and 100 for the batched solvers, which need larger batches.
    polish
        Hybrid solver: how many batched candidates of each instance IPOPT starts from.
    ipopt, batched
        The solvers' options.
    """

    n: int = option(200, at_least(1), first_stage="solve")
    seed: int = seed_option()
    solver: Literal["ipopt", "batched", "hybrid"] = "ipopt"
    executor: Literal["local", "ray"] = option("local", affects_results=False)
    workers: int = option(0, at_least(0), at_most(1024), affects_results=False)
    ray_address: str = option("", affects_results=False)
    shard_size: int = option(0, at_least(0), effective="resolved_shard_size")
    polish: int = option(2, at_least(1), used_if=("solver", "hybrid"))
    ipopt: IpoptOptions = field(
        default_factory=IpoptOptions, metadata=nested(used_if=("solver", "ipopt", "hybrid"))
    )
    batched: BatchedOptions = field(
        default_factory=BatchedOptions, metadata=nested(used_if=("solver", "batched", "hybrid"))
    )

    def __post_init__(self) -> None:
        check_fields(self, "solve")

    @property
    def resolved_shard_size(self) -> int:
        """``shard_size``, with 0 resolved by solver (10 for IPOPT, 100 otherwise)."""
        if self.shard_size:
            return self.shard_size
        return 10 if self.solver == "ipopt" else 100

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)


@dataclass(frozen=True)
class ClusterConfig:
    """The clustering stage (Algorithm 1's features, then X-means).

    Parameters
    ----------
    features
        ``"landmark_mds"`` (default: an embedding of the Algorithm 1 distances through
        landmark trajectories), ``"distance_rows"`` (the paper's rows of ``D``) or
        ``"signature"`` (beyond the paper: no X-means; one cluster per frequent signature of
        the trajectories under the specification, which option of each disjunction and
        object set they satisfy first, :func:`stlsynth.cluster.cluster_signatures`). The
        X-means keys do not apply to it. It needs a specification that makes a choice
        (:func:`stlsynth.cluster.choice_points`).
    criterion
        ``"pyclustering_bic"`` (default: the criterion the paper ran), ``"bic"`` (Pelleg and
        Moore), ``"aic"`` or ``"mic"`` (the paper's appendix).
    covariance
        Likelihood model of the criterion: ``"spherical"`` (Pelleg and Moore) or
        ``"diagonal"``.
    kmax, k_init, n_split_trials
        X-means' largest and initial number of clusters and restarts of each local 2-means.
    seed
        Seed of the landmarks and of k-means.
    n_landmarks, mds_dims
        Landmark trajectories and embedding dimension of ``landmark_mds``.
    weights
        Diagonal of ``M`` in ``||x||_M``, one weight per state component; empty for the
        position components (the default).
    max_samples
        X-means chooses the number of clusters on at most this many trajectories (then
        k-means labels all of them); 0 for no limit.
    min_share, signature_order
        ``"signature"``: the smallest share of the trajectories whose signature makes a
        cluster of its own (rarer ones join the nearest such one; so at most
        ``1 / min_share`` clusters), and whether the order in which the choice points are
        satisfied tells signatures apart too.
    """

    features: Literal["landmark_mds", "distance_rows", "signature"] = "landmark_mds"
    criterion: Literal["bic", "aic", "mic", "pyclustering_bic"] = "pyclustering_bic"
    covariance: Literal["spherical", "diagonal"] = "spherical"
    kmax: int = option(20, at_least(1))
    k_init: int = option(1, at_least(1))
    n_split_trials: int = option(10, at_least(1))
    seed: int = seed_option()
    n_landmarks: int = option(200, at_least(2))
    mds_dims: int = option(20, at_least(1))
    weights: tuple[float, ...] = option((), each(at_least(0), at_most(1e6)))
    max_samples: int = option(1000, Interval(lo=2, also=(0,)))
    min_share: float = option(0.02, between(0, 1), used_if=("features", "signature"))
    signature_order: bool = option(False, used_if=("features", "signature"))

    def __post_init__(self) -> None:
        check_fields(self, "cluster")
        if self.weights and not any(self.weights):
            problem = f"must be weights with a positive entry, got {show(list(self.weights))}"
            raise FieldError("weights", problem, "cluster")
        if self.k_init > self.kmax:
            raise FieldError(
                "k_init", f"must be <= kmax ({self.kmax}), got {self.k_init}", "cluster"
            )


@dataclass(frozen=True)
class TrainConfig:
    """The controller-training stage (Algorithms 3 and 4), and the single-RNN baseline.

    A configuration file writes the keys of ``controller`` in the ``[train]`` table, beside
    those below.

    Parameters
    ----------
    n_train
        New instances (seeded apart from the solve stage's, by ``controller.seed``), split
        by the classifier's prediction.
    controller
        How every controller is trained (paper Table III: lr 0.01, 30 epochs, batch 8, one
        layer of 32).
    init_from_single
        Beyond the paper: train the single controller first, then start every cluster's
        controller from it and fine-tune it on the cluster's instances for
        ``finetune_epochs`` at ``finetune_lr`` (smooth temperature fixed at
        ``controller.temperature_end``), instead of training each from scratch.
    finetune_epochs, finetune_lr
        The fine-tuning of ``init_from_single``.
    conditioned
        Beyond the paper: also train one mode-conditioned controller
        (:class:`~stlsynth.models.ModeConditionedController`, ``"conditioned"``) on all
        ``n_train`` instances, told each instance's cluster by the classify stage's
        classifier, which it holds; the evaluation reports it beside the paper's policies.
        It enters the keys from the evaluate stage on: turning it on trains this controller
        alone and keeps the others.
    workers
        Controllers trained at the same time, each in its own process (0 = one per CPU
        core). It changes where they are trained, not what they learn.
    executor, ray_address
        Where the controllers of the train, refine and ablation stages train, never what
        they learn: ``"local"`` (``workers`` processes) or ``"ray"`` (one Ray task each on
        the cluster at ``ray_address``; ``""`` starts a local one of ``workers`` CPUs).
    """

    n_train: int = option(2000, at_least(1))
    controller: ControllerOptions = field(
        default_factory=ControllerOptions, metadata=nested(inline=True)
    )
    init_from_single: bool = False
    finetune_epochs: int = option(10, at_least(1))
    finetune_lr: float = option(1e-3, positive(), at_most(1e6))
    conditioned: bool = option(False, first_stage="evaluate", omit_default=True)
    workers: int = option(0, at_least(0), at_most(1024), affects_results=False)
    executor: Literal["local", "ray"] = option("local", affects_results=False)
    ray_address: str = option("", affects_results=False)

    def __post_init__(self) -> None:
        check_fields(self, "train")

    @property
    def seed(self) -> int:
        """The stage's seed: of its instances and of the controllers' initial weights."""
        return self.controller.seed

    @property
    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of CPU cores."""
        return self.workers or (os.cpu_count() or 1)

    def finetune_options(self) -> ControllerOptions:
        """The options of the fine-tuning of cluster controllers (``init_from_single``):
        from a trained controller, without imitation."""
        return dataclasses.replace(
            self.controller,
            imitation=ImitationOptions(),
            epochs=self.finetune_epochs,
            lr=self.finetune_lr,
            lr_schedule="constant",
            warmup_epochs=0.0,
            temperature_start=self.controller.temperature_end,
        )


@dataclass(frozen=True)
class AblationConfig:
    """Beyond the paper: is it the clustering, or only having several controllers?

    With ``enabled``, the ablation stage trains, beside the paper's policies and with the
    train stage's options, as many controllers as there are clusters two other ways: (a)
    an ensemble, each trained on all the training instances from another seed (the
    single RNN and ``K - 1`` more, seeds ``train.seed + 1 ..``), picked by simulate-select;
    (b) a random partition: the optimal instances get random labels (as many of each as
    the clusters have), a classifier of the ``[classify]`` options learns them, and one
    controller is trained on each part of the training instances it sends there. The
    evaluation reports both beside the paper's and the refined policies, on the same test
    instances.
    """

    enabled: bool = option(False, omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "ablation")


@dataclass(frozen=True)
class EvaluateConfig:
    """The evaluation stage (paper section V.C).

    Parameters
    ----------
    n_test
        Test instances (the paper: 200), drawn from seeds of their own stage.
    seed
        Seed of the test instances.
    cases
        How many test instances get a per-case row (Table VI) and a panel in the figure.
    simulate
        Also evaluate the switching policies with ``select="simulate"`` (beyond the paper):
        the paper's controllers and, with ``refine.enabled``, the refined ones.
    simulate_rule
        How simulate-select picks: ``"objective"`` (default), among the controllers that
        satisfy the instance, the lowest paper objective (12); ``"robustness"``, the most
        robust (see :func:`stlsynth.models.best_controllers`).
    simulate_pool
        The controllers the refined simulate-select policy picks from: ``"kept"`` (default)
        the refined policy's, one per cluster; ``"rounds"`` every controller the refine
        stage went through (the train stage's and every round's, ``refine.rounds + 1`` per
        cluster at most), since a later round can lose instances an earlier one served.
    flown
        Beyond the paper: the first ``flown`` test instances are also flown step by step
        through :class:`~stlsynth.runtime.Runtime` (the single, clustered and refined
        policies), with the live monitor; 0: none.
    backup, backup_margin, backup_solve_seconds
        Also fly the clustered and refined policies with a
        :class:`~stlsynth.runtime.Backup` of that margin; with ``backup_solve_seconds``
        positive, the backup also solves the rest of the horizon with IPOPT within that
        wall time per step, and the single policy is flown with it too.
    noise_std
        Process noise on the flown plant, per state component (empty: none), seeded by
        ``seed``: the disturbed world where an open-loop plan fails and feedback with a
        backup should not.
    control_noise
        An imprecise actuator: the plant receives each control plus Gaussian noise of this
        standard deviation as a fraction of the control's range, kept inside the bounds
        (:class:`~stlsynth.runtime.ControlNoise`); 0: none.
    moving_speed, moving_start
        Obstacles that move: from step ``moving_start`` on, every disc and box of the
        environment drifts ``moving_speed`` per step in a direction drawn per instance
        (:class:`~stlsynth.runtime.MovingObstacles`); 0: they stay. In a disturbed world
        (noise of either kind or moving obstacles) each flown policy's undisturbed controls are also
        replayed open loop (the ``_open_loop`` rows).
    device
        Where the policies are rolled out on the test instances: ``"cpu"``, ``"cuda"``
        (refused where torch sees no CUDA device) or ``"auto"``; scored on the CPU in
        float64 either way.
    """

    n_test: int = option(200, at_least(1))
    seed: int = seed_option()
    cases: int = option(8, at_least(0))
    simulate: bool = True
    simulate_rule: Literal["objective", "robustness"] = "objective"
    simulate_pool: Literal["kept", "rounds"] = "kept"
    flown: int = option(0, at_least(0), omit_default=True)
    backup: bool = option(False, omit_default=True)
    backup_margin: float = option(0.0, between(-1e6, 1e6), omit_default=True)
    backup_solve_seconds: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    noise_std: tuple[float, ...] = option((), each(at_least(0), at_most(1e6)), omit_default=True)
    control_noise: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    moving_speed: float = option(0.0, at_least(0), at_most(1e6), omit_default=True)
    moving_start: int = option(1, at_least(1), omit_default=True)
    device: Literal["cpu", "cuda", "auto"] = option("cpu", omit_default=True)

    def __post_init__(self) -> None:
        check_fields(self, "evaluate")
        if self.flown > self.n_test:
            problem = f"must be <= n_test ({self.n_test}), got {self.flown}"
            raise FieldError("flown", problem, "evaluate")


@dataclass(frozen=True)
class RefineConfig:
    """Beyond the paper: refine the switching policy on its own controllers' results.

    The classifier of Algorithm 2 learns the clusters of the optimal trajectories, which
    says little about which trained controller will satisfy the specification on an
    instance. With ``enabled``, every training instance (the train stage's ``n_train``) is
    labelled with the cluster controller that reaches the highest exact robustness on it;
    for ``rounds`` rounds every controller is fine-tuned on the instances so labelled
    (``epochs``, ``lr``, ``batch_size``, the smooth temperature at ``train.temperature_end``)
    and the instances are labelled again; then a classifier of the ``[classify]``
    architecture is trained on the final labels (``classifier_epochs``,
    ``classifier_batch_size``). The evaluation reports the refined switching policy beside
    the paper's. A hard-assignment alternation, like k-means over controllers.

    The rounds widen what the controllers cover; ``label`` sets the final labels, those the
    classifier learns: ``"objective"`` (default) picks, among the controllers that satisfy
    the specification on the instance, the one of lowest paper objective (12)
    ``-robustness + gamma * control cost`` (the most robust one where none satisfies);
    ``"robustness"`` the most robust one, as in the rounds. ``keep``: ``"best"`` (default)
    keeps the controllers of the round (0 = the train stage's) whose best controller
    satisfies the most training instances, ``"last"`` those of the last round.

    A round's controllers depend on the train stage and on ``epochs``, ``lr`` and
    ``batch_size``, not on the fields used after the rounds (``rounds``, ``classifier_*``,
    ``label``, ``keep``): those enter the key of the whole stage only (``first_stage``), so
    raising ``rounds`` keeps the rounds already trained.
    """

    enabled: bool = False
    rounds: int = option(2, at_least(0), first_stage="refine")
    epochs: int = option(10, at_least(1))
    lr: float = option(1e-3, positive(), at_most(1e6))
    batch_size: int = option(64, at_least(1))
    classifier_epochs: int = option(100, at_least(1), first_stage="refine")
    classifier_batch_size: int = option(128, at_least(1), first_stage="refine")
    label: Literal["objective", "robustness"] = option("objective", first_stage="refine")
    keep: Literal["best", "last"] = option("best", first_stage="refine")

    def __post_init__(self) -> None:
        check_fields(self, "refine")


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: one section per stage."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    solve: SolveConfig = field(default_factory=SolveConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    classify: ClassifierOptions = field(default_factory=ClassifierOptions)
    train: TrainConfig = field(default_factory=TrainConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)

    def __post_init__(self) -> None:
        check_fields(self, None)
