"""The policies of a run folder rebuilt from the checkpoints where the run folder keeps
them: each name, and an unknown name or selection refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlsynth.checkpoints import load_module, save_module
from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import ClassifierSwitch, RNNController, SimulateSelect, SinglePolicy
from stlsynth.options import ClassifierOptions
from stlsynth.rundir import RunDir
from stlsynth.stages import POLICIES, evaluate, load_policy, train
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import round_controllers
from stlsynth.training import fit_classifier

from .tiny import TINY


def _controller(seed):
    torch.manual_seed(seed)
    return RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=3)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Checkpoints of every policy for 2 clusters, refine round 1 retraining cluster 2."""
    rundir = RunDir(tmp_path_factory.mktemp("policies"))
    rng = np.random.default_rng(1)
    x0, params = rng.normal(size=(12, 5)), rng.uniform(0, 5, (12, 2, 3))
    clf, _ = fit_classifier(x0, params, (x0[:, 0] > 0).astype(int), ClassifierOptions(epochs=1))
    for policy in ("clustered", "refined"):
        save_module(rundir.classifier(policy), clf, {"epoch": 1})
    files = [rundir.controller("single"), rundir.controller("refined", 2, round=1)]
    files += [rundir.controller(p, c) for p in ("clustered", "refined") for c in (1, 2)]
    for seed, path in enumerate(files):
        save_module(path, _controller(seed), {"epoch": 1})
    return rundir, files


def _weights(policy):
    return [c.out.weight for c in policy.controllers]


def test_each_policy_is_built_from_the_files_the_run_folder_names(folder):
    rundir, files = folder
    single = load_policy(rundir, "single")
    assert type(single) is SinglePolicy
    assert torch.equal(single.controller.out.weight, _controller(0).out.weight)
    clustered = load_policy(rundir, "clustered")
    refined = load_policy(rundir, "refined", "simulate")
    assert type(clustered) is ClassifierSwitch and type(refined) is SimulateSelect
    for got, seed in zip(_weights(clustered) + _weights(refined), [2, 3, 4, 5]):
        assert torch.equal(got, _controller(seed).out.weight)
    pool = load_policy(rundir, "refined_rounds", "simulate", rounds=1)
    # The train stage's two controllers, then the one round 1 retrained.
    assert len(pool.controllers) == 3
    assert all(torch.equal(w, _controller(s).out.weight) for w, s in zip(_weights(pool), [2, 3, 1]))
    assert round_controllers(rundir, 1) == [files[2], files[3], files[1]]
    assert round_controllers(rundir, 0) == [files[2], files[3]]


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (("best",), {}, r"unknown policy 'best' \(known: single, clustered, refined, refined_"),
        (("switching",), {}, r"unknown policy 'switching' \(known: single, clustered"),
        (("clustered", "random"), {}, "select must be 'classifier' or 'simulate'"),
        (("refined_rounds",), {"rounds": 1}, "has no classifier"),
        (("refined_rounds", "simulate"), {}, "needs rounds >= 0, got None"),
    ],
)
def test_a_policy_that_does_not_exist_is_refused_in_one_line(folder, args, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        load_policy(folder[0], *args, **kwargs)


def test_a_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(StlsynthError, match=r"single\.safetensors.*does not exist"):
        load_policy(tmp_path, "single")
    known = ("single", "clustered", "refined", "refined_rounds", "ensemble", "random")
    assert POLICIES == (*known, "random_refined", "conditioned")


def _classifier(folder):
    return load_module(folder[0].classifier("clustered"))[0]


def test_evaluate_refuses_a_controller_trained_for_another_configuration(folder, tmp_path):
    cfg = config_from_dict(TINY)
    rundir = RunDir(tmp_path / "run")
    rundir.path.mkdir()
    save_module(
        rundir.classifier("clustered"),
        _classifier(folder),
        {"config_hash": stage_key(cfg, "classify")},
    )
    mine = {"config_hash": stage_key(cfg, "train")}
    save_module(rundir.controller("single"), _controller(0), mine)
    save_module(rundir.controller("clustered", 2), _controller(2), mine)
    # A controller of another run (another architecture and configuration) copied in.
    foreign = RNNController(5, 2, (-1.0, -1.0), (1.0, 1.0), hidden=7)
    save_module(rundir.controller("clustered", 1), foreign, {"config_hash": "another run"})
    with pytest.raises(
        StlsynthError,
        match=r"cluster-1\.safetensors was trained for another "
        r"configuration: recompute the train stage or delete the file",
    ):
        evaluate.run(cfg, rundir.path, force=True)


def test_train_refuses_a_classifier_trained_for_another_configuration(folder, tmp_path):
    rundir = RunDir(tmp_path / "run")
    rundir.path.mkdir()
    other = {
        "config_hash": stage_key(config_from_dict({**TINY, "scenario": {"gamma": 0.5}}), "classify")
    }
    save_module(rundir.classifier("clustered"), _classifier(folder), other)
    with pytest.raises(
        StlsynthError,
        match=r"classifier\.safetensors was trained for another "
        r"configuration: recompute the classify stage or delete the file",
    ):
        train.run(config_from_dict(TINY), rundir.path)


@pytest.fixture
def named(folder, tmp_path):
    """The folder's checkpoints, each recording the name its stage trains it under."""
    rundir = RunDir(tmp_path / "named")
    for policy in ("clustered", "refined"):
        save_module(rundir.classifier(policy), load_module(folder[0].classifier(policy))[0], {})
    names = {
        rundir.controller("single"): "single",
        rundir.controller("clustered", 1): "cluster-1",
        rundir.controller("clustered", 2): "cluster-2",
        rundir.controller("refined", 1): "cluster-1",  # kept from the train stage
        rundir.controller("refined", 2): "refine1-cluster-2",
        rundir.controller("refined", 2, round=1): "refine1-cluster-2",
    }
    for seed, (path, name) in enumerate(names.items()):
        save_module(path, _controller(seed), {"epoch": 1, "name": name})
    return rundir


def test_checkpoints_under_the_names_their_stages_give_them_load(named):
    for name in ("single", "clustered", "refined"):
        load_policy(named, name)
    assert len(load_policy(named, "refined_rounds", "simulate", rounds=1).controllers) == 3


@pytest.mark.parametrize(
    ("source", "target", "policy"),
    [
        (("clustered", 1), ("clustered", 2), "clustered"),
        (("clustered", 2), ("clustered", 1), "clustered"),
        (("refined", 2), ("refined", 1), "refined"),
        (("clustered", 1), ("single",), "single"),
        (("single",), ("refined", 2), "refined"),
    ],
)
def test_a_controller_copied_over_another_is_refused_naming_the_file(named, source, target, policy):
    src, dst = named.controller(*source), named.controller(*target)
    dst.write_bytes(src.read_bytes())
    with pytest.raises(StlsynthError) as info:
        load_policy(named, policy)
    message = str(info.value)
    assert message.startswith(str(dst)) and "holds the controller trained as" in message
    assert "\n" not in message


def test_a_round_checkpoint_of_another_round_is_refused(named):
    path = named.controller("refined", 2, round=2)
    path.write_bytes(named.controller("refined", 2, round=1).read_bytes())
    with pytest.raises(StlsynthError, match="trained as 'refine1-cluster-2'"):
        load_policy(named, "refined_rounds", "simulate", rounds=2)
