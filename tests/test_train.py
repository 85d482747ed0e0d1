"""Training: the classifier learns a planted rule, a controller learns a reach task,
checkpoints rebuild without pickle, and a killed training resumes to the same weights."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest
import torch

from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.models import SinglePolicy, rollout
from stlsynth.stl import Box, parse
from stlsynth.systems import DoubleIntegrator
from stlsynth.train import (
    ClassifierOptions,
    ControllerOptions,
    fit_classifier,
    fit_controller,
    load_module,
    load_policy,
    lr_scale,
    save_module,
    split_by_cluster,
)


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
        X, _ = rollout(scenario.system, SinglePolicy(controller), x0, params, scenario.horizon)
        from stlsynth.stl import robustness

        return (robustness(scenario.spec(None), X) > 0).float().mean().item()


def test_controller_training_raises_satisfaction_on_a_reach_task(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(256, 0)
    opts = ControllerOptions(epochs=8, batch_size=32, lr=1e-2, hidden=16, seed=0)
    torch.manual_seed(opts.seed)
    from stlsynth.models import RNNController

    untrained = RNNController(4, 2, sc.system.u_min, sc.system.u_max, hidden=16)
    untrained.fit_normalization(torch.as_tensor(x0).float(), torch.as_tensor(params).float())
    test_x0, test_p = sc.sample(256, 1)
    before = _satisfied(sc, untrained, test_x0, test_p)
    ctl, log = fit_controller(sc, x0, params, opts)
    after = _satisfied(sc, ctl, test_x0, test_p)
    assert before < 0.2 and after > 0.9, (before, after)
    assert len(log.epochs) == 8 and log.epochs[-1].satisfied > 0.9
    assert '"robustness"' in log.to_json_lines().splitlines()[0]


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


class _Kill(Exception):
    pass


def test_killed_training_resumes_to_identical_weights(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(48, 2)
    opts = ControllerOptions(epochs=4, batch_size=16, hidden=8)
    ref, ref_log = fit_controller(
        sc, x0, params, opts, checkpoint=tmp_path / "a.safetensors", config_hash="h"
    )

    def kill_after_two(epoch, total, info):
        if epoch == 2:
            raise _Kill

    ckpt = tmp_path / "b.safetensors"
    with pytest.raises(_Kill):
        fit_controller(
            sc, x0, params, opts, checkpoint=ckpt, config_hash="h", progress=kill_after_two
        )
    assert load_module(ckpt)[1]["epoch"] == 2
    resumed, log = fit_controller(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
    for (k, a), b in zip(ref.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    assert [e.loss for e in log.epochs] == [e.loss for e in ref_log.epochs]
    with pytest.raises(ConfigError, match="another configuration"):
        fit_controller(sc, x0, params, opts, checkpoint=ckpt, config_hash="other")


def test_checkpoints_are_safetensors_and_rebuild_policies(tmp_path):
    rng = np.random.default_rng(0)
    x0, params = rng.normal(size=(20, 5)), rng.uniform(0, 5, (20, 2, 3))
    clf, _ = fit_classifier(x0, params, (x0[:, 0] > 0).astype(int), ClassifierOptions(epochs=1))
    from stlsynth.models import RNNController

    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0))
    models = tmp_path / "models"
    save_module(models / "classifier.safetensors", clf, {"epoch": 1})
    for name in ("cluster-1", "cluster-2", "single"):
        save_module(models / f"{name}.safetensors", ctl, {"epoch": 1, "cluster": name})
    assert (models / "single.safetensors").read_bytes()[8:9] == b"{"  # a JSON header
    switching = load_policy(tmp_path, "switching")
    xt, pt = torch.as_tensor(x0).float(), torch.as_tensor(params).float()
    torch.testing.assert_close(switching.classifier(xt, pt), clf(xt, pt))
    single = load_policy(tmp_path, "single")
    state = ctl.initial_state(20, xt)
    torch.testing.assert_close(single.controller.step(xt, pt, state)[0], ctl.step(xt, pt, state)[0])
    with pytest.raises(StlsynthError, match="does not exist"):
        load_policy(tmp_path / "nowhere", "single")
    with pytest.raises(ConfigError, match="unknown policy"):
        load_policy(tmp_path, "best")


def test_checkpoint_meta_reads_the_header_alone(tmp_path):
    from stlsynth.models import RNNController
    from stlsynth.train import checkpoint_meta, save_module

    path = tmp_path / "c.safetensors"
    assert checkpoint_meta(path) == {}
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=4)
    save_module(path, ctl, {"epoch": 3, "name": "x"})
    assert checkpoint_meta(path) == {"epoch": 3, "name": "x"}
    path.write_bytes(b"not a safetensors file")
    assert checkpoint_meta(path) == {}
    from stlsynth.train import load_module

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
    a, _ = fit_controller(task, x0, params, base)
    b, _ = fit_controller(task, x0, params, replace(base, warmup_epochs=1e-9))
    c, _ = fit_controller(task, x0, params, replace(base, warmup_epochs=1.0))
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))


def test_resume_refuses_a_checkpoint_of_another_architecture(tmp_path):
    """Same configuration hash, other width: one line, not a size-mismatch traceback."""
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    opts = ControllerOptions(epochs=1, batch_size=8, hidden=4)
    fit_controller(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
    with pytest.raises(StlsynthError, match=r"another architecture .*hidden 4, not 8"):
        fit_controller(sc, x0, params, replace(opts, hidden=8), checkpoint=ckpt, config_hash="h")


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
        fit_controller(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")


def test_resume_refuses_a_checkpoint_with_changed_weights(tmp_path):
    sc = ReachBox()
    x0, params = sc.sample(8, 0)
    ckpt = tmp_path / "c.safetensors"
    opts = ControllerOptions(epochs=2, batch_size=8, hidden=4)
    fit_controller(sc, x0, params, replace(opts, epochs=1), checkpoint=ckpt, config_hash="h")
    data = bytearray(ckpt.read_bytes())
    data[-4:] = b"\xff\xff\x7f\x7f"  # the last value becomes float32's largest
    ckpt.write_bytes(bytes(data))
    with pytest.raises(StlsynthError, match="corrupt"):
        fit_controller(sc, x0, params, opts, checkpoint=ckpt, config_hash="h")
