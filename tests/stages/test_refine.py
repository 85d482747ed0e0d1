"""The refine stage: labels by the best controller, rounds kept when more are asked for,
the round kept, the refined simulate-select pool; nothing at all when disabled."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from stlsynth.checkpoints import checkpoint_meta, load_module
from stlsynth.config import config_from_dict
from stlsynth.errors import ConfigError
from stlsynth.models import SinglePolicy, best_controllers, rollout
from stlsynth.results import RefineResult
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages import classify, cluster, evaluate, load_policy, refine, train
from stlsynth.stl import robustness

from .tiny import REFINE, TINY, copy_folder


@pytest.fixture(scope="module")
def run(solved, tmp_path_factory):
    """A folder of TINY with the cluster, classify and train stages done."""
    path = copy_folder(solved, tmp_path_factory.mktemp("refine"))
    cfg = config_from_dict(TINY)
    for stage in (cluster, classify, train):
        stage.run(cfg, path)
    return path


def test_refine_stage_relabels_by_the_best_controller(run, tmp_path):
    cfg = config_from_dict({**TINY, "refine": REFINE, "evaluate": {"n_test": 16, "cases": 2}})
    copy = copy_folder(run, tmp_path)
    summary = refine.run(cfg, copy)
    assert isinstance(summary, RefineResult)
    written = json.loads(RunDir(copy).summary("refine").read_text())
    assert written == summary.to_json()
    assert "clustered_satisfied" in written and "switching_satisfied" not in written
    assert [r.round for r in summary.rounds] == [0, 1]
    round_files = sorted((copy / "models" / "refined").glob("round*-cluster-*.safetensors"))
    epochs_s = [e["wall_time"] for p in round_files for e in checkpoint_meta(p)["log"]]
    assert round_files == sorted(
        RunDir(copy).controller("refined", c, round=1)
        for c, n in enumerate(summary.rounds[0].label_counts, start=1)
        if n
    )
    assert round_files and summary.controllers_train_time_s == pytest.approx(sum(epochs_s))
    assert all(sum(r.label_counts) == 24 for r in summary.rounds)
    policy = load_policy(copy, "refined")
    # The last labels are the argmax of the refined controllers' exact robustness,
    # recomputed here one controller at a time.
    sc = build_scenario(cfg.scenario)
    inst = sc.instances(cfg.train.seed, "train", range(cfg.train.n_train))
    p = torch.as_tensor(inst.params, dtype=torch.float32)
    with torch.no_grad():
        rho = torch.stack(
            [
                robustness(
                    sc.spec(p),
                    rollout(SinglePolicy(c), sc.system, inst.x0, inst.params, sc.horizon)[0],
                )
                for c in policy.controllers
            ],
            -1,
        )
        cost = torch.stack(
            [
                sc.control_cost(
                    rollout(SinglePolicy(c), sc.system, inst.x0, inst.params, sc.horizon)[1]
                )
                for c in policy.controllers
            ],
            -1,
        )
    counts = np.bincount(rho.argmax(-1).numpy(), minlength=len(policy.controllers)).tolist()
    assert list(summary.rounds[-1].label_counts) == counts
    # The classifier's labels: the satisfying controller of lowest objective, else the most
    # robust one, computed here instance by instance.
    final = []
    for r_i, c_i in zip(rho.tolist(), cost.tolist()):
        ok = [j for j in range(len(r_i)) if r_i[j] > 0]
        if ok:
            final.append(min(ok, key=lambda j: -r_i[j] + sc.gamma * c_i[j]))
        else:
            final.append(max(range(len(r_i)), key=lambda j: r_i[j]))
    assert summary.label == "objective"
    assert list(summary.final_label_counts) == np.bincount(final, minlength=len(counts)).tolist()
    assert summary.rounds[-1].best_satisfied == pytest.approx(
        (rho.max(-1).values > 0).float().mean().item()
    )
    # The refined clustered policy: the controller its classifier picks, by instance.
    with torch.no_grad():
        chosen = policy.classifier.predict(torch.as_tensor(inst.x0, dtype=torch.float32), p)
    assert summary.clustered_satisfied == pytest.approx(
        (rho[torch.arange(len(chosen)), chosen] > 0).float().mean().item()
    )
    line = refine.describe(summary, cfg, RunDir(copy)).splitlines()[-1]
    assert f"its choice satisfies {summary.clustered_satisfied:.3f} of the training" in line
    # Refined controllers were fine-tuned: they differ from the train stage's.
    first = load_module(copy / "models" / "cluster-1.safetensors")[0]
    if summary.rounds[0].label_counts[0]:
        assert not torch.equal(first.out.weight, policy.controllers[0].out.weight)
    stamp = (copy / "models" / "refined" / "classifier.safetensors").stat().st_mtime_ns
    assert refine.run(cfg, copy) == summary
    assert (copy / "models" / "refined" / "classifier.safetensors").stat().st_mtime_ns == stamp
    assert "clustered_refined" in evaluate.run(cfg, copy).metrics
    # Raising the rounds keeps the rounds already done.
    done = sorted((copy / "models" / "refined").glob("round1-*.safetensors"))
    stamps = [p.stat().st_mtime_ns for p in done]
    more = config_from_dict(
        {**TINY, "refine": {**REFINE, "rounds": 2}, "evaluate": {"n_test": 16, "cases": 2}}
    )
    assert len(refine.run(more, copy).rounds) == 3
    assert done and [p.stat().st_mtime_ns for p in done] == stamps
    # keep = "best": the latest round whose best controller serves the most instances, and
    # the refined policy is made of that round's controllers.
    best = config_from_dict(
        {
            **TINY,
            "refine": {**REFINE, "rounds": 2, "keep": "best"},
            "evaluate": {"n_test": 16, "cases": 2},
        }
    )
    kept = refine.run(best, copy)
    served = [r.best_satisfied for r in kept.rounds]
    assert kept.kept_round == max(i for i, v in enumerate(served) if v == max(served))
    with torch.no_grad():
        rho = torch.stack(
            [
                robustness(
                    sc.spec(p),
                    rollout(SinglePolicy(c), sc.system, inst.x0, inst.params, sc.horizon)[0],
                )
                for c in load_policy(copy, "refined").controllers
            ],
            -1,
        )
    assert (rho.max(-1).values > 0).float().mean().item() == pytest.approx(max(served))
    # simulate_pool = "rounds": the refined simulate-select policy picks, per test instance,
    # among every controller file the stage went through, by the objective rule; recomputed
    # here one file at a time.
    pooled = config_from_dict(
        {
            **TINY,
            "refine": {**REFINE, "rounds": 2, "keep": "best"},
            "evaluate": {"n_test": 16, "cases": 2, "simulate_pool": "rounds"},
        }
    )
    ev = evaluate.run(pooled, copy)
    files = sorted((copy / "models").glob("cluster-*.safetensors")) + sorted(
        (copy / "models" / "refined").glob("round*-cluster-*.safetensors")
    )
    assert ev.simulate_pool == "rounds"
    assert ev.simulate_pools["clustered_refined_simulate"] == len(files)
    assert len(files) > len(policy.controllers)
    test = sc.instances(pooled.evaluate.seed, "test", range(16))
    tp = torch.as_tensor(test.params, dtype=torch.float32)
    rho_f, cost_f = [], []
    with torch.no_grad():
        for f in files:
            ctl = SinglePolicy(load_module(f)[0])
            X, U = rollout(ctl, sc.system, test.x0, test.params, sc.horizon)
            rho_f.append(robustness(sc.spec(tp), X).numpy())
            cost_f.append(sc.control_cost(U).numpy())
    rho_f, cost_f = np.stack(rho_f, 1), np.stack(cost_f, 1)
    pick = best_controllers(rho_f, cost_f, sc.gamma)
    arrays = np.load(copy / "evaluate.npz")
    np.testing.assert_allclose(
        arrays["clustered_refined_simulate.robustness"], rho_f[np.arange(16), pick], atol=1e-4
    )
    # The kept controllers are in the pool, so the pool satisfies whatever they satisfy.
    kept_sim = load_policy(copy, "refined", select="simulate", rule="robustness")
    with torch.no_grad():
        X, _ = rollout(kept_sim, sc.system, test.x0, test.params, sc.horizon, spec=sc.spec(tp))
    kept_ok = robustness(sc.spec(tp), X).numpy() > 0
    assert (arrays["clustered_refined_simulate.robustness"] > 0)[kept_ok].all()
    with pytest.raises(ConfigError, match="has no classifier"):
        load_policy(copy, "refined_rounds", rounds=2)
    with pytest.raises(ConfigError, match="simulate_pool must be kept or rounds"):
        config_from_dict({**TINY, "evaluate": {"simulate_pool": "all"}})
    # Disabled, the stage does nothing.
    before = {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()}
    assert refine.run(config_from_dict(TINY), copy) is None
    assert {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()} == before


def test_best_controllers_by_hand():
    rho = np.array([[0.5, 0.2, -0.1], [-0.3, -0.1, -0.2], [0.1, 0.4, 0.3], [0.0, -1.0, 0.2]])
    cost = np.array([[60.0, 20.0, 0.0], [1.0, 50.0, 9.0], [10.0, 30.0, 5.0], [0.0, 0.0, 99.0]])
    # Objectives -rho + 0.01 * cost of the satisfying controllers:
    # row 0: 0.1, 0.0 -> 1; row 1: none satisfies -> most robust 1;
    # row 2: 0.0, -0.1, -0.25 -> 2; row 3: rho = 0 does not satisfy -> 2.
    assert best_controllers(rho, cost, 0.01).tolist() == [1, 1, 2, 2]
    assert best_controllers(rho, cost, 0.01, "robustness").tolist() == [0, 1, 1, 2]
    with pytest.raises(ConfigError, match="unknown selection rule 'cheap'"):
        best_controllers(rho, cost, 0.01, "cheap")


def test_refining_in_worker_processes_gives_the_same_weights_as_in_this_one(solved, tmp_path):
    # Two clusters and two rounds: the second round trains in the processes the first started.
    two = {**TINY, "cluster": {**TINY["cluster"], "k_init": 2, "kmax": 2}}
    base = copy_folder(solved, tmp_path, "base")
    for stage in (cluster, classify, train):
        stage.run(config_from_dict(two), base)
    folders = {}
    for workers in (1, 2):
        keys = {
            **two,
            "train": {**two["train"], "workers": workers},
            "refine": {**REFINE, "rounds": 2},
        }
        folders[workers] = copy_folder(base, tmp_path, f"w{workers}")
        refine.run(config_from_dict(keys), folders[workers])
    names = sorted(p.name for p in (folders[1] / "models" / "refined").glob("*.safetensors"))
    assert sum(name.startswith("round2-") for name in names) == 2
    for name in names:
        a = load_file(str(folders[1] / "models" / "refined" / name))
        b = load_file(str(folders[2] / "models" / "refined" / name))
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a), name
