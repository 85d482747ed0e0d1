"""The experiment over several training seeds (``stlsynth.stages.run_seeds``): the seed
folders share the solve shards, the clusters and the test set, and train from other seeds;
``seeds.json`` holds what each folder's evaluation says; a second run trains nothing."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from safetensors.torch import load_file

from stlsynth.config import config_from_dict, load_config
from stlsynth.report import table_seeds
from stlsynth.results import SeedsResult
from stlsynth.rundir import RunDir
from stlsynth.stages import run_seeds
from stlsynth.stages.keys import stage_key
from stlsynth.stages.seeds import SEED_STRIDE, SHARED, seeded

from .tiny import FULL, STLSYNTH, copy_folder


@given(st.integers(1, 50))
def test_a_repetition_moves_the_training_seeds_and_no_other_key(seed):
    config = config_from_dict(FULL)
    again = seeded(config, seed)
    step = SEED_STRIDE * (seed - 1)
    assert again.train.seed == config.train.seed + step
    assert again.classify.seed == config.classify.seed + step
    back = dataclasses.replace(
        again,
        classify=config.classify,
        train=dataclasses.replace(again.train, controller=config.train.controller),
    )
    assert back == config
    for stage in SHARED:
        assert stage_key(again, stage) == stage_key(config, stage)
    if seed > 1:
        assert stage_key(again, "classify") != stage_key(config, "classify")


def test_a_repetition_below_one_is_refused():
    with pytest.raises(ValueError, match="seed must be an integer >= 1"):
        seeded(config_from_dict(FULL), 0)
    with pytest.raises(ValueError, match="seeds must be an integer >= 1"):
        run_seeds(config_from_dict(FULL), "unused", 0)


@pytest.fixture(scope="module")
def repeated(solved, tmp_path_factory):
    """A copy of ``solved`` with FULL run over two seeds."""
    path = copy_folder(solved, tmp_path_factory.mktemp("seeds"))
    return path, run_seeds(config_from_dict(FULL), path, 2)


def test_the_seed_folders_share_the_optimal_set_clusters_and_test_set(repeated):
    path, _ = repeated
    first, second = RunDir(path), RunDir(RunDir(path).seed_folder(2))
    for name in ("optimal.npz", "clusters.npz"):
        a, b = first.read_npz(name), second.read_npz(name)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    tests = first.read_npz(first.rollouts), second.read_npz(second.rollouts)
    assert np.array_equal(tests[0]["x0"], tests[1]["x0"])
    assert load_config(second.config) == seeded(config_from_dict(FULL), 2)


def test_the_seed_folders_train_from_other_seeds(repeated):
    path, _ = repeated
    first, second = RunDir(path), RunDir(RunDir(path).seed_folder(2))
    a = load_file(str(first.controller("single")))
    b = load_file(str(second.controller("single")))
    assert a.keys() == b.keys() and not all(torch_equal(a[k], b[k]) for k in a)


def torch_equal(x, y):
    return x.shape == y.shape and bool((x == y).all())


def test_seeds_json_holds_each_folders_evaluation(repeated):
    path, result = repeated
    rundir = RunDir(path)
    assert SeedsResult.from_json(rundir.read_json(rundir.seeds)) == result
    assert result.folders == (".", "seeds/seed-2")
    config = config_from_dict(FULL)
    assert result.train_seeds == (config.train.seed, config.train.seed + SEED_STRIDE)
    for i, folder in enumerate(result.folders):
        evaluation = json.loads((path / folder / "evaluate.json").read_text())
        assert set(result.accuracy) == set(evaluation["metrics"])
        for name, metrics in evaluation["metrics"].items():
            assert result.accuracy[name][i] == metrics["accuracy"]
            assert result.mean_robustness[name][i] == metrics["mean_robustness"]
    table = rundir.seeds_table.read_text()
    assert table == table_seeds(result)
    acc = result.accuracy["single"]
    row = next(line for line in table.splitlines() if line.startswith("| single RNN |"))
    assert f"| {(acc[0] + acc[1]) / 2:.3f} | [{min(acc):.3f}, {max(acc):.3f}] |" in row


def test_a_second_run_over_the_seeds_trains_nothing(repeated, tmp_path):
    path, result = repeated
    copy = copy_folder(path, tmp_path)
    model = RunDir(RunDir(copy).seed_folder(2)).controller("single")
    stamp = model.stat().st_mtime_ns
    assert run_seeds(config_from_dict(FULL), copy, 2) == result
    assert model.stat().st_mtime_ns == stamp


def test_cli_refuses_a_seed_count_below_one_in_one_line(tmp_path):
    proc = subprocess.run(
        [*STLSYNTH, "run", "--out", str(tmp_path / "r"), "--seeds", "0"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        .splitlines()[-1]
        .endswith("argument --seeds: must be an integer >= 1, got '0'")
    )
    assert not (tmp_path / "r").exists()
