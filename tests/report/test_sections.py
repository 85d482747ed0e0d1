"""The report in sections: each renderer shows the numbers of the result it is given."""

from __future__ import annotations

from stlsynth.config import config_from_dict
from stlsynth.evaluate import Metrics
from stlsynth.report import (
    render_cases,
    render_classifier,
    render_clustering,
    render_configuration,
    render_per_cluster,
    render_proven_infeasible,
    render_refinement,
    render_split,
    render_table_v,
    render_training,
    render_vs_single,
    rounds_pool,
    table_metrics,
)
from stlsynth.results import (
    Case,
    CaseCosts,
    ClassifyResult,
    ClusterMetrics,
    ClusterResult,
    ControllerTraining,
    EvaluateResult,
    ProvenInfeasible,
    RefineResult,
    RefineRound,
    SolveSummary,
    TrainResult,
)
from stlsynth.scenarios import build_scenario

from .run_folder import RUN


def _table_rows(markdown: str) -> list[list[str]]:
    """The cells of every row of the markdown tables in ``markdown`` (separators left out)."""
    return [
        [cell.strip() for cell in line.strip().strip("|").split("|")]
        for line in markdown.splitlines()
        if line.startswith("|") and not line.startswith("|---")
    ]


def _metrics(accuracy: float, low: float, high: float, **changes) -> Metrics:
    base = dict(
        n=20,
        mean_robustness=-0.5,
        mean_control_cost=40.0,
        mean_total=0.9,
        mean_distance_cost=250.0,
        n_jointly_satisfied=3,
    )
    return Metrics(
        accuracy=accuracy, accuracy_ci_low=low, accuracy_ci_high=high, **{**base, **changes}
    )


def _evaluation(**changes) -> EvaluateResult:
    single = _metrics(0.25, 0.112, 0.469, mean_robustness=-1.25, mean_control_cost=52.5)
    clustered = _metrics(0.6, 0.387, 0.781, mean_total=0.125, mean_distance_cost=199.94)
    fields = dict(
        config_hash="k",
        n_test=20,
        gamma=0.01,
        proven_infeasible=ProvenInfeasible(0, 1.0, {"single": 0.25, "clustered": 0.6}),
        simulate_pools={"clustered_refined_simulate": 9},
        simulate_pool="rounds",
        metrics={"single": single, "clustered": clustered},
        vs_single={
            "clustered": {
                "single": _metrics(0.25, 0.1, 0.5, mean_control_cost=33.333, mean_total=-0.4),
                "clustered": _metrics(0.6, 0.4, 0.8, mean_control_cost=31.0, mean_total=-0.75),
            }
        },
        cases=(
            Case(
                1,
                2,
                {
                    "single": CaseCosts(-0.5, 41.3, 0.91, 230.0),
                    "clustered": CaseCosts(0.25, 30.0, 0.05, 201.5),
                },
            ),
        ),
        per_cluster={
            "1": {
                "single": ClusterMetrics(12, 0.25, -1.5),
                "clustered": ClusterMetrics(12, 0.5, 0.125),
            },
            "2": {
                "single": ClusterMetrics(8, 0.375, -0.75),
                "clustered": ClusterMetrics(8, 0.75, 0.3),
            },
        },
    )
    return EvaluateResult(**{**fields, **changes})


def test_table_v_shows_each_policys_accuracy_and_interval_in_its_column():
    rows = _table_rows(render_table_v(_evaluation()))
    assert rows[0] == ["metric", "single RNN", "clustering-based RNN"]
    by_metric = {row[0]: row[1:] for row in rows[1:]}
    assert by_metric["accuracy (95% CI)"] == ["0.250 [0.112, 0.469]", "0.600 [0.387, 0.781]"]
    assert by_metric["mean robustness"] == ["-1.250", "-0.500"]
    assert by_metric["mean control loss"] == ["52.50", "40.00"]
    assert by_metric["mean total loss"] == ["0.900", "0.125"]
    assert by_metric["mean distance cost"] == ["250.0", "199.9"]
    assert "averaged over the 3 test\ninstances that every policy satisfies" in render_table_v(
        _evaluation()
    )


def test_table_metrics_prints_nan_for_a_mean_over_no_instance():
    metrics = {"single": _metrics(0.0, 0.0, 0.161, mean_control_cost=float("nan"))}
    assert _table_rows(table_metrics(metrics))[3] == ["mean control loss", "nan"]


def test_table_v_leaves_out_the_distance_cost_of_a_scenario_without_one():
    nan = float("nan")
    metrics = {
        "single": _metrics(0.5, 0.3, 0.7, mean_distance_cost=nan),
        "clustered": _metrics(0.6, 0.4, 0.8, mean_distance_cost=nan),
    }
    labels = [row[0] for row in _table_rows(table_metrics(metrics))[1:]]
    assert labels == [
        "accuracy (95% CI)",
        "mean robustness",
        "mean control loss",
        "mean total loss",
    ]
    # One policy with a number keeps the row, the other's NaN shown as such.
    metrics["clustered"] = _metrics(0.6, 0.4, 0.8, mean_distance_cost=12.0)
    assert _table_rows(table_metrics(metrics))[-1] == ["mean distance cost", "nan", "12.0"]


def test_cases_leave_out_the_distance_cost_of_a_scenario_without_one():
    nan = float("nan")
    case = Case(3, 1, {"single": CaseCosts(0.5, 4.5, -0.45, nan)})
    rows = _table_rows(render_cases(_evaluation(cases=(case,))))
    assert rows == [
        ["case", "cluster", "single RNN: rho / control / total"],
        ["3", "1", "0.500 / 4.5 / -0.450"],
    ]


def test_vs_single_shows_both_policies_over_the_instances_both_satisfy():
    text = render_vs_single(_evaluation())
    assert _table_rows(text)[1] == ["clustering-based RNN", "3", "33.33 / 31.00", "-0.400 / -0.750"]
    assert "](fig_trajectories.png)" in text


def test_proven_infeasible_gives_the_bound_and_the_accuracy_among_the_rest():
    proof = ProvenInfeasible(5, 0.75, {"single": 1 / 3, "clustered": 0.8})
    text = " ".join(render_proven_infeasible(_evaluation(proven_infeasible=proof)).split())
    assert text.startswith("5 of the 20 test instances are proven infeasible")
    assert "no policy can exceed an accuracy of 0.750" in text
    assert "accuracy among the other 15: single RNN 0.333, clustering-based RNN 0.800." in text


def test_proven_infeasible_says_when_none_is_and_nothing_without_a_proof():
    text = render_proven_infeasible(_evaluation())
    assert text == "None of the 20 test instances is proven infeasible.\n\n"
    assert render_proven_infeasible(_evaluation(proven_infeasible=None)) == ""


def test_cases_show_every_policys_costs_per_case():
    rows = _table_rows(render_cases(_evaluation()))
    assert rows[0][:3] == ["case", "cluster", "single RNN: rho / control / total / distance"]
    assert rows[1] == ["1", "2", "-0.500 / 41.3 / 0.910 / 230.0", "0.250 / 30.0 / 0.050 / 201.5"]
    assert render_cases(_evaluation(cases=())).endswith("(no cases)\n\n")


def test_per_cluster_shows_each_clusters_instances_and_each_policys_accuracy():
    rows = _table_rows(render_per_cluster(_evaluation()))
    assert rows[0][:3] == ["cluster", "test instances", "single RNN: accuracy / robustness"]
    assert rows[1:] == [
        ["1", "12", "0.250 / -1.500", "0.500 / 0.125"],
        ["2", "8", "0.375 / -0.750", "0.750 / 0.300"],
    ]


def _refine(**changes) -> RefineResult:
    fields = dict(
        config_hash="k",
        rounds=(
            RefineRound(0, (30, 2), 0.125),
            RefineRound(1, (20, 12), 0.4),
            RefineRound(2, (25, 7), 0.3),
        ),
        kept_round=1,
        label="robustness",
        final_label_counts=(19, 13),
        n_instances=32,
        classifier_val_accuracy=0.625,
        classifier_train_accuracy=0.875,
        clustered_satisfied=0.41,
        controllers_train_time_s=12.4,
        classifier_train_time_s=2.6,
        wall_time_s=20.0,
    )
    return RefineResult(**{**fields, **changes})


def test_refinement_shows_every_round_the_kept_one_and_the_refined_classifier():
    config = config_from_dict(RUN).refine
    text = render_refinement(_refine(), config)
    assert _table_rows(text)[1:] == [
        ["0", "30, 2", "0.125"],
        ["1", "20, 12", "0.400"],
        ["2", "25, 7", "0.300"],
    ]
    flat = " ".join(text.split())
    assert "keeps the controllers after round 1" in flat
    assert "(the most robust controller: 19, 13 instances per controller)" in flat
    assert "held out 0.625, training 0.875; its choice satisfies 0.410 of" in flat
    assert "Training time: 12 s for the controllers of all rounds, 3 s for the classifier" in flat
    assert "(2 epochs per round)" in flat and "picks from every" not in flat


def test_refinement_says_what_the_refined_simulate_select_policy_picks_from():
    config = config_from_dict(RUN).refine
    pool = rounds_pool(_evaluation())
    assert pool == 9
    text = " ".join(render_refinement(_refine(label="objective"), config, pool).split())
    assert "picks from every controller the stage went through (9:" in text
    assert "lowest objective -robustness + gamma x control: 19, 13" in text
    assert rounds_pool(_evaluation(simulate_pool="kept")) is None


def test_training_lists_clusters_in_order_then_the_single_and_the_clustered_total():
    row = dict(epochs=30, final_satisfied=0.5, final_robustness=0.1)
    train = TrainResult(
        config_hash="k",
        controllers={
            "single": ControllerTraining(
                100, train_time_s=9.0, fine_tuned_from_single=False, **row
            ),
            "cluster-10": ControllerTraining(
                5, train_time_s=0.5, fine_tuned_from_single=True, **row
            ),
            "cluster-2": ControllerTraining(
                40, train_time_s=2.2, fine_tuned_from_single=True, compiled=True, **row
            ),
        },
        cluster_sizes=(55, 40, 5),
    )
    classify = ClassifyResult("k", 3, 80, 0.2, 0.9, 0.95, 100, 4.04)
    text = render_training(train, classify, n_train=100)
    assert "Controllers trained on: cpu, cpu (compiled rollouts)." in text
    rows = _table_rows(text)
    assert rows[1:] == [
        ["classifier", "80", "100", "4.0"],
        ["cluster-2 (fine-tuned from single)", "40", "30", "2.2"],
        ["cluster-10 (fine-tuned from single)", "5", "30", "0.5"],
        ["single", "100", "30", "9.0"],
        ["all clustered controllers", "100", "", "2.7"],
    ]


def test_clusters_classifier_and_split_show_their_numbers():
    clusters = ClusterResult(
        "k", 3, (9, 5, 2), "mic", "spherical", "landmark_mds", 4, 16, 1, (1, 3)
    )
    assert "3 clusters, sizes 9, 5, 2." in render_clustering(clusters)
    classify = ClassifyResult("k", 3, 16, 0.2, 0.81, 0.94, 40, 1.0)
    assert " ".join(render_classifier(classify).split()) == (
        "Classifier accuracy: held out 0.810, training 0.940."
    )
    train = TrainResult("k", {}, (30, 0, 2))
    assert "Training instances per cluster (Algorithm 3): 30, 0, 2." in render_split(train)


def test_configuration_shows_the_scenario_the_solutions_and_the_options():
    config = config_from_dict(RUN)
    scenario = build_scenario(config.scenario)
    text = " ".join(render_configuration(config, scenario, SolveSummary(40, 30, 2)).split())
    assert "scenario `reach_via_transit`, horizon T = 25, gamma = 0.01" in text
    assert "40 instances solved with `batched`, 75.0% satisfied" in text
    assert "clustering: `mic` on `landmark_mds` features" in text
    assert "N_train = 64, 15 epochs, batch 16, lr 0.01, LSTM of 8" in text
    assert "N_test = 40 instances" in text
