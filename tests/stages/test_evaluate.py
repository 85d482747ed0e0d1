"""The evaluate stage's step-by-step rows: the runtime flown on the exact model gives the
batched rollout's robustness, the backup never ends worse there, process noise is seeded
and shared, and the result reads back and reaches the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

import stlsynth.stages
from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError
from stlsynth.experiment import check_config
from stlsynth.results import EvaluateResult
from stlsynth.rundir import RunDir
from stlsynth.stages import evaluate, report, training_seconds
from stlsynth.stages.keys import stage_key

from .tiny import FULL, copy_folder

FLOWN = {**FULL, "evaluate": {**FULL["evaluate"], "flown": 6, "backup": True}}
NOISE = [0.05, 0.05, 0.02, 0.02, 0.002]


@pytest.fixture(scope="module")
def full(solved, tmp_path_factory):
    path = copy_folder(solved, tmp_path_factory.mktemp("evaluate"))
    stlsynth.stages.run(config_from_dict(FULL), path)
    return path


def test_flown_rows_on_the_exact_model_match_the_batched_evaluation(full, tmp_path):
    copy = copy_folder(full, tmp_path)
    cfg = config_from_dict(FLOWN)
    assert stage_key(cfg, "train") == stage_key(config_from_dict(FULL), "train")
    result = evaluate.run(cfg, copy)
    flown = result.flown
    assert flown is not None and flown.n == 6 and flown.noise_std == ()
    arrays = RunDir(copy).read_npz(RunDir(copy).rollouts, stage_key(cfg, "evaluate"))
    for name in ("single", "clustered", "clustered_refined"):
        assert f"{name}_flown" in flown.metrics
        batched = arrays[f"{name}.robustness"][:6]
        # Step by step and batched round differently: only an instance within rounding of
        # robustness 0 may change sides.
        near = np.mean(np.abs(batched) < 1e-4)
        assert abs(flown.metrics[f"{name}_flown"].accuracy - np.mean(batched > 0)) <= near
    for name in ("clustered", "clustered_refined"):
        plain, guarded = flown.metrics[f"{name}_flown"], flown.metrics[f"{name}_backup"]
        assert guarded.accuracy >= plain.accuracy
        assert flown.switches_per_episode[f"{name}_flown"] == 0.0
        assert flown.worse_with_backup[f"{name}_backup"] == 0  # on the exact model
        assert 0 < flown.median_step_s[f"{name}_backup"] <= flown.worst_step_s[f"{name}_backup"]
    text = json.dumps(result.to_json())  # NaN costs where no instance is satisfied
    assert json.dumps(EvaluateResult.from_json(json.loads(text)).to_json()) == text


def test_the_flown_episodes_keep_the_monitors_intervals_and_the_report_animates_them(
    full, tmp_path
):
    from PIL import Image

    copy = copy_folder(full, tmp_path)
    cfg = config_from_dict(FLOWN)
    result = evaluate.run(cfg, copy)
    rundir = RunDir(copy)
    arrays = rundir.read_npz(rundir.flights, stage_key(cfg, "evaluate"))
    scored = rundir.read_npz(rundir.rollouts, stage_key(cfg, "evaluate"))
    for name in result.flown.metrics:
        bounds, switched = arrays[f"{name}.intervals"], arrays[f"{name}.switched"]
        assert bounds.shape[:2] == (6, arrays[f"{name}.X"].shape[1])
        final = bounds[:, -1]
        # Every interval holds the completed trajectory's robustness; the last is exact.
        assert np.all(bounds[..., 0] <= final[:, :1] + 1e-5)
        assert np.all(bounds[..., 1] >= final[:, 1:] - 1e-5)
        np.testing.assert_allclose(final[:, 0], final[:, 1], rtol=0, atol=1e-5)
        assert switched.sum() / 6 == pytest.approx(result.flown.switches_per_episode[name])
        if name.endswith("_flown"):  # the exact model: the batched rollout's robustness
            batched = scored[f"{name.removesuffix('_flown')}.robustness"][:6]
            np.testing.assert_allclose(final[:, 0], batched, rtol=0, atol=1e-3)
    text = report.run(cfg, copy).read_text()
    assert "(fig_episodes.gif)" in text
    with Image.open(copy / "fig_episodes.gif") as gif:
        assert gif.n_frames == arrays["single_flown.X"].shape[1]


def test_process_noise_is_seeded_reaches_the_report_and_older_results_still_read(full, tmp_path):
    copy = copy_folder(full, tmp_path)
    noisy = {**FLOWN, "evaluate": {**FLOWN["evaluate"], "noise_std": NOISE, "backup": False}}
    cfg = config_from_dict(noisy)
    first = evaluate.run(cfg, copy).flown
    again = evaluate.run(cfg, copy, force=True).flown
    assert first.noise_std == tuple(NOISE)
    same = json.dumps(first.metrics, default=vars) == json.dumps(again.metrics, default=vars)
    assert same  # the same noise, drawn from its seed
    text = report.run(cfg, copy).read_text()
    assert "Step by step, with a monitor and a backup" in text and "process noise" in text
    old = json.loads(RunDir(copy).summary("evaluate").read_text())
    old.pop("flown")
    assert EvaluateResult.from_json(old).flown is None


def test_moving_obstacles_and_the_solver_backup_reach_the_rows_the_npz_and_the_report(
    full, tmp_path
):
    copy = copy_folder(full, tmp_path)
    section = {**FLOWN["evaluate"], "moving_speed": 0.2, "backup_solve_seconds": 0.05}
    cfg = config_from_dict({**FLOWN, "evaluate": section})
    flown = evaluate.run(cfg, copy).flown
    assert flown.moving_speed == 0.2
    for name in ("single", "clustered", "clustered_refined"):
        assert {f"{name}_flown", f"{name}_open_loop", f"{name}_backup"} <= set(flown.metrics)
    arrays = RunDir(copy).read_npz(RunDir(copy).flights, stage_key(cfg, "evaluate"))
    for name in flown.metrics:
        final = arrays[f"{name}.intervals"][:, -1]
        np.testing.assert_allclose(arrays[f"{name}.robustness"], final[:, 0], rtol=0, atol=0)
    text = report.run(cfg, copy).read_text()
    assert "obstacles moving 0.2 per step" in text and "open loop" in text


@pytest.mark.parametrize(
    ("evaluate_section", "message"),
    [
        ({"n_test": 4, "flown": 5}, "evaluate.flown must be <= n_test (4), got 5"),
        ({"noise_std": [0.1, 0.1]}, "evaluate.noise_std must have 0 or 5 entries"),
        ({"noise_std": [0.1, 0.1, 0.1, 0.1, -1]}, "evaluate.noise_std[4] must be >= 0"),
        ({"moving_speed": -1}, "evaluate.moving_speed must be >= 0"),
        ({"moving_start": 0}, "evaluate.moving_start must be >= 1"),
        ({"backup_solve_seconds": -0.1}, "evaluate.backup_solve_seconds must be >= 0"),
    ],
)
def test_bad_flown_settings_are_one_line_naming_the_key(evaluate_section, message):
    with pytest.raises(ConfigError) as info:
        check_config(config_from_dict({"evaluate": evaluate_section}))
    assert str(info.value).startswith(message)


def test_a_stage_run_with_set_records_its_configuration_for_the_next_command(full, tmp_path):
    from stlsynth.cli import main
    from stlsynth.config import load_config

    copy = copy_folder(full, tmp_path)
    assert main(["evaluate", "--run", str(copy), "--set", "evaluate.cases=1"]) == 0
    assert load_config(RunDir(copy).config).evaluate.cases == 1
    assert main(["report", "--run", str(copy)]) == 0  # the same configuration, no --set


def test_the_mode_conditioned_controller_is_evaluated_and_reported_when_trained(full, tmp_path):
    copy = copy_folder(full, tmp_path)
    plain = EvaluateResult.from_json(json.loads(RunDir(copy).summary("evaluate").read_text()))
    assert not {"conditioned", "conditioned_simulate"} & set(plain.metrics)
    cfg = config_from_dict({**FULL, "train": {**FULL["train"], "conditioned": True}})
    stlsynth.stages.run(cfg, copy)  # trains the conditioned controller alone, evaluates again
    result = EvaluateResult.from_json(json.loads(RunDir(copy).summary("evaluate").read_text()))
    assert result.config_hash == stage_key(cfg, "evaluate")
    assert set(result.metrics) == set(plain.metrics) | {"conditioned", "conditioned_simulate"}
    n_modes = plain.simulate_pools["clustered_simulate"]  # one mode per cluster
    assert result.simulate_pools["conditioned_simulate"] == n_modes
    assert set(result.vs_single) >= {"conditioned", "conditioned_simulate"}
    # Simulate-select over the modes keeps each instance's best mode: never below the mode
    # the classifier picks on accuracy.
    picked, best = result.metrics["conditioned"], result.metrics["conditioned_simulate"]
    assert best.accuracy >= picked.accuracy
    for name in ("single", "clustered", "clustered_refined"):  # the same policies, same rows
        assert json.dumps(result.metrics[name], default=vars) == json.dumps(
            plain.metrics[name], default=vars
        )
    arrays = RunDir(copy).read_npz(RunDir(copy).rollouts, stage_key(cfg, "evaluate"))
    assert arrays["conditioned.X"].shape == arrays["single.X"].shape
    text = (copy / "report.md").read_text()
    assert "mode-conditioned RNN" in text and "mode-conditioned RNN, simulate-select" in text
    assert "| conditioned |" in text  # its row of the training table
    train = json.loads((copy / "train.json").read_text())["controllers"]
    classify = json.loads((copy / "classify.json").read_text())["wall_time_s"]
    want = classify + train["conditioned"]["train_time_s"]
    assert training_seconds(RunDir(copy), "conditioned_simulate") == pytest.approx(want)


def test_each_evaluated_policy_s_training_seconds_add_up_its_stages_records(full):
    def seconds(stage):
        return json.loads((full / f"{stage}.json").read_text())

    train, classify, refine = seconds("train"), seconds("classify"), seconds("refine")
    by_name = {n: c["train_time_s"] for n, c in train["controllers"].items()}
    clusters = sum(t for n, t in by_name.items() if n.startswith("cluster-"))
    expected = {
        "single": by_name["single"],
        "clustered": classify["wall_time_s"] + clusters,
        "clustered_refined": classify["wall_time_s"] + clusters + refine["wall_time_s"],
    }
    metrics = EvaluateResult.from_json(seconds("evaluate")).metrics
    assert set(expected) <= set(metrics)
    for name in metrics:
        want = expected[name.removesuffix("_simulate")]
        assert training_seconds(RunDir(full), name) == pytest.approx(want, rel=1e-12)
        assert want > 0
    with pytest.raises(ConfigError, match="no evaluated policy 'bogus'"):
        training_seconds(RunDir(full), "bogus")
