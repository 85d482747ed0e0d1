"""The typed stage results: JSON round trips, refusals naming the field, and the summaries a
real tiny run writes."""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.config import config_from_dict
from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError
from stlsynth.evaluate import Metrics
from stlsynth.results import (
    Case,
    CaseCosts,
    ClassifyResult,
    ClusterResult,
    ControllerTraining,
    EvaluateResult,
    ProvenInfeasible,
    RefineResult,
    RefineRound,
    SolveSummary,
    TrainResult,
)
from stlsynth.rundir import read_json_artifact
from stlsynth.stages import run as run_all

RESULTS = (ClusterResult, ClassifyResult, TrainResult, RefineResult, EvaluateResult, SolveSummary)

NAMES = st.text("abcdefghij_-0123456789", min_size=1, max_size=8).filter(
    lambda k: k not in ("case", "cluster")
)


def _strategy(hint: typing.Any) -> st.SearchStrategy:
    """Random values of a result field's type, read from the type hints (NaN left out:
    it is never equal to itself; see the NaN test)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is types.UnionType:
        (inner,) = [a for a in args if a is not type(None)]
        return st.none() | _strategy(inner)
    if origin is tuple:
        return st.lists(_strategy(args[0]), max_size=3).map(tuple)
    if origin is dict:
        return st.dictionaries(NAMES, _strategy(args[1]), max_size=3)
    if dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        fields = {f.name: _strategy(hints[f.name]) for f in dataclasses.fields(hint)}
        return st.builds(hint, **fields)
    return {
        bool: st.booleans(),
        int: st.integers(-(2**40), 2**40),
        float: st.floats(allow_nan=False),
        str: st.text(max_size=8),
    }[hint]


@pytest.mark.parametrize("cls", RESULTS, ids=lambda c: c.__name__)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_from_json_inverts_to_json_through_json_text(cls, data):
    result = data.draw(_strategy(cls))
    text = json.dumps(result.to_json())
    assert cls.from_json(json.loads(text)) == result


def _metrics(**changes) -> Metrics:
    base = dict(
        n=4,
        accuracy=0.5,
        accuracy_ci_low=0.15,
        accuracy_ci_high=0.85,
        mean_robustness=-0.25,
        mean_control_cost=12.5,
        mean_total=0.375,
        mean_distance_cost=300.0,
        n_jointly_satisfied=1,
    )
    return Metrics(**{**base, **changes})


def _evaluation() -> EvaluateResult:
    costs = CaseCosts(robustness=0.5, control_cost=30.0, total=-0.2, distance_cost=210.0)
    return EvaluateResult(
        config_hash="abc",
        n_test=4,
        gamma=0.01,
        proven_infeasible=ProvenInfeasible(1, 0.75, {"single": 0.5, "clustered": 2 / 3}),
        simulate_pools={},
        simulate_pool="kept",
        metrics={"single": _metrics(), "clustered": _metrics(accuracy=0.75)},
        vs_single={"clustered": {"single": _metrics(), "clustered": _metrics(accuracy=0.75)}},
        cases=(Case(1, 2, {"single": costs, "clustered": costs}),),
        per_cluster={},
    )


def test_case_rows_keep_the_policies_beside_case_and_cluster():
    row = _evaluation().to_json()["cases"][0]
    assert row == {
        "case": 1,
        "cluster": 2,
        "single": {"robustness": 0.5, "control_cost": 30.0, "total": -0.2, "distance_cost": 210.0},
        "clustered": {
            "robustness": 0.5,
            "control_cost": 30.0,
            "total": -0.2,
            "distance_cost": 210.0,
        },
    }


def test_case_refuses_a_policy_named_like_its_own_keys():
    costs = CaseCosts(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="'cluster'"):
        Case(1, 1, {"cluster": costs})


def test_nan_metrics_survive_the_json_file():
    result = dataclasses.replace(
        _evaluation(), metrics={"single": _metrics(mean_control_cost=math.nan)}
    )
    back = EvaluateResult.from_json(json.loads(json.dumps(result.to_json())))
    assert math.isnan(back.metrics["single"].mean_control_cost)
    assert back.metrics["single"].accuracy == 0.5


def test_an_integer_is_read_as_a_number_and_a_number_is_not_an_integer():
    data = _evaluation().to_json()
    data["gamma"] = 1
    assert EvaluateResult.from_json(data).gamma == 1.0
    assert isinstance(EvaluateResult.from_json(data).gamma, float)
    data["n_test"] = 4.0
    with pytest.raises(StlsynthError, match=r"evaluate\.json: field 'n_test' must be an integer"):
        EvaluateResult.from_json(data)


def _broken(path: str, value: object = None, delete: bool = False) -> dict:
    """``evaluate.json`` of :func:`_evaluation` with the field at ``path`` changed."""
    data = _evaluation().to_json()
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    if delete:
        del node[last]
    else:
        node[int(last) if isinstance(node, list) else last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "delete", "message"),
    [
        ("n_test", None, True, "field 'n_test' is missing"),
        ("metrics.single.accuracy", None, True, "field 'metrics.single.accuracy' is missing"),
        ("metrics.single.accuracy", "0.5", False, "'metrics.single.accuracy' must be a number"),
        ("metrics.single.n", True, False, "field 'metrics.single.n' must be an integer"),
        ("cases.0.cluster", None, True, r"field 'cases\[0\].cluster' is missing"),
        ("cases.0.single.total", [], False, r"'cases\[0\].single.total' must be a number"),
        ("cases", {}, False, "field 'cases' must be a list"),
        ("metrics", [], False, "field 'metrics' must be an object"),
        ("proven_infeasible.n_proven", 1.5, False, "'proven_infeasible.n_proven' must be an"),
        ("simulate_pool", 3, False, "field 'simulate_pool' must be a string"),
        ("surprise", 1, False, "field 'surprise' is not one of this result's fields"),
    ],
)
def test_from_json_refuses_a_bad_field_naming_it(path, value, delete, message):
    with pytest.raises(StlsynthError, match=message):
        EvaluateResult.from_json(_broken(path, value, delete))


def test_from_json_refuses_a_row_that_is_not_an_object():
    data = TrainResult("k", {"single": ControllerTraining(1, 1, 0.5, 0.0, -1.0, False)}, (1,))
    raw = data.to_json()
    raw["controllers"]["single"] = 3
    with pytest.raises(StlsynthError, match=r"train\.json: field 'controllers\.single' must be"):
        TrainResult.from_json(raw)
    raw["controllers"]["single"] = {**data.to_json()["controllers"]["single"], "epochs": None}
    with pytest.raises(StlsynthError, match=r"'controllers\.single\.epochs' must be an integer"):
        TrainResult.from_json(raw)
    with pytest.raises(StlsynthError, match=r"train\.json: field '\(top level\)' must be an"):
        TrainResult.from_json([])


def _refine_json() -> dict:
    return {
        "config_hash": "k",
        "rounds": [
            {"round": 0, "label_counts": [3, 1], "best_satisfied": 0.5},
            {"round": 1, "label_counts": [2, 2], "best_satisfied": 0.75},
        ],
        "kept_round": 1,
        "label": "objective",
        "final_label_counts": [2, 2],
        "n_instances": 4,
        "classifier_val_accuracy": 1.0,
        "classifier_train_accuracy": 0.75,
        "clustered_satisfied": 0.5,
        "controllers_train_time_s": 0,
        "classifier_train_time_s": 0.25,
        "wall_time_s": 2.0,
    }


def test_refine_result_reads_its_rounds_in_order():
    data = _refine_json()
    result = RefineResult.from_json(data)
    assert result.rounds == (RefineRound(0, (3, 1), 0.5), RefineRound(1, (2, 2), 0.75))
    assert result.rounds[result.kept_round].best_satisfied == 0.75
    assert result.to_json() == data


def test_refine_result_refuses_the_former_key_switching_satisfied():
    new = _refine_json()
    old = {("switching_satisfied" if k == "clustered_satisfied" else k): v for k, v in new.items()}
    with pytest.raises(StlsynthError, match=r"field 'clustered_satisfied' is missing"):
        RefineResult.from_json(old)
    with pytest.raises(StlsynthError, match=r"field 'switching_satisfied' is not one of"):
        RefineResult.from_json({**new, "switching_satisfied": 0.5})


def test_solve_summary_counts_satisfied_solutions_but_not_failed_ones():
    n = 5
    optimal = OptimalSet(
        index=np.arange(n),
        x0=np.zeros((n, 4)),
        params=np.zeros((n, 2, 3)),
        X=np.zeros((n, 3, 4)),
        U=np.zeros((n, 2, 2)),
        robustness=np.array([0.5, -0.1, 0.2, 0.3, 0.0]),
        control_cost=np.zeros(n),
        objective=np.zeros(n),
        status=np.array(["ok"] * n),
        failed=np.array([False, False, False, True, False]),
        iterations=np.zeros(n, dtype=int),
        solve_time=np.zeros(n),
        method=np.array(["batched"] * n),
        start=np.array(["zero"] * n),
    )
    summary = SolveSummary.from_optimal(optimal)
    # Satisfied: rows 0 and 2 (row 3 is failed, row 4 has robustness exactly 0).
    assert summary == SolveSummary(n_instances=5, n_satisfied=2, n_failed=1)
    assert summary.satisfied_fraction == 0.4


TINY = {
    "solve": {"n": 16, "solver": "batched", "workers": 1, "batched": {"iterations": 40}},
    "cluster": {"n_landmarks": 10, "mds_dims": 4, "kmax": 3},
    "classify": {"epochs": 3},
    "train": {"n_train": 24, "epochs": 2, "batch_size": 16, "hidden": 8, "workers": 1},
    "refine": {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 2},
    "evaluate": {"n_test": 12, "cases": 3, "simulate_pool": "rounds"},
}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    run_all(config_from_dict(TINY), path)
    return path


@pytest.mark.parametrize(
    "cls", [ClusterResult, ClassifyResult, TrainResult, RefineResult, EvaluateResult]
)
def test_the_summaries_of_a_real_run_parse_into_their_results(tiny_run, cls):
    data = read_json_artifact(tiny_run, cls.artifact)
    result = cls.from_json(data)
    # NaN (a mean over no jointly satisfied instance) compares unequal: compare as JSON text.
    assert json.dumps(result.to_json()) == json.dumps(data)


def test_a_real_run_names_the_clustering_based_policy_clustered(tiny_run):
    evaluation = EvaluateResult.from_json(read_json_artifact(tiny_run, "evaluate.json"))
    assert list(evaluation.metrics) == [
        "single",
        "clustered",
        "clustered_simulate",
        "clustered_refined",
        "clustered_refined_simulate",
    ]
    assert all(set(case.policies) == set(evaluation.metrics) for case in evaluation.cases)


def test_a_refusal_is_one_short_line_whatever_the_bad_value():
    data = _evaluation().to_json()
    data["metrics"] = list(range(10_000))
    with pytest.raises(StlsynthError) as caught:
        EvaluateResult.from_json(data)
    message = str(caught.value)
    assert message.startswith("evaluate.json: field 'metrics' must be an object, got [0, 1, 2")
    assert "\n" not in message and len(message) < 120
