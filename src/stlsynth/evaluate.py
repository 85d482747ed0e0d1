"""The paper's evaluation (eqs. (19)-(24)): accuracy, mean robustness, control, total and
distance costs of policies on test instances, per case and per cluster.

Conventions (docs/scenario.md): accuracy is the fraction of test instances with exact robustness
``> 0`` (eq. (19)); the mean control cost is taken over the instances that *every* compared
policy satisfies (eq. (22)); total = ``-mean robustness + gamma * mean control cost``;
``C_dist = sum_{k=0}^{T-1} ||p_{k+1} - p_goal||`` with ``p_goal`` the goal's centre (eq. (24)).
Beyond the paper: a 95% Wilson confidence interval for the accuracy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.models import Policy, rollout
from stlsynth.scenarios import Scenario
from stlsynth.stl import robustness
from stlsynth.training import training_device

__all__ = [
    "Metrics",
    "PolicyRollouts",
    "compare",
    "evaluate_policy",
    "score",
    "wilson_interval",
]


@dataclass(frozen=True)
class PolicyRollouts:
    """One policy on the test instances.

    Attributes
    ----------
    X, U
        States (N, T+1, n_x) and controls (N, T, n_u).
    robustness
        Exact robustness (N,).
    control_cost
        ``sum_k ||u_k||_R`` (N,), no smoothing.
    distance_cost
        ``C_dist`` (N,).
    cluster
        The cluster (N,) the policy's classifier chose (the clustering-based policy of
        eq. (18)), -1 for a policy without a classifier.
    """

    X: np.ndarray
    U: np.ndarray
    robustness: np.ndarray
    control_cost: np.ndarray
    distance_cost: np.ndarray
    cluster: np.ndarray

    @property
    def satisfied(self) -> np.ndarray:
        """Exact robustness > 0, (N,)."""
        return self.robustness > 0


@dataclass(frozen=True)
class Metrics:
    """The paper's Table V figures for one policy.

    Attributes
    ----------
    n
        Test instances.
    accuracy, accuracy_ci_low, accuracy_ci_high
        Fraction satisfied (eq. (19)) and its 95% Wilson interval.
    mean_robustness
        Mean exact robustness.
    mean_control_cost
        Mean control cost over the ``n_jointly_satisfied`` instances that every compared
        policy satisfies (eq. (22)); NaN when there are none.
    mean_total
        ``-mean_robustness + gamma * mean_control_cost``.
    mean_distance_cost
        Mean ``C_dist`` (eq. (24)).
    n_jointly_satisfied
        Test instances that every compared policy satisfies.
    """

    n: int
    accuracy: float
    accuracy_ci_low: float
    accuracy_ci_high: float
    mean_robustness: float
    mean_control_cost: float
    mean_total: float
    mean_distance_cost: float
    n_jointly_satisfied: int


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default).

    Returns
    -------
    tuple of float
        ``(low, high)`` within [0, 1]; NaN for ``n = 0``.
    """
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def evaluate_policy(
    scenario: Scenario, policy: Policy, instances: Instances, device: str = "cpu"
) -> PolicyRollouts:
    """Run ``policy`` on ``instances`` of ``scenario`` and score each rollout exactly.

    Parameters
    ----------
    scenario
        Gives the system, horizon, specification, control cost and goal.
    policy
        Any policy; one that picks a cluster by classifier (it has ``choose(x0, params)``,
        as :class:`~stlsynth.models.ClassifierSwitch`) has its choice recorded.
    instances
        ``x0`` (N, n_x) and ``params`` (N, N_rows, width).
    device
        Where the rollouts run: ``"cpu"``, ``"cuda"`` or ``"auto"``
        (:func:`~stlsynth.training.training_device`); the policy is back on the CPU after.

    Returns
    -------
    PolicyRollouts
        The rollouts in float64, scored on the CPU with the float64 specification.
    """
    where = training_device(device)
    x0 = torch.as_tensor(instances.x0, dtype=torch.float32, device=where)
    params = torch.as_tensor(instances.params, dtype=torch.float32, device=where)
    policy.to(where)
    try:
        with torch.no_grad():
            spec = scenario.spec(params)
            X, U = rollout(policy, scenario.system, x0, params, scenario.horizon, spec)
            cluster = _chosen_clusters(policy, x0, params)
    finally:
        policy.to("cpu")
    return score(scenario, X.cpu(), U.cpu(), instances, cluster)


def score(
    scenario: Scenario, X: Any, U: Any, instances: Instances, cluster: np.ndarray
) -> PolicyRollouts:
    """The exact scores of trajectories of ``instances``: states ``X`` (N, T+1, n_x) and
    controls ``U`` (N, T, n_u), however they were flown; ``cluster`` (N,) as
    :attr:`PolicyRollouts.cluster`. Scored in float64 with the float64 specification."""
    with torch.no_grad():
        X64, U64 = torch.as_tensor(X).double(), torch.as_tensor(U).double()
        rho = robustness(scenario.spec(torch.as_tensor(instances.params)), X64)
        dist = scenario.distance_cost(X64)
        cost = scenario.control_cost(U64)
    return PolicyRollouts(
        X64.numpy(), U64.numpy(), rho.numpy(), cost.numpy(), dist.numpy(), np.asarray(cluster)
    )


def _chosen_clusters(policy: Policy, x0: torch.Tensor, params: torch.Tensor) -> np.ndarray:
    """The cluster (N,) the policy's classifier picks for each instance; -1 without one."""
    choose = getattr(policy, "choose", None)
    if choose is None:
        return np.full(len(x0), -1)
    return np.asarray(choose(x0, params).cpu().numpy())


def compare(runs: Mapping[str, PolicyRollouts], gamma: float) -> dict[str, Metrics]:
    """Table V: the metrics of every policy, the control cost over the instances that all
    of them satisfy.

    Parameters
    ----------
    runs
        Policy name to its rollouts on the same N test instances.
    gamma
        Weight of the control cost in the total.

    Returns
    -------
    dict
        Policy name to its :class:`Metrics`, in the order of ``runs``.
    """
    names = list(runs)
    both = np.logical_and.reduce([runs[k].satisfied for k in names])
    out: dict[str, Metrics] = {}
    for k in names:
        r = runs[k]
        n = len(r.robustness)
        sat = int(r.satisfied.sum())
        lo, hi = wilson_interval(sat, n)
        rob = float(r.robustness.mean())
        ctrl = float(r.control_cost[both].mean()) if both.any() else float("nan")
        out[k] = Metrics(
            n=n,
            accuracy=sat / n,
            accuracy_ci_low=lo,
            accuracy_ci_high=hi,
            mean_robustness=rob,
            mean_control_cost=ctrl,
            mean_total=-rob + gamma * ctrl,
            mean_distance_cost=float(r.distance_cost.mean()),
            n_jointly_satisfied=int(both.sum()),
        )
    return out
