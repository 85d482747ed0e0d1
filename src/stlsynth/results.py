"""Typed results of the experiment's stages, one frozen dataclass per stage.

Each mirrors the JSON summary its stage writes to the run folder (``clusters.json``,
``classify.json``, ``train.json``, ``refine.json``, ``evaluate.json``): ``to_json()``
gives that dict, and ``from_json(data)`` reads it back, refusing a missing, unknown or
wrongly typed field with a :class:`~stlsynth.errors.StlsynthError` that names the field
(``metrics.single.accuracy``, say). :class:`SolveSummary` is the little the report needs of
the solve stage's :class:`~stlsynth.data.OptimalSet`.

Sequences are tuples; rows keyed by a name (a policy, a controller, a cluster number) are
dicts in the order the stage wrote them. The clustering-based policy of eq. (18) is the
policy named ``"clustered"`` in these results.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from stlsynth.evaluate import Metrics
from stlsynth.records import JsonRecord, decode, encode, refuse
from stlsynth.validation import show

__all__ = [
    "AblationResult",
    "Case",
    "CaseCosts",
    "ClassifyResult",
    "ClusterMetrics",
    "ClusterResult",
    "ControllerTraining",
    "EvaluateResult",
    "Flown",
    "ProvenInfeasible",
    "RefineResult",
    "RefineRound",
    "SeedsResult",
    "SolveSummary",
    "StageResult",
    "TrainResult",
]


@dataclass(frozen=True)
class StageResult(JsonRecord):
    """What every stage's JSON summary holds first.

    A subclass declares, beside its fields, the ``stage`` that writes it and its
    ``artifact``, the file of the run folder it is written to: the run folder finds a
    stage's summary by them (:meth:`stlsynth.rundir.RunDir.summary`), so a new stage's
    result needs no entry anywhere else.

    Attributes
    ----------
    config_hash
        The cache key of the configuration the stage computed its result for.
    """

    stage: ClassVar[str] = ""
    """The stage whose summary this is."""

    config_hash: str

    @staticmethod
    def summaries() -> dict[str, str]:
        """Every stage with a summary: its name to the summary's file."""
        return {cls.stage: cls.artifact for cls in _all_subclasses(StageResult) if cls.stage}


def _all_subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out += [sub, *_all_subclasses(sub)]
    return out


@dataclass(frozen=True)
class SolveSummary(JsonRecord):
    """What the report says of the solve stage's optimal set.

    Attributes
    ----------
    n_instances
        Instances solved.
    n_satisfied
        Solutions with exact robustness > 0 (failed solves not counted).
    n_failed
        Instances no start solved.
    """

    artifact: ClassVar[str] = "optimal.npz"

    n_instances: int
    n_satisfied: int
    n_failed: int

    @classmethod
    def from_optimal(cls, optimal: Any) -> SolveSummary:
        """The summary of an :class:`~stlsynth.data.OptimalSet`."""
        return cls(len(optimal), int(np.sum(optimal.satisfied)), int(np.sum(optimal.failed)))

    @property
    def satisfied_fraction(self) -> float:
        """``n_satisfied / n_instances`` (0 for an empty set)."""
        return self.n_satisfied / max(self.n_instances, 1)


@dataclass(frozen=True)
class ClusterResult(StageResult):
    """The cluster stage (Algorithm 1 features, X-means): ``clusters.json``.

    Attributes
    ----------
    n_clusters
        Number of clusters; cluster 1 is the largest.
    sizes
        Trajectories per cluster, (n_clusters,), decreasing.
    criterion, covariance, features
        The X-means criterion, its covariance model and the feature kind; for
        ``features = "signature"``, ``"min_share S"`` and ``""``.
    feature_dims
        Columns of the feature matrix.
    n_trajectories, n_failed_left_out
        Optimal trajectories clustered, and failed solves left out (label -1).
    history
        Number of centres after each X-means improve-structure step; for
        ``features = "signature"``, the distinct signatures and the clusters.
    """

    stage: ClassVar[str] = "cluster"
    artifact: ClassVar[str] = "clusters.json"

    n_clusters: int
    sizes: tuple[int, ...]
    criterion: str
    covariance: str
    features: str
    feature_dims: int
    n_trajectories: int
    n_failed_left_out: int
    history: tuple[int, ...]


@dataclass(frozen=True)
class ClassifyResult(StageResult):
    """The classify stage (Algorithm 2): ``classify.json``.

    Attributes
    ----------
    n_classes, n_labelled
        Clusters it tells apart, and labelled optimal instances it learnt from.
    val_fraction
        Fraction of them held out.
    val_accuracy, train_accuracy
        Accuracy of the weights kept, held out and on the training part.
    epochs, wall_time_s
        Epochs trained and their summed wall time in seconds.
    kept_epoch
        The epoch whose weights the classifier kept (``classify.keep_epoch = "best"``);
        None: the last.
    """

    stage: ClassVar[str] = "classify"
    artifact: ClassVar[str] = "classify.json"

    n_classes: int
    n_labelled: int
    val_fraction: float
    val_accuracy: float
    train_accuracy: float
    epochs: int
    wall_time_s: float
    kept_epoch: int | None = None


@dataclass(frozen=True)
class ControllerTraining:
    """One controller of ``train.json`` (a row of the paper's Table IV).

    Attributes
    ----------
    n_instances, epochs
        Training instances and epochs.
    train_time_s
        Summed wall time of its epochs (undone attempts included), seconds.
    final_satisfied, final_robustness
        Fraction satisfied and mean exact robustness on its instances (the first
        :data:`~stlsynth.training.SCORED_INSTANCES` of them at most) with the weights it kept:
        the last epoch's, or the best one's (``keep_epoch``, :attr:`TrainLog.final
        <stlsynth.training.TrainLog.final>`).
    fine_tuned_from_single
        Whether it started from the single controller's weights.
    device
        The torch device it trained on (``"cpu"``, ``"cuda"``).
    compiled
        Whether its rollouts were compiled as a ``torch.compile`` kernel (``train.compile``
        as its machine resolved it, for a controller with at least a batch of instances;
        under ``"auto"`` a kernel that fails to build trains eagerly after all).
    """

    n_instances: int
    epochs: int
    train_time_s: float
    final_satisfied: float
    final_robustness: float
    fine_tuned_from_single: bool
    device: str = "cpu"
    compiled: bool = False


@dataclass(frozen=True)
class TrainResult(StageResult):
    """The train stage (Algorithms 3 and 4): ``train.json``.

    Attributes
    ----------
    controllers
        Controller name (``"single"``, ``"cluster-<c>"``, ``"conditioned"`` with
        ``train.conditioned``) to its training, in the order they finished.
    cluster_sizes
        Training instances the classifier sends to each cluster (Algorithm 3), (n_clusters,).
    """

    stage: ClassVar[str] = "train"
    artifact: ClassVar[str] = "train.json"

    controllers: dict[str, ControllerTraining]
    cluster_sizes: tuple[int, ...]


@dataclass(frozen=True)
class AblationResult(StageResult):
    """The ablation stage (:class:`~stlsynth.config.AblationConfig`): ``ablation.json``.

    Attributes
    ----------
    controllers
        Controller name (``"ensemble-<j>"``, ``"random-cluster-<c>"``) to its training.
    random_sizes
        Training instances the random classifier sends to each part, (n_clusters,).
    random_label_counts
        Optimal instances given each random label (the cluster sizes, shuffled).
    classifier_val_accuracy
        The random classifier's held-out accuracy on its labels (chance, if it learns
        nothing).
    refined
        The random partition's controllers refined as the refine stage refines the
        clusters' (with ``refine.enabled``; None without).
    """

    stage: ClassVar[str] = "ablation"
    artifact: ClassVar[str] = "ablation.json"

    controllers: dict[str, ControllerTraining]
    random_sizes: tuple[int, ...]
    random_label_counts: tuple[int, ...]
    classifier_val_accuracy: float
    refined: RefineResult | None


@dataclass(frozen=True)
class SeedsResult(JsonRecord):
    """The experiment over several training seeds (:func:`stlsynth.stages.run_seeds`):
    ``seeds.json`` in the first seed's run folder.

    Attributes
    ----------
    train_seeds
        Each repetition's ``train.seed``, (n_seeds,).
    folders
        Each repetition's run folder, relative to the first's (``"."`` for the first).
    accuracy, mean_robustness
        Policy name to its figure on the shared test set in each repetition, (n_seeds,).
    """

    artifact: ClassVar[str] = "seeds.json"

    train_seeds: tuple[int, ...]
    folders: tuple[str, ...]
    accuracy: dict[str, tuple[float, ...]]
    mean_robustness: dict[str, tuple[float, ...]]


@dataclass(frozen=True)
class RefineRound:
    """One round of ``refine.json``: the labels its controllers give the training instances.

    Attributes
    ----------
    round
        0 for the train stage's controllers, ``r`` after the r-th fine-tuning.
    label_counts
        Instances each controller serves best, (n_clusters,).
    best_satisfied
        Fraction of instances that some controller of the round satisfies.
    """

    round: int
    label_counts: tuple[int, ...]
    best_satisfied: float


@dataclass(frozen=True)
class RefineResult(StageResult):
    """The refine stage (beyond the paper): ``refine.json``.

    Attributes
    ----------
    rounds
        Every round, 0 first.
    kept_round
        The round whose controllers the refined policy keeps.
    label
        How the refined classifier's labels were chosen (``"objective"``, ``"robustness"``).
    final_label_counts
        Instances per controller in those labels, (n_clusters,).
    n_instances
        Training instances.
    classifier_val_accuracy, classifier_train_accuracy
        The refined classifier's accuracy with the weights it kept.
    clustered_satisfied
        Fraction of training instances that the controller the refined classifier picks
        satisfies (the refined clustered policy of eq. (18)).
    controllers_train_time_s, classifier_train_time_s, wall_time_s
        Seconds spent fine-tuning controllers (all rounds), training the classifier, and
        in the whole stage.
    """

    stage: ClassVar[str] = "refine"
    artifact: ClassVar[str] = "refine.json"

    rounds: tuple[RefineRound, ...]
    kept_round: int
    label: str
    final_label_counts: tuple[int, ...]
    n_instances: int
    classifier_val_accuracy: float
    classifier_train_accuracy: float
    clustered_satisfied: float
    controllers_train_time_s: float
    classifier_train_time_s: float
    wall_time_s: float


@dataclass(frozen=True)
class Flown:
    """Policies flown step by step (:class:`~stlsynth.runtime.Runtime`), with or without
    the backup, on the first ``n`` test instances, under process noise ``noise_std``.

    Attributes
    ----------
    n
        Instances flown.
    noise_std
        Standard deviation of the process noise per state component (empty: none).
    metrics
        Row name (``"<policy>_flown"``, ``"<policy>_backup"``) to its Table V metrics,
        compared among these rows only.
    switches_per_episode
        Row name to the mean number of backup switches per instance.
    median_step_s, worst_step_s
        Row name to the median and the largest wall time of one control step, seconds.
    moving_speed
        The speed of the moving obstacles (0: they stay).
    control_noise
        The actuator noise's standard deviation, a fraction of the control range (0: none).
    accuracy_feasible
        Row name to the fraction satisfied among the flown instances not proven
        infeasible (empty where the scenario proves nothing).
    worse_with_backup
        ``"<policy>_backup"`` to the number of episodes that end less robust than the
        same policy's flown without the backup (``flown.npz`` holds every episode's
        robustness, so the per-episode differences).
    """

    n: int
    noise_std: tuple[float, ...]
    metrics: dict[str, Metrics]
    switches_per_episode: dict[str, float]
    median_step_s: dict[str, float]
    worst_step_s: dict[str, float]
    moving_speed: float = 0.0
    control_noise: float = 0.0
    accuracy_feasible: dict[str, float] = field(default_factory=dict)
    worse_with_backup: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class ProvenInfeasible:
    """Test instances the scenario proves no control sequence can satisfy.

    Attributes
    ----------
    n_proven
        How many.
    accuracy_upper_bound
        The accuracy no policy can exceed: the fraction not proven infeasible.
    accuracy_among_rest
        Policy name to its accuracy on the instances not proven infeasible (NaN if none).
    """

    n_proven: int
    accuracy_upper_bound: float
    accuracy_among_rest: dict[str, float]


@dataclass(frozen=True)
class CaseCosts:
    """One policy on one test case (a cell of the paper's Table VI)."""

    robustness: float
    control_cost: float
    total: float
    distance_cost: float


_CASE_KEYS = ("case", "cluster")


@dataclass(frozen=True)
class Case(JsonRecord):
    """One row of the paper's Table VI.

    In JSON the policies are keys of the row itself, next to ``case`` and ``cluster``.

    Attributes
    ----------
    case
        1-based test case number.
    cluster
        1-based cluster the clustering-based policy's classifier picks for it.
    policies
        Policy name to its costs on the case.
    """

    case: int
    cluster: int
    policies: dict[str, CaseCosts]

    def __post_init__(self) -> None:
        clash = [k for k in _CASE_KEYS if k in self.policies]
        if clash:
            raise ValueError(f"a policy cannot be named {clash[0]!r} in a Case")

    def to_json(self) -> dict:
        """The row as ``evaluate.json`` writes it."""
        return {"case": self.case, "cluster": self.cluster, **encode(self.policies)}

    @classmethod
    def decode(cls, data: Any, source: str, where: str) -> Case:
        """Read a row found at ``where`` in the file ``source``."""
        if not isinstance(data, dict):
            raise refuse(source, where, f"must be an object, got {show(data)}")
        for key in _CASE_KEYS:
            if key not in data:
                raise refuse(source, f"{where}.{key}", "is missing")
        case, cluster = (decode(data[k], int, source, f"{where}.{k}") for k in _CASE_KEYS)
        rest = {k: v for k, v in data.items() if k not in _CASE_KEYS}
        return cls(case, cluster, decode(rest, dict[str, CaseCosts], source, where))


@dataclass(frozen=True)
class ClusterMetrics:
    """One policy on the test instances the classifier sends to one cluster.

    Attributes
    ----------
    n
        Test instances in the cluster.
    accuracy, mean_robustness
        The policy's fraction satisfied and mean exact robustness on them.
    """

    n: int
    accuracy: float
    mean_robustness: float


@dataclass(frozen=True)
class EvaluateResult(StageResult):
    """The evaluate stage (section V): ``evaluate.json``.

    Policy names: ``"single"`` (the single RNN), ``"clustered"`` (eq. (18)) and, as
    configured, ``"clustered_simulate"``, ``"clustered_refined"`` and
    ``"clustered_refined_simulate"``.

    Attributes
    ----------
    n_test, gamma
        Test instances, and the control weight of the total loss.
    proven_infeasible
        Test instances proven infeasible, None when the scenario has no such proof.
    simulate_pools
        Simulate-select policy name to the number of controllers it picks from.
    simulate_pool
        Which controllers the refined simulate-select policy picks from (``"kept"``,
        ``"rounds"``).
    metrics
        Policy name to its Table V metrics, control over the instances all policies satisfy.
    vs_single
        Policy name to the metrics of ``"single"`` and of it, compared alone.
    cases
        Table VI rows.
    per_cluster
        1-based cluster number (a string) to policy name to the policy's metrics there.
    flown
        The policies flown step by step through :class:`~stlsynth.runtime.Runtime`
        (``evaluate.flown`` instances), None when none were.
    """

    stage: ClassVar[str] = "evaluate"
    artifact: ClassVar[str] = "evaluate.json"

    n_test: int
    gamma: float
    proven_infeasible: ProvenInfeasible | None
    simulate_pools: dict[str, int]
    simulate_pool: str
    metrics: dict[str, Metrics]
    vs_single: dict[str, dict[str, Metrics]]
    cases: tuple[Case, ...]
    per_cluster: dict[str, dict[str, ClusterMetrics]]
    flown: Flown | None = None
