"""The train stage: a controller per cluster and the single one, skipping what is done,
fine-tuning from the single controller, the same weights in worker processes as in one,
progress bars that follow the epochs, the CLI."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import subprocess

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from stlsynth.checkpoints import load_module
from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.experiment import check_config
from stlsynth.io import atomic_write_bytes
from stlsynth.results import TrainResult
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages import classify, cluster, load_policy, train, training
from stlsynth.stages.common import cluster_demonstrations
from stlsynth.stages.keys import stage_key
from stlsynth.stages.training import ControllerJob, ShippedJob, train_controller, train_shipped
from stlsynth.stl import Exact, robustness
from stlsynth.training import best_epoch_path
from stlsynth.training import controller as controller_module

from .tiny import STLSYNTH, TINY, copy_folder


@pytest.fixture(scope="module")
def run(solved, tmp_path_factory):
    """A folder of TINY with the cluster and classify stages done."""
    path = copy_folder(solved, tmp_path_factory.mktemp("train"))
    cluster.run(config_from_dict(TINY), path)
    classify.run(config_from_dict(TINY), path)
    return path


def test_train_stage_trains_every_controller_and_skips_when_done(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    cfg = config_from_dict(TINY)
    n_clusters = cluster.run(cfg, copy).n_clusters
    trained = train.run(cfg, copy)
    rundir = RunDir(copy)
    assert isinstance(trained, TrainResult)
    assert sum(trained.cluster_sizes) == 24
    names = {f"cluster-{c + 1}" for c in range(n_clusters)} | {"single"}
    assert set(trained.controllers) == names
    assert rundir.controller("single").is_file()
    for c in range(1, n_clusters + 1):
        assert rundir.controller("clustered", c).is_file()
    for name in names:
        assert len(rundir.log(name).read_text().splitlines()) == 2
    assert trained.controllers["single"].n_instances == 24
    assert json.loads(rundir.summary("train").read_text()) == trained.to_json()
    # Done stages are skipped; policies rebuild from the run folder.
    stamp = rundir.controller("single").stat().st_mtime_ns
    assert train.run(cfg, copy).controllers == trained.controllers
    assert rundir.controller("single").stat().st_mtime_ns == stamp
    policy = load_policy(copy, "clustered")
    assert len(policy.controllers) == n_clusters


def test_cli_classify_and_train(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    for cmd in (["cluster"], ["classify"], ["train", "--controllers", "single"]):
        proc = subprocess.run([*STLSYNTH, *cmd, "--run", str(copy)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
    assert "single: 24 instances, 2 epochs" in proc.stdout
    assert list(json.loads(RunDir(copy).summary("train").read_text())["controllers"]) == ["single"]


def test_train_stage_can_fine_tune_clusters_from_the_single_controller(run, tmp_path):
    cfg = config_from_dict(
        {**TINY, "train": {**TINY["train"], "init_from_single": True, "finetune_epochs": 1}}
    )
    copy = copy_folder(run, tmp_path)
    cluster.run(cfg, copy)
    classify.run(cfg, copy)
    rows = train.run(cfg, copy, controllers="clustered").controllers
    assert rows["single"].epochs == 2 and not rows["single"].fine_tuned_from_single
    tuned = [r for k, r in rows.items() if k != "single"]
    assert tuned and all(r.epochs == 1 and r.fine_tuned_from_single for r in tuned)


class _Bars:
    """A progress factory that records every bar's updates and whether it was closed."""

    def __init__(self):
        self.updates, self.closed = {}, set()

    def __call__(self, name, unit):
        assert unit == "epoch"
        self.updates[name] = []
        bars = self

        class Bar:
            def update(self, done, total, **info):
                bars.updates[name].append((done, total))

            def close(self):
                bars.closed.add(name)

        return Bar()


def _train_with(run, tmp_path, name, progress=None, **train_keys):
    """The models folder of TINY trained with ``train_keys`` in a copy of ``run``."""
    cfg = config_from_dict({**TINY, "train": {**TINY["train"], **train_keys}})
    copy = copy_folder(run, tmp_path, name, without=("models", "train.json"))
    cluster.run(cfg, copy)
    classify.run(cfg, copy)
    train.run(cfg, copy, progress=progress)
    return copy / "models"


def _assert_same_weights(a_folder, b_folder, at_least=3):
    names = sorted(p.name for p in a_folder.glob("*.safetensors"))
    assert names == sorted(p.name for p in b_folder.glob("*.safetensors"))
    assert len(names) >= at_least
    for name in names:
        a, b = load_file(str(a_folder / name)), load_file(str(b_folder / name))
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def test_parallel_training_gives_the_same_weights_as_serial(run, tmp_path):
    paths, bars = {}, {}
    for workers in (1, 2):
        bars[workers] = _Bars()
        paths[workers] = _train_with(run, tmp_path, f"w{workers}", bars[workers], workers=workers)
    _assert_same_weights(paths[1], paths[2])
    # One bar per controller trained, in either mode, closed, ending at the last epoch.
    trained = {p.stem for p in paths[1].glob("*.safetensors")} - {"classifier"}
    for recorded in bars.values():
        assert set(recorded.updates) == recorded.closed == trained
        assert all(u[-1] == (2, 2) for u in recorded.updates.values())
    # In one process the bars move epoch by epoch.
    assert all(u[:2] == [(1, 2), (2, 2)] for u in bars[1].updates.values())


def test_ray_training_gives_the_same_weights_as_serial(run, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    tuned = {"init_from_single": True, "finetune_epochs": 1}  # ships a checkpoint to tune
    serial = _train_with(run, tmp_path, "serial", workers=1, **tuned)
    on_ray = {}
    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        on_ray["seen"] = _train_with(run, tmp_path, "ray", executor="ray", workers=2, **tuned)
        # Tasks that do not see the run folder (another machine's) return their checkpoints.
        nowhere = tmp_path / "nowhere" / training.MARKER

        @contextlib.contextmanager
        def unseen(rundir):
            yield nowhere, "token"

        written = []

        def write_back(path, data):
            written.append(path.name)
            atomic_write_bytes(path, data)

        monkeypatch.setattr(training, "_marker", unseen)
        monkeypatch.setattr(training, "atomic_write_bytes", write_back)
        on_ray["unseen"] = _train_with(run, tmp_path, "away", executor="ray", workers=2, **tuned)
    finally:
        ray.shutdown()
    for models in on_ray.values():
        _assert_same_weights(serial, models)
        assert not (models.parent / training.MARKER).exists()  # the marker is gone
    assert not nowhere.parent.exists()
    trained = {p.name for p in serial.glob("*.safetensors")} - {"classifier.safetensors"}
    assert sorted(written) == sorted(trained)  # each written here once, from its task


def test_no_controller_to_train_contacts_no_ray_cluster(tmp_path):
    cfg = config_from_dict(
        {**TINY, "train": {**TINY["train"], "executor": "ray", "ray_address": "127.0.0.1:1"}}
    )
    assert list(training.train_controllers(RunDir(tmp_path / "r"), [], cfg.train)) == []
    assert not (tmp_path / "r").exists()


def _job(run, tmp_path, name):
    cfg = config_from_dict(TINY)
    inst = build_scenario(cfg.scenario).instances(cfg.train.seed, "train", range(cfg.train.n_train))
    checkpoint = tmp_path / name / "single.safetensors"
    checkpoint.parent.mkdir()
    options = cfg.train.controller
    return ControllerJob("single", cfg.scenario, inst.x0, inst.params, options, checkpoint, "k")


def test_a_shipped_controller_that_cannot_see_the_run_folder_returns_its_checkpoint(run, tmp_path):
    here = _job(run, tmp_path, "here")
    row, log = train_controller(here)
    unseen = (tmp_path / "nowhere" / ".shared-0", "token")  # a folder the task cannot see
    away = _job(run, tmp_path, "away")
    row_away, log_away, weights = train_shipped(ShippedJob.of(away, unseen))
    assert not away.checkpoint.exists() and weights is not None
    away.checkpoint.write_bytes(weights)
    _assert_same_weights(here.checkpoint.parent, away.checkpoint.parent, at_least=1)
    assert _untimed(row_away) == _untimed(row) and _epochs(log_away) == _epochs(log)
    # A shipped checkpoint is resumed from: the finished one trains no further epoch.
    again = train_shipped(ShippedJob.of(away, unseen))
    assert again[0].epochs == 2 and again[1] == log_away and again[2] == weights


def _untimed(row):
    return dataclasses.replace(row, train_time_s=0.0)


def _epochs(log):
    """An epoch log's JSON lines without their wall times."""
    epochs = [json.loads(line) for line in log.splitlines()]
    return [{k: v for k, v in e.items() if k != "wall_time"} for e in epochs]


class _Stop(Exception):
    pass


@dataclasses.dataclass
class _StopAfter:
    """A progress bar that stops the training after epoch ``epoch``."""

    epoch: int

    def update(self, epoch, epochs, **info):
        if epoch == self.epoch:
            raise _Stop


def test_a_shipped_controller_resumes_its_best_epoch_from_the_shipped_file(
    run, tmp_path, monkeypatch
):
    """Stopped after epoch 2 of 3, its first epoch the best: a task that cannot see the run
    folder ends, from the shipped checkpoint and best epoch's file, as the training resumed
    in place does."""
    rates = iter([1.0, 0.5, 1.0, 0.5, 0.5, 0.5])  # the scores of here, away, then each resumed

    def scored(spec, X, semantics=None):
        if isinstance(semantics, Exact):
            return torch.where(torch.arange(len(X)) < next(rates) * len(X), 0.5, -0.5)
        return robustness(spec, X, semantics)

    monkeypatch.setattr(controller_module, "robustness", scored)
    jobs = [_job(run, tmp_path, name) for name in ("here", "away")]
    options = dataclasses.replace(jobs[0].options, epochs=3, keep_epoch="best")
    jobs = [dataclasses.replace(job, options=options) for job in jobs]
    for job in jobs:
        with pytest.raises(_Stop):
            train_controller(job, _StopAfter(2))
        assert best_epoch_path(job.checkpoint).is_file()
    row, _ = train_controller(jobs[0])
    unseen = (tmp_path / "nowhere" / ".shared-0", "token")
    row_away, _, weights = train_shipped(ShippedJob.of(jobs[1], unseen))
    jobs[1].checkpoint.write_bytes(weights)
    _assert_same_weights(jobs[0].checkpoint.parent, jobs[1].checkpoint.parent, at_least=1)
    assert row.final_satisfied == row_away.final_satisfied == 1.0


def test_a_shipped_controller_that_sees_the_run_folder_trains_in_place(run, tmp_path):
    marker = tmp_path / ".shared-1"
    marker.write_text("token")
    job = _job(run, tmp_path, "seen")
    row, _, weights = train_shipped(ShippedJob.of(job, (marker, "token")))
    assert weights is None and job.checkpoint.is_file() and row.epochs == 2


def test_an_unreachable_ray_address_is_one_line_and_exit_2_leaving_the_folder_as_it_was(
    run, tmp_path
):
    pytest.importorskip("ray")
    copy = copy_folder(run, tmp_path)
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    keys = ["train.executor=ray", f"train.ray_address=127.0.0.1:{port}"]
    sets = [a for k in keys for a in ("--set", k)]
    proc = subprocess.run(
        [*STLSYNTH, "train", "--run", str(copy), *sets], capture_output=True, text=True
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "train.ray_address = '127.0.0.1:" in lines[0], proc.stderr
    assert "no Ray cluster can be reached" in lines[0]
    after = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert after == before


def test_compiling_without_a_cpp_compiler_is_one_line_and_exit_2_leaving_the_folder_as_it_was(
    run, tmp_path
):
    copy = copy_folder(run, tmp_path)
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    env = os.environ | {"CXX": str(tmp_path / "no-such-compiler")}
    proc = subprocess.run(
        [*STLSYNTH, "train", "--run", str(copy), "--set", "train.compile=true"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "train.compile: is true, but" in lines[0], proc.stderr
    assert "C++ compiler" in lines[0] and "no-such-compiler' (the CXX" in lines[0]
    after = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert after == before


def test_train_stage_refuses_an_unknown_set_of_controllers_with_a_value_error(run):
    with pytest.raises(ValueError, match="controllers must be one of all, clustered, single"):
        train.run(config_from_dict(TINY), run, controllers="some")


def test_train_stage_without_a_classifier_says_to_run_the_classify_stage(solved, tmp_path):
    copy = copy_folder(solved, tmp_path)
    with pytest.raises(StlsynthError, match=r"classifier\.safetensors does not exist: run the "):
        train.run(config_from_dict(TINY), copy)


LINEAR_FEEDBACK = '''
import torch
from torch import nn

from stlsynth.models import Controller, Normalizer


class LinearFeedback(Controller):
    """u = bounded affine function of the normalised state (no memory, no environment)."""

    def __init__(self, n_x, n_u, u_min, u_max):
        super().__init__()
        self.n_x, self.n_u = n_x, n_u
        self.register_buffer("u_min", torch.as_tensor(u_min, dtype=torch.float32))
        self.register_buffer("u_max", torch.as_tensor(u_max, dtype=torch.float32))
        self.norm = Normalizer(n_x)
        self.gain = nn.Linear(n_x, n_u)

    @classmethod
    def for_system(cls, system, options, environment):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            return cls(system.n_x, system.n_u, system.u_min, system.u_max)

    def fit_normalization(self, x0, params):
        self.norm.fit(x0)

    def initial_state(self, x0, params):
        return ()

    def step(self, x, params, state):
        lo, hi = self.u_min.to(x), self.u_max.to(x)
        return (hi - lo) / 2 * torch.tanh(self.gain(self.norm(x))) + (hi + lo) / 2, ()

    def architecture(self):
        return {"kind": self.kind, "n_x": self.n_x, "n_u": self.n_u,
                "u_min": self.u_min.tolist(), "u_max": self.u_max.tolist()}
'''


def test_a_configuration_trains_a_controller_class_of_its_own_by_module_path(
    run, tmp_path, monkeypatch
):
    (tmp_path / "user_controllers_for_train.py").write_text(LINEAR_FEEDBACK)
    monkeypatch.syspath_prepend(str(tmp_path))
    own = {**TINY, "train": {**TINY["train"]}}
    own["train"]["controller_class"] = "user_controllers_for_train:LinearFeedback"
    cfg, default = config_from_dict(own), config_from_dict(TINY)
    assert stage_key(cfg, "cluster") == stage_key(default, "cluster")
    assert stage_key(cfg, "train") != stage_key(default, "train")
    named = {**TINY, "train": {**TINY["train"], "controller_class": "RNNController"}}
    assert stage_key(config_from_dict(named), "train") == stage_key(default, "train")
    copy = copy_folder(run, tmp_path)
    train.run(cfg, copy, controllers="single")
    model = load_module(RunDir(copy).controller("single"))[0]
    assert type(model).__name__ == "LinearFeedback" and model.kind == "LinearFeedback"
    assert isinstance(load_policy(copy, "single").controller, type(model))


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("NoSuchController", "train.controller_class: unknown controller 'NoSuchController'"),
        ("DeepSetsClassifier", "train.controller_class: 'DeepSetsClassifier' is not a Cont"),
        ("no_such_module_xyz:C", "train.controller_class: cannot import module 'no_such_mod"),
        ("stlsynth.models:Nothing", "train.controller_class: module 'stlsynth.models' has no"),
        ("stlsynth.models:Controller", "train.controller_class: 'stlsynth.models:Controller' is"),
    ],
)
def test_an_unknown_controller_class_is_one_line_naming_the_key(name, message):
    with pytest.raises(ConfigError) as info:
        check_config(config_from_dict({"train": {"controller_class": name}}))
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def _imitating(**imitation):
    return config_from_dict({**TINY, "train": {**TINY["train"], "imitation": imitation}})


def test_controllers_imitate_their_clusters_optimal_trajectories(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    optimal, labels = classify.labelled_optimal(config_from_dict(TINY), RunDir(copy))
    if not all(optimal.satisfied[labels == c].any() for c in range(labels.max() + 1)):
        pytest.skip("a cluster of the tiny optimal set holds no satisfied trajectory")
    cfg = _imitating(weight=1.0, anneal_epochs=1, pretrain_passes=2)
    trained = train.run(cfg, copy)
    assert trained.controllers["single"].epochs == 2
    plain = copy_folder(run, tmp_path, "plain")
    train.run(config_from_dict(TINY), plain, controllers="single")
    a = load_module(RunDir(copy).controller("single"))[0].state_dict()
    b = load_module(RunDir(plain).controller("single"))[0].state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the imitation changed the training


def test_imitation_without_satisfied_optimal_trajectories_is_one_line_and_exit_2(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    rundir, cfg = RunDir(copy), config_from_dict(TINY)
    arrays = rundir.read_npz(rundir.optimal)
    arrays["robustness"] = -1.0 - np.abs(arrays["robustness"])  # a set that satisfies nothing
    rundir.write_npz(rundir.optimal, arrays, stage_key(cfg, "solve"))
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    proc = subprocess.run(
        [*STLSYNTH, "train", "--run", str(copy), "--set", "train.imitation.weight=1"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "train.imitation: cluster-1 has no optimal trajectory" in lines[0]
    after = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert after == before


def _conditioned(**train_keys):
    train_section = {**TINY["train"], "conditioned": True, **train_keys}
    return config_from_dict({**TINY, "train": train_section})


def test_train_conditioned_adds_one_mode_conditioned_controller_and_keeps_the_others(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    plain, cfg = config_from_dict(TINY), _conditioned()
    # The switch enters the keys from the evaluate stage on: the paper's controllers stay.
    for stage in ("classify", "train", "refine", "ablation"):
        assert stage_key(cfg, stage) == stage_key(plain, stage)
    assert stage_key(cfg, "evaluate") != stage_key(plain, "evaluate")
    first = train.run(plain, copy)
    rundir = RunDir(copy)
    assert "conditioned" not in first.controllers and not rundir.controller("conditioned").exists()
    stamps = {p: p.stat().st_mtime_ns for p in (copy / "models").glob("*.safetensors")}
    trained = train.run(cfg, copy)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing else retrained
    row = trained.controllers["conditioned"]
    assert row.n_instances == 24 and row.epochs == 2 and not row.fine_tuned_from_single
    assert set(trained.controllers) == set(first.controllers) | {"conditioned"}
    model, meta, _ = load_module(rundir.controller("conditioned"))
    assert type(model).__name__ == "ModeConditionedController"
    assert meta["config_hash"] == stage_key(cfg, "train") and meta["name"] == "conditioned"
    classifier = load_module(rundir.classifier("clustered"))[0]
    assert model.n_modes == classifier.n_classes and model.forced_mode is None
    held, trained_classifier = model.classifier.state_dict(), classifier.state_dict()
    assert held.keys() == trained_classifier.keys()
    assert all(torch.equal(held[k], trained_classifier[k]) for k in held)
    alone = load_policy(copy, "conditioned")
    assert alone.controller.architecture() == model.architecture()
    modes = load_policy(copy, "conditioned", "simulate")
    assert [c.forced_mode for c in modes.controllers] == list(range(model.n_modes))


def test_train_conditioned_without_a_classifier_says_to_run_the_classify_stage(solved, tmp_path):
    copy = copy_folder(solved, tmp_path)
    with pytest.raises(
        StlsynthError, match=r"classifier\.safetensors does not exist: run the "
    ) as info:
        train.run(_conditioned(), copy)
    assert "\n" not in str(info.value)
    with pytest.raises(StlsynthError) as info:
        load_policy(copy, "conditioned")
    message = str(info.value)
    assert (
        message.endswith(
            "conditioned.safetensors does not exist: run the train stage with "
            "train.conditioned = true"
        )
        and "\n" not in message
    )


def test_the_conditioned_controller_imitates_every_satisfied_optimal_trajectory(run, tmp_path):
    copy = copy_folder(run, tmp_path)
    rundir = RunDir(copy)
    optimal, labels = classify.labelled_optimal(config_from_dict(TINY), rundir)
    if not optimal.satisfied.any():
        pytest.skip("the tiny optimal set holds no satisfied trajectory")
    cfg = _conditioned(epochs=1, imitation={"pretrain_passes": 1})
    train.run(cfg, copy)
    staged = load_module(rundir.controller("conditioned"))[0].state_dict()
    # The same training by hand, shown every satisfied optimal trajectory, or none.
    inst = build_scenario(cfg.scenario).instances(cfg.train.seed, "train", range(cfg.train.n_train))
    classifier = load_module(rundir.classifier("clustered"))[0]
    every = cluster_demonstrations(optimal, labels)(None)
    assert len(every) == optimal.satisfied.sum()
    by_hand = {}
    for shown, options in (
        (every, cfg.train.controller),
        (None, _conditioned(epochs=1).train.controller),
    ):
        path = tmp_path / f"by-hand-{shown is None}.safetensors"
        job = ("conditioned", cfg.scenario, inst.x0, inst.params, options, path, "k")
        train_controller(ControllerJob(*job, demonstrations=shown, conditioned_on=classifier))
        by_hand[shown is None] = load_module(path)[0].state_dict()
    assert all(torch.equal(staged[k], by_hand[False][k]) for k in staged)
    moved = [k for k in staged if not torch.equal(staged[k], by_hand[True][k])]
    assert moved and not any(k.startswith("classifier.") for k in moved)
