"""Training: the classifier learns a planted rule, a controller learns a reach task,
checkpoints rebuild without pickle, and a killed training resumes to the same weights."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from stlsynth.checkpoints import load_module, save_module
from stlsynth.environment import Environment
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import (
    ClassifierSwitch,
    Objective,
    RNNController,
    SimulateSelect,
    rollout,
)
from stlsynth.options import ClassifierOptions, ControllerOptions
from stlsynth.stages import load_policy
from stlsynth.stl import Box, Exact, parse, robustness
from stlsynth.systems import DoubleIntegrator
from stlsynth.training import (
    MAX_ROLLBACKS,
    compiles_rollout,
    cpp_compiler,
    fit_classifier,
    fit_controller,
    lr_scale,
    rollout_kernel,
    split_by_cluster,
)
from stlsynth.training import controller as controller_module


@dataclass(frozen=True)
class ReachBox:
    """A double integrator that must reach a box within 10 steps (a test scenario)."""

    system: DoubleIntegrator = field(default_factory=lambda: DoubleIntegrator(2, bound=0.5))
    horizon: int = 10
    gamma: float = 0.01

    def spec(self, params):
        return parse("F[0,10] goal", predicates={"goal": Box((3.0, 3.0), (4.0, 4.0))})

    def control_cost(self, u, eps=0.0):
        return torch.sqrt((u * u).sum(-1) + eps).sum(-1)

    def sample(self, n, seed):
        rng = np.random.default_rng(seed)
        x0 = np.concatenate([rng.uniform(-1, 1, (n, 2)), np.zeros((n, 2))], 1)
        return x0, np.zeros((n, 1, 3))  # one dummy obstacle, far from everything


def _satisfied(scenario, controller, x0, params):
    with torch.no_grad():
        X, _ = rollout(controller, scenario.system, x0, params, scenario.horizon)
        from stlsynth.stl import robustness

        return (robustness(scenario.spec(None), X) > 0).float().mean().item()


def _fit(scenario, x0, params, options, **kwargs):
    """``fit_controller`` of the default controller for the scenario's system."""
    model = RNNController.for_system(scenario.system, options, np.shape(params)[2])
    return fit_controller(model, scenario, x0, params, options, **kwargs)


def test_controller_training_raises_satisfaction_on_a_reach_task(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(256, 0)
    opts = ControllerOptions(epochs=8, batch_size=32, lr=1e-2, hidden=16, seed=0)
    torch.manual_seed(opts.seed)
    untrained = RNNController(4, 2, sc.system.u_min, sc.system.u_max, hidden=16)
    untrained.fit_normalization(torch.as_tensor(x0).float(), torch.as_tensor(params).float())
    test_x0, test_p = sc.sample(256, 1)
    before = _satisfied(sc, untrained, test_x0, test_p)
    ctl, log = _fit(sc, x0, params, opts)
    after = _satisfied(sc, ctl, test_x0, test_p)
    assert before < 0.2 and after > 0.9, (before, after)
    assert len(log.epochs) == 8 and log.epochs[-1].satisfied > 0.9
    assert '"robustness"' in log.to_json_lines().splitlines()[0]


def test_the_epoch_log_scores_the_first_instances_only(monkeypatch):
    monkeypatch.setattr(controller_module, "SCORED_INSTANCES", 100)
    sc = ReachBox()
    x0, params = sc.sample(300, 0)
    x0[:100, :2] = 3.5  # the first hundred start in the goal: all satisfied, whatever the weights
    ctl, log = _fit(sc, x0, params, ControllerOptions(epochs=1, batch_size=50, hidden=4))
    assert log.epochs[0].satisfied == 1.0 > _satisfied(sc, ctl, x0, params)
    with torch.no_grad():
        X, _ = rollout(ctl, sc.system, x0[:100], params[:100], sc.horizon)
    want = robustness(sc.spec(None), X).mean().item()
    assert log.epochs[0].robustness == pytest.approx(want, rel=1e-5)


def test_classifier_learns_a_planted_rule():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (1000, 5))
    params = rng.uniform(0, 10, (1000, 2, 3))
    labels = (x0[:, 0] > 0).astype(int)  # which half x0 lies in
    clf, log = fit_classifier(x0, params, labels, ClassifierOptions(epochs=15, seed=0))
    assert log.epochs[-1].val_accuracy > 0.95
    parts = split_by_cluster(clf, x0, params)
    assert sorted(np.concatenate(parts).tolist()) == list(range(1000))
    assert np.mean(labels[parts[1]] == 1) > 0.95


def test_a_classifier_reading_rows_learns_which_row_is_which_where_the_sum_cannot():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (1000, 5))
    params = rng.uniform(0, 10, (1000, 2, 3))
    labels = (params[:, 0, 0] > params[:, 1, 0]).astype(int)  # is the first row to the right
    env = Environment.from_description([["obstacles", "disc", 2, 2, 3]])
    fitted = {}
    for pooling in ("sum", "rows"):
        opts = ClassifierOptions(epochs=15, seed=0, pooling=pooling)
        fitted[pooling] = fit_classifier(x0, params, labels, opts, environment=env)[1]
    assert fitted["rows"].epochs[-1].val_accuracy > 0.9
    # Swapping the rows flips the label and leaves a sum's every input unchanged: chance.
    assert fitted["sum"].epochs[-1].val_accuracy < 0.65


class _Kill(Exception):
    pass


def _kill_after(n):
    """A progress callback that raises :class:`_Kill` after epoch ``n``."""

    def progress(epoch, total, info):
        if epoch == n:
            raise _Kill

    return progress


def test_classifier_keep_epoch_best_returns_the_epoch_of_highest_held_out_accuracy(tmp_path):
    """Labels that are half noise: the held-out accuracy peaks and falls as the classifier
    learns the noise. The classifier returned (and its checkpoint) holds the weights of a
    training stopped after the kept epoch, the first of the highest held-out accuracy, and
    its predictions score that epoch's logged accuracies."""
    rng = np.random.default_rng(1)
    x0, params = rng.uniform(-1, 1, (200, 5)), rng.uniform(0, 10, (200, 2, 3))
    labels = np.where(rng.random(200) < 0.5, x0[:, 0] > 0, rng.random(200) < 0.5).astype(int)
    opts = ClassifierOptions(epochs=30, batch_size=16, hidden_a=(32,), keep_epoch="best")
    clf, log = fit_classifier(x0, params, labels, opts, checkpoint=tmp_path / "c.safetensors")
    val = [e.val_accuracy for e in log.epochs]
    assert log.kept == 1 + val.index(max(val)) and log.final.val_accuracy == max(val)

    stopped = tmp_path / "stopped.safetensors"
    with pytest.raises(_Kill):
        fit_classifier(x0, params, labels, opts, checkpoint=stopped, progress=_kill_after(log.kept))
    want = load_module(stopped)[0].state_dict()
    saved = load_module(tmp_path / "c.safetensors")[0].state_dict()
    for k, a in want.items():
        assert torch.equal(a, clf.state_dict()[k]) and torch.equal(a, saved[k]), k
    right = (
        clf.predict(torch.as_tensor(x0).float(), torch.as_tensor(params).float()).numpy() == labels
    ).sum()
    n_val = round(opts.val_fraction * 200)
    mixed = (200 - n_val) * log.final.train_accuracy + n_val * log.final.val_accuracy
    assert right == pytest.approx(mixed, abs=1e-3)


def test_killed_training_resumes_to_identical_weights(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(48, 2)
    opts = ControllerOptions(epochs=4, batch_size=16, hidden=8)
    ref, ref_log = _fit(
        sc, x0, params, opts, checkpoint=tmp_path / "a.safetensors", config_hash="h"
    )

    def kill_after_two(epoch, total, info):
        if epoch == 2:
            raise _Kill

    ckpt = tmp_path / "b.safetensors"
    with pytest.raises(_Kill):
        _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="h", progress=kill_after_two)
    assert load_module(ckpt)[1]["epoch"] == 2
    resumed, log = _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
    for (k, a), b in zip(ref.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    assert [e.loss for e in log.epochs] == [e.loss for e in ref_log.epochs]
    with pytest.raises(ConfigError, match="another configuration"):
        _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="other")


def test_checkpoints_are_safetensors_and_rebuild_policies(tmp_path):
    rng = np.random.default_rng(0)
    x0, params = rng.normal(size=(20, 5)), rng.uniform(0, 5, (20, 2, 3))
    clf, _ = fit_classifier(x0, params, (x0[:, 0] > 0).astype(int), ClassifierOptions(epochs=1))
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0))
    models = tmp_path / "models"
    save_module(models / "classifier.safetensors", clf, {"epoch": 1})
    for name in ("cluster-1", "cluster-2", "single"):
        save_module(models / f"{name}.safetensors", ctl, {"epoch": 1, "cluster": name})
    assert (models / "single.safetensors").read_bytes()[8:9] == b"{"  # a JSON header
    switching = load_policy(tmp_path, "clustered")
    xt, pt = torch.as_tensor(x0).float(), torch.as_tensor(params).float()
    torch.testing.assert_close(switching.classifier(xt, pt), clf(xt, pt))
    single = load_policy(tmp_path, "single")
    state = ctl.initial_state(xt, pt)
    torch.testing.assert_close(single.controller.step(xt, pt, state)[0], ctl.step(xt, pt, state)[0])
    with pytest.raises(StlsynthError, match="does not exist"):
        load_policy(tmp_path / "nowhere", "single")
    with pytest.raises(ConfigError, match="unknown policy"):
        load_policy(tmp_path, "best")


def test_checkpoint_meta_reads_the_header_alone(tmp_path):
    from stlsynth.checkpoints import checkpoint_meta
    from stlsynth.models import RNNController

    path = tmp_path / "c.safetensors"
    assert checkpoint_meta(path) == {}
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=4)
    save_module(path, ctl, {"epoch": 3, "name": "x"})
    assert checkpoint_meta(path) == {"epoch": 3, "name": "x"}
    path.write_bytes(b"not a safetensors file")
    assert checkpoint_meta(path) == {}
    with pytest.raises(StlsynthError, match="not a model file written by stlsynth"):
        load_module(path)


def test_lr_scale_by_hand():
    import math

    n = 100
    const = ControllerOptions(epochs=4, batch_size=10)
    assert lr_scale(const, 0.0, n) == 1.0 and lr_scale(const, 3.9, n) == 1.0
    cos = ControllerOptions(epochs=4, batch_size=10, lr_schedule="cosine")
    assert lr_scale(cos, 0.0, n) == pytest.approx(1.0)
    assert lr_scale(cos, 2.0, n) == pytest.approx(0.05 + 0.95 * 0.5)  # half-way
    assert lr_scale(cos, 4.0, n) == pytest.approx(0.05)
    warm = ControllerOptions(epochs=4, batch_size=10, lr_schedule="cosine", warmup_epochs=2)
    # The first batch ends at 0.1 epochs: 0.1 / 2 of the cosine value at 0.
    assert lr_scale(warm, 0.0, n) == pytest.approx(0.05)
    c1 = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 1.0 / 4))
    assert lr_scale(warm, 1.0, n) == pytest.approx(c1 * 1.1 / 2)
    assert lr_scale(warm, 2.5, n) == pytest.approx(lr_scale(cos, 2.5, n))
    ramp = [lr_scale(ControllerOptions(epochs=4, warmup_epochs=1), e / 10, n) for e in range(11)]
    assert ramp == sorted(ramp) and ramp[-1] == 1.0
    with pytest.raises(ConfigError, match=r"train\.warmup_epochs must be in"):
        ControllerOptions(epochs=4, warmup_epochs=5)


def test_warmup_changes_training_only_when_set():
    """A warm-up too short to matter trains exactly as none; a real one changes the weights."""
    task = ReachBox()
    x0, params = task.sample(6, 0)
    base = ControllerOptions(epochs=2, batch_size=3, hidden=4, lr=1e-2)
    a, _ = _fit(task, x0, params, base)
    b, _ = _fit(task, x0, params, replace(base, warmup_epochs=1e-9))
    c, _ = _fit(task, x0, params, replace(base, warmup_epochs=1.0))
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))


def _scripted_scores(monkeypatch, rates):
    """The epoch log's exact scores (alone) read ``rates`` in turn: the first ``rate`` of
    the instances score 0.5 and the others -0.5, so ``rate`` is the satisfied fraction."""
    script = iter(rates)

    def scored(spec, X, semantics=None):
        if isinstance(semantics, Exact):
            return torch.where(torch.arange(len(X)) < next(script) * len(X), 0.5, -0.5)
        return robustness(spec, X, semantics)

    monkeypatch.setattr(controller_module, "robustness", scored)


def _weights_equal(a, b):
    return all(
        torch.allclose(pa, pb, rtol=1e-6, atol=1e-7)
        for pa, pb in zip(a.parameters(), b.parameters())
    )


def test_an_epoch_whose_score_falls_is_undone_and_run_again_at_half_the_rate(monkeypatch, tmp_path):
    """Epoch 2 scores 0 after epoch 1's 1 and is undone: the training then is the one that
    stopped after epoch 1 and resumed at half the rate (the optimiser state restored too)."""
    task = ReachBox()
    x0, params = task.sample(64, 1)
    opts = ControllerOptions(epochs=4, batch_size=32, hidden=4, lr=1e-2, rollback=0.5)
    _scripted_scores(monkeypatch, [1, 0, 1, 1, 1])
    undone, log = _fit(task, x0, params, opts)
    assert [e.rollbacks for e in log.epochs] == [0, 1, 1, 1]
    assert [e.satisfied for e in log.epochs] == [1, 1, 1, 1]

    monkeypatch.setattr(controller_module, "robustness", robustness)
    ckpt, plain = tmp_path / "c.safetensors", replace(opts, rollback=0.0)
    _fit(task, x0, params, replace(plain, epochs=1), checkpoint=ckpt)
    halved = replace(plain, lr=opts.lr / 2)
    resumed, _ = _fit(task, x0, params, halved, checkpoint=ckpt)
    assert _weights_equal(undone, resumed)
    straight, _ = _fit(task, x0, params, plain)
    assert not _weights_equal(undone, straight)


def test_a_score_is_undone_by_its_fall_below_the_best_not_below_the_last(monkeypatch):
    task = ReachBox()
    x0, params = task.sample(64, 3)
    opts = ControllerOptions(epochs=5, batch_size=32, hidden=4, rollback=0.3)
    _scripted_scores(monkeypatch, [0.75, 1.0, 0.75, 0.5, 0.75, 0.75])
    _, log = _fit(task, x0, params, opts)
    assert [e.satisfied for e in log.epochs] == [0.75, 1.0, 0.75, 0.75, 0.75]
    assert [e.rollbacks for e in log.epochs] == [0, 0, 0, 1, 1]


def test_rollbacks_stop_at_their_cap_and_resume_from_the_log(monkeypatch, tmp_path):
    """A score that keeps falling is undone MAX_ROLLBACKS times, then stands; a killed
    training resumes with its rollbacks and rate from the checkpoint's log."""
    task = ReachBox()
    x0, params = task.sample(64, 2)
    opts = ControllerOptions(epochs=4, batch_size=32, hidden=4, lr=1e-2, rollback=0.25)
    cap = MAX_ROLLBACKS
    rates = [1] + [0] * (cap + 1) + [1, 1]
    _scripted_scores(monkeypatch, rates)
    ref, ref_log = _fit(task, x0, params, opts)
    assert [e.rollbacks for e in ref_log.epochs] == [0, cap, cap, cap]
    assert [e.satisfied for e in ref_log.epochs] == [1, 0, 1, 1]

    def kill_after_two(epoch, total, info):
        if epoch == 2:
            raise _Kill

    _scripted_scores(monkeypatch, rates)
    ckpt = tmp_path / "k.safetensors"
    with pytest.raises(_Kill):
        _fit(task, x0, params, opts, checkpoint=ckpt, progress=kill_after_two)
    _scripted_scores(monkeypatch, [1, 1])
    resumed, log = _fit(task, x0, params, opts, checkpoint=ckpt)
    assert [e.rollbacks for e in log.epochs] == [0, cap, cap, cap]
    for a, b in zip(ref.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_keep_epoch_best_returns_and_saves_the_best_scoring_epochs_weights(monkeypatch, tmp_path):
    """Epoch 2 scores best: the training returns, and its checkpoint ends with, the weights
    that a training stopped after epoch 2 saved; also when killed after epoch 3 and
    resumed. A missing best-epoch file is one line, not the last weights."""
    task = ReachBox()
    x0, params = task.sample(64, 4)
    opts = ControllerOptions(epochs=4, batch_size=32, hidden=4, lr=1e-2, keep_epoch="best")
    rates = [0.5, 1.0, 0.75, 0.5]

    stopped = tmp_path / "stopped.safetensors"
    with pytest.raises(_Kill):
        _fit(task, x0, params, opts, checkpoint=stopped, progress=_kill_after(2))
    second = load_module(stopped)[0]
    _scripted_scores(monkeypatch, rates)
    whole = tmp_path / "whole.safetensors"
    kept, log = _fit(task, x0, params, opts, checkpoint=whole)
    assert log.kept == 2 and log.final.satisfied == 1.0
    assert [e.satisfied for e in log.epochs] == rates
    for a, b, c in zip(second.parameters(), kept.parameters(), load_module(whole)[0].parameters()):
        assert torch.equal(a, b) and torch.equal(a, c)
    assert not Path(f"{whole}.best").exists()

    _scripted_scores(monkeypatch, rates)
    killed = tmp_path / "killed.safetensors"
    with pytest.raises(_Kill):
        _fit(task, x0, params, opts, checkpoint=killed, progress=_kill_after(3))
    assert Path(f"{killed}.best").is_file()
    _scripted_scores(monkeypatch, rates[3:])
    resumed, log = _fit(task, x0, params, opts, checkpoint=killed)
    assert log.kept == 2 and not Path(f"{killed}.best").exists()
    assert all(torch.equal(a, b) for a, b in zip(second.parameters(), resumed.parameters()))

    _scripted_scores(monkeypatch, rates)
    unfinished = tmp_path / "unfinished.safetensors"  # every epoch done, the best not loaded
    with pytest.raises(_Kill):
        _fit(task, x0, params, opts, checkpoint=unfinished, progress=_kill_after(4))
    for path in (unfinished, whole):  # resumed, and finished already: nothing left to train
        again, log = _fit(task, x0, params, opts, checkpoint=path)
        assert log.kept == 2 and not Path(f"{path}.best").exists()
        assert all(torch.equal(a, b) for a, b in zip(second.parameters(), again.parameters()))

    _scripted_scores(monkeypatch, rates)
    lost = tmp_path / "lost.safetensors"
    with pytest.raises(_Kill):
        _fit(task, x0, params, opts, checkpoint=lost, progress=_kill_after(3))
    Path(f"{lost}.best").unlink()
    _scripted_scores(monkeypatch, rates[3:])
    with pytest.raises(StlsynthError, match=r"the best epoch's weights are missing; delete .*lost"):
        _fit(task, x0, params, opts, checkpoint=lost)


@pytest.mark.parametrize("beta2", [0.999, 0.99, 0.9])
def test_adam_beta2_decays_the_second_moment(tmp_path, beta2):
    """After Adam's first step on a (clipped) gradient g: m = 0.1 g and v = (1 - beta2) g^2,
    so v / m^2 = 100 (1 - beta2), whatever g is."""
    task = ReachBox()
    x0, params = task.sample(16, 0)
    opts = ControllerOptions(epochs=1, batch_size=16, hidden=4, adam_beta2=beta2)
    ckpt = tmp_path / "one-step.safetensors"
    _fit(task, x0, params, opts, checkpoint=ckpt)
    state = load_module(ckpt)[2]
    m = torch.cat([v.flatten() for k, v in sorted(state.items()) if k.endswith(".exp_avg")])
    v = torch.cat([v.flatten() for k, v in sorted(state.items()) if k.endswith(".exp_avg_sq")])
    moving = m.abs() > 1e-6
    assert moving.sum() > 10
    ratio = (v[moving] / m[moving] ** 2).double()
    assert torch.allclose(ratio, torch.full_like(ratio, 100 * (1 - beta2)), rtol=1e-3)


def test_resume_refuses_a_checkpoint_of_another_architecture(tmp_path):
    """Same configuration hash, other width: one line, not a size-mismatch traceback."""
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    opts = ControllerOptions(epochs=1, batch_size=8, hidden=4)
    _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
    with pytest.raises(StlsynthError, match=r"another architecture .*hidden 4, not 8"):
        _fit(sc, x0, params, replace(opts, hidden=8), checkpoint=ckpt, config_hash="h")


def test_resume_refuses_a_classifier_checkpoint_in_place_of_a_controller(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 8)
    fit_classifier(
        x0, params, labels, ClassifierOptions(epochs=1), checkpoint=ckpt, config_hash="h"
    )
    opts = ControllerOptions(epochs=1, batch_size=8, hidden=4)
    with pytest.raises(StlsynthError, match="holds a DeepSetsClassifier, not the RNNController"):
        _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")


def test_resume_refuses_a_checkpoint_with_changed_weights(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    opts = ControllerOptions(epochs=2, batch_size=8, hidden=4)
    _fit(sc, x0, params, replace(opts, epochs=1), checkpoint=ckpt, config_hash="h")
    data = bytearray(ckpt.read_bytes())
    data[-4:] = b"\xff\xff\x7f\x7f"  # the last value becomes float32's largest
    ckpt.write_bytes(bytes(data))
    with pytest.raises(StlsynthError, match="corrupt"):
        _fit(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")


def test_for_system_is_seeded_by_the_options_and_leaves_the_global_random_state():
    system = DoubleIntegrator(2, bound=0.5)
    before = torch.random.get_rng_state()
    a = RNNController.for_system(system, ControllerOptions(hidden=4, seed=3), 3)
    assert torch.equal(torch.random.get_rng_state(), before)
    b = RNNController.for_system(system, ControllerOptions(hidden=4, seed=3), 3)
    c = RNNController.for_system(system, ControllerOptions(hidden=4, seed=4), 3)
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.out.weight, c.out.weight)
    want = {"n_x": 4, "n_u": 2, "u_min": [-0.5, -0.5], "u_max": [0.5, 0.5], "hidden": 4}
    assert want.items() <= a.architecture().items()
    gru = RNNController.for_system(system, ControllerOptions(cell="gru", hidden=5), 4)
    assert (gru.architecture()["cell"], gru.architecture()["n_param"]) == ("gru", 4)


def test_fine_tuning_a_copy_keeps_its_normalization_and_starts_from_its_weights():
    """What the old ``init=`` did: pass a copy of the trained model with normalize=False."""
    import copy

    sc = ReachBox()
    x0, params = sc.sample(16, 0)
    opts = ControllerOptions(epochs=1, batch_size=8, hidden=4)
    trained, _ = _fit(sc, x0, params, opts)
    sub_x0, sub_p = x0[:4] + 0.5, params[:4]  # other statistics than the 16 it saw
    tuned, log = fit_controller(
        copy.deepcopy(trained), sc, sub_x0, sub_p, replace(opts, lr=1e-12), normalize=False
    )
    assert torch.equal(tuned.norm_x.mean, trained.norm_x.mean)
    torch.testing.assert_close(tuned.out.weight, trained.out.weight, rtol=0, atol=1e-9)
    refit, _ = fit_controller(copy.deepcopy(trained), sc, sub_x0, sub_p, opts)
    assert not torch.equal(refit.norm_x.mean, trained.norm_x.mean)
    assert len(log.epochs) == 1


def test_fit_controller_refuses_a_controller_without_parameters():
    from stlsynth.models import Controller

    class Zero(Controller, abstract=True):  # abstract=True: not registered
        def initial_state(self, x0, params):
            return ()

        def step(self, x, params, state):
            return x.new_zeros(len(x), 2), state

        def architecture(self):
            return {"kind": "Zero"}

        @classmethod
        def for_system(cls, system, options, environment):
            return cls()

    sc = ReachBox()
    x0, params = sc.sample(4, 0)
    with pytest.raises(ValueError, match="the Zero has no parameters to train"):
        fit_controller(Zero(), sc, x0, params, ControllerOptions(epochs=1))


def test_load_policy_builds_the_policy_each_selection_names(tmp_path):
    rng = np.random.default_rng(1)
    x0, params = rng.normal(size=(12, 5)), rng.uniform(0, 5, (12, 2, 3))
    clf, _ = fit_classifier(x0, params, (x0[:, 0] > 0).astype(int), ClassifierOptions(epochs=1))
    models = tmp_path / "models"
    save_module(models / "classifier.safetensors", clf, {"epoch": 1})
    for c in (1, 2):
        torch.manual_seed(c)
        ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=3)
        save_module(models / f"cluster-{c}.safetensors", ctl, {"epoch": 1})
    switch = load_policy(tmp_path, "clustered")
    assert type(switch) is ClassifierSwitch and len(switch.controllers) == 2
    cost = ReachBox().control_cost
    sim = load_policy(tmp_path, "clustered", select="simulate", rule=Objective(0.5, cost))
    assert type(sim) is SimulateSelect and sim.rule == Objective(0.5, cost)
    by_name = load_policy(
        tmp_path, "clustered", select="simulate", rule="objective", control_cost=cost, gamma=0.5
    )
    assert by_name.rule == sim.rule
    for a, b in zip(switch.controllers, sim.controllers):
        assert torch.equal(a.out.weight, b.out.weight)
    assert not torch.equal(switch.controllers[0].out.weight, switch.controllers[1].out.weight)
    with pytest.raises(ConfigError, match="select must be 'classifier' or 'simulate'"):
        load_policy(tmp_path, "clustered", select="random")


def test_classifier_refuses_a_val_fraction_that_holds_out_every_instance():
    x0, params = ReachBox().sample(6, 0)
    labels = np.array([0, 1, 0, 1, 0, 1])
    with pytest.raises(StlsynthError, match=r"no instance is left to train on.*6 of the 6"):
        fit_classifier(x0, params, labels, ClassifierOptions(epochs=1, val_fraction=0.95))


def test_training_refuses_a_non_finite_loss_before_saving_it(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    options = ClassifierOptions(epochs=3, batch_size=2)
    object.__setattr__(options, "lr", 1e308)  # past any configured cap: the loss must guard
    with pytest.raises(StlsynthError, match=r"training diverged: the .* not finite"):
        fit_classifier(x0, params, np.array([0, 1] * 4), options, checkpoint=ckpt)
    assert not ckpt.exists()
    opts = ControllerOptions(epochs=3, batch_size=4, hidden=4)
    with pytest.raises(StlsynthError, match=r"the loss is not finite at epoch 1"):
        _fit(replace(sc, gamma=float("inf")), x0, params, opts, checkpoint=ckpt)
    assert not ckpt.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_a_cuda_device_without_one_is_one_line_naming_the_key():
    from stlsynth.config import config_from_dict
    from stlsynth.errors import ConfigError
    from stlsynth.experiment import check_config

    with pytest.raises(ConfigError) as info:
        check_config(config_from_dict({"train": {"device": "cuda"}}))
    assert str(info.value).startswith("train.device: is 'cuda' but torch sees no CUDA device")
    assert "\n" not in str(info.value)


def test_auto_trains_where_torch_sees_a_device_and_returns_the_model_on_the_cpu():
    from stlsynth.training import training_device

    sc = ReachBox()
    x0, params = sc.sample(32, 0)
    auto = ControllerOptions(epochs=1, batch_size=16, hidden=8, device="auto")
    model, _ = _fit(sc, x0, params, auto)
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert training_device("auto").type == want
    assert {p.device.type for p in model.parameters()} == {"cpu"}


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_training_on_cuda_gives_the_cpus_weights_within_float32_rounding():
    sc = ReachBox()
    x0, params = sc.sample(64, 0)
    cpu = ControllerOptions(epochs=2, batch_size=16, hidden=8)
    gpu = ControllerOptions(epochs=2, batch_size=16, hidden=8, device="cuda")
    a, _ = _fit(sc, x0, params, cpu)
    b, _ = _fit(sc, x0, params, gpu)
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)


@pytest.mark.skipif(cpp_compiler() is None, reason="compiling for the CPU needs a C++ compiler")
def test_training_with_the_compiled_rollout_gives_the_eager_weights_within_float32_rounding():
    # The same arithmetic, fused and reordered by the compiler: float32 rounding apart;
    # batches of 16, 16 and 8, the last one eager.
    sc = ReachBox()
    x0, params = sc.sample(40, 0)
    eager = ControllerOptions(epochs=1, batch_size=16, hidden=8)
    a, log_a = _fit(sc, x0, params, eager)
    b, log_b = _fit(sc, x0, params, replace(eager, compile=True))
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
    assert log_b.epochs[0].loss == pytest.approx(log_a.epochs[0].loss, rel=1e-4)


def test_the_kernel_compiles_one_batch_size_and_auto_runs_eagerly_where_compiling_fails(
    monkeypatch,
):
    sc = ReachBox()
    x0, params = (torch.as_tensor(a).float() for a in sc.sample(16, 0))
    model = RNNController.for_system(sc.system, ControllerOptions(hidden=4), 3)
    compiled_sizes = []

    def counting(fn, **_):
        return lambda x, p: compiled_sizes.append(len(x)) or fn(x, p)

    monkeypatch.setattr(torch, "compile", counting)
    roll = rollout_kernel(model, sc, True, batch_size=16)
    for n in (8, 16, 16, 8):
        roll(x0[:n], params[:n])
    assert compiled_sizes == [16, 16]

    def failing(fn, **_):
        def kernel(x, p):
            raise RuntimeError("the C++ compiler failed")

        return kernel

    monkeypatch.setattr(torch, "compile", failing)
    with pytest.raises(RuntimeError, match="compiler failed"):
        rollout_kernel(model, sc, True)(x0, params)
    with torch.no_grad():
        X, U = rollout_kernel(model, sc, True, fallback=True)(x0, params)
        want = rollout(model, sc.system, x0, params, sc.horizon)
    assert torch.equal(X, want[0]) and torch.equal(U, want[1])


def test_auto_compiles_where_a_compiler_is_and_trains_eagerly_elsewhere(monkeypatch, tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(24, 0)
    eager = ControllerOptions(epochs=1, batch_size=8, hidden=4)
    auto = replace(eager, compile="auto")
    monkeypatch.setenv("CXX", sys.executable)  # a program that exists: a compiler here
    assert compiles_rollout(auto) and compiles_rollout(replace(eager, compile=True))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    assert not compiles_rollout(auto) and not compiles_rollout(eager)
    assert compiles_rollout(replace(eager, compile=True))  # refused when training starts
    a, _ = _fit(sc, x0, params, eager)
    b, _ = _fit(sc, x0, params, auto)  # not refused: eager, the same arithmetic
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_compiling_for_the_cpu_without_a_cpp_compiler_is_refused_before_any_training(
    monkeypatch, tmp_path
):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    options = ControllerOptions(epochs=1, batch_size=8, hidden=4, compile=True)
    model = RNNController.for_system(sc.system, options, params.shape[2])
    before = [p.detach().clone() for p in model.parameters()]
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    assert cpp_compiler() is None
    with pytest.raises(ConfigError, match=r"^train\.compile: is true, but .*C\+\+ compiler and '"):
        fit_controller(model, sc, x0, params, options, checkpoint=tmp_path / "c.safetensors")
    assert not (tmp_path / "c.safetensors").exists()
    for p, q in zip(before, model.parameters(), strict=True):
        assert torch.equal(p, q)
    # The compiler is the program CXX names, found on the path like any command.
    monkeypatch.setenv("CXX", Path(sys.executable).name)
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent))
    assert cpp_compiler() == str(Path(sys.executable).parent / Path(sys.executable).name)
