"""The cluster, classify and train stages: artifacts, skipping when up to date, the CLI;
refusing artifacts that changed or belong to another configuration, and recovering."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from stlsynth.config import config_from_dict, dump_config
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.pipeline import (
    best_controllers,
    classify_stage,
    cluster_stage,
    evaluate_stage,
    refine_stage,
    report_stage,
    solve_stage,
    train_stage,
)
from stlsynth.pipeline import run as run_all

TINY = {
    "solve": {"n": 12, "solver": "batched", "workers": 1, "batched": {"iterations": 30}},
    "cluster": {"n_landmarks": 8, "mds_dims": 4},
    "classify": {"epochs": 5},
    "train": {"n_train": 24, "epochs": 2, "batch_size": 8, "hidden": 8},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    solve_stage(config_from_dict(TINY), path)
    return path


def test_cluster_stage_writes_labels_summary_and_figure(run):
    cfg = config_from_dict(TINY)
    summary = cluster_stage(cfg, run)
    with np.load(run / "clusters.npz") as data:
        labels, index = data["labels"], data["index"]
    assert index.tolist() == list(range(12))
    assert labels.min() >= 0 and labels.max() == summary["n_clusters"] - 1
    assert summary["sizes"] == np.bincount(labels).tolist()
    assert summary["sizes"] == sorted(summary["sizes"], reverse=True)
    assert json.loads((run / "clusters.json").read_text()) == summary
    assert (run / "fig_clusters.png").stat().st_size > 10_000
    # Up to date: returned without recomputing; another criterion recomputes.
    stamp = (run / "clusters.npz").stat().st_mtime_ns
    assert cluster_stage(cfg, run) == summary
    assert (run / "clusters.npz").stat().st_mtime_ns == stamp
    other = config_from_dict({**TINY, "cluster": {**TINY["cluster"], "criterion": "mic"}})
    assert cluster_stage(other, run)["criterion"] == "mic"


def test_cluster_needs_the_solve_stage(tmp_path):
    with pytest.raises(StlsynthError, match="run the solve stage first"):
        cluster_stage(config_from_dict(TINY), tmp_path)


def test_cli_cluster(run, tmp_path):
    cmd = [sys.executable, "-m", "stlsynth", "cluster", "--run"]
    proc = subprocess.run([*cmd, str(run), "--force"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "clusters of 12 optimal trajectories" in proc.stdout
    missing = subprocess.run([*cmd, str(tmp_path / "none")], capture_output=True, text=True)
    assert missing.returncode == 2 and "config.toml does not exist" in missing.stderr


def test_classify_and_train_stages(run):
    from stlsynth.pipeline import classify_stage, train_stage
    from stlsynth.train import load_policy

    cfg = config_from_dict(TINY)
    clusters = cluster_stage(cfg, run)
    summary = classify_stage(cfg, run)
    assert summary["n_classes"] == clusters["n_clusters"] and summary["epochs"] == 5
    assert len((run / "logs" / "classifier.jsonl").read_text().splitlines()) == 5
    trained = train_stage(cfg, run)
    assert sum(trained["cluster_sizes"]) == 24
    names = {f"cluster-{c + 1}" for c in range(clusters["n_clusters"])} | {"single"}
    assert set(trained["controllers"]) == names
    for name in names:
        assert (run / "models" / f"{name}.safetensors").is_file()
        assert len((run / "logs" / f"{name}.jsonl").read_text().splitlines()) == 2
    assert trained["controllers"]["single"]["n_instances"] == 24
    # Done stages are skipped; policies rebuild from the run folder.
    stamp = (run / "models" / "single.safetensors").stat().st_mtime_ns
    assert train_stage(cfg, run)["controllers"] == trained["controllers"]
    assert (run / "models" / "single.safetensors").stat().st_mtime_ns == stamp
    policy = load_policy(run, "switching")
    assert len(policy.controllers) == clusters["n_clusters"]


def test_cli_classify_and_train(run):
    base = [sys.executable, "-m", "stlsynth"]
    for cmd in (["cluster"], ["classify"], ["train", "--controllers", "single"]):
        proc = subprocess.run([*base, *cmd, "--run", str(run)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
    assert "single: 24 instances, 2 epochs" in proc.stdout


def test_train_stage_can_fine_tune_clusters_from_the_single_controller(run, tmp_path):
    import shutil

    from stlsynth.pipeline import classify_stage, train_stage

    cfg = config_from_dict(
        {**TINY, "train": {**TINY["train"], "init_from_single": True, "finetune_epochs": 1}}
    )
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    cluster_stage(cfg, copy)
    classify_stage(cfg, copy)
    summary = train_stage(cfg, copy, controllers="clustered")
    rows = summary["controllers"]
    assert rows["single"]["epochs"] == 2 and not rows["single"]["fine_tuned_from_single"]
    tuned = [r for k, r in rows.items() if k != "single"]
    assert tuned and all(r["epochs"] == 1 and r["fine_tuned_from_single"] for r in tuned)


def test_parallel_training_gives_the_same_weights_as_serial(run, tmp_path):
    import shutil

    from safetensors.torch import load_file

    from stlsynth.pipeline import classify_stage, train_stage

    paths = {}
    for workers in (1, 2):
        cfg = config_from_dict({**TINY, "train": {**TINY["train"], "workers": workers}})
        copy = tmp_path / f"w{workers}"
        shutil.copytree(run, copy, ignore=shutil.ignore_patterns("models", "train.json"))
        cluster_stage(cfg, copy)
        classify_stage(cfg, copy)
        train_stage(cfg, copy)
        paths[workers] = copy / "models"
    names = sorted(p.name for p in paths[1].glob("*.safetensors"))
    assert names == sorted(p.name for p in paths[2].glob("*.safetensors")) and len(names) >= 3
    for name in names:
        a, b = load_file(str(paths[1] / name)), load_file(str(paths[2] / name))
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def test_refine_stage_relabels_by_the_best_controller(run, tmp_path):
    import shutil

    import torch

    from stlsynth.models import SinglePolicy, rollout
    from stlsynth.pipeline import classify_stage, evaluate_stage, refine_stage, train_stage
    from stlsynth.stl import robustness
    from stlsynth.train import checkpoint_meta, load_module, load_policy

    refine = {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 3, "keep": "last"}
    cfg = config_from_dict({**TINY, "refine": refine, "evaluate": {"n_test": 16, "cases": 2}})
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("models", "train.json"))
    cluster_stage(cfg, copy)
    classify_stage(cfg, copy)
    train_stage(cfg, copy)
    summary = refine_stage(cfg, copy)
    assert [r["round"] for r in summary["rounds"]] == [0, 1]
    round_files = sorted((copy / "models" / "refined").glob("round*-cluster-*.safetensors"))
    epochs_s = [e["wall_time"] for p in round_files for e in checkpoint_meta(p)["log"]]
    assert round_files and summary["controllers_train_time_s"] == pytest.approx(sum(epochs_s))
    assert all(sum(r["label_counts"]) == 24 for r in summary["rounds"])
    policy = load_policy(copy, "refined")
    # The last labels are the argmax of the refined controllers' exact robustness,
    # recomputed here one controller at a time.
    sc = cfg.scenario.build()
    inst = sc.instances(cfg.train.seed, "train", range(cfg.train.n_train))
    p = torch.as_tensor(inst.params, dtype=torch.float32)
    with torch.no_grad():
        rho = torch.stack(
            [
                robustness(
                    sc.spec(p),
                    rollout(sc.system, SinglePolicy(c), inst.x0, inst.params, sc.horizon)[0],
                )
                for c in policy.controllers
            ],
            -1,
        )
        cost = torch.stack(
            [
                sc.control_cost(
                    rollout(sc.system, SinglePolicy(c), inst.x0, inst.params, sc.horizon)[1]
                )
                for c in policy.controllers
            ],
            -1,
        )
    counts = np.bincount(rho.argmax(-1).numpy(), minlength=len(policy.controllers)).tolist()
    assert summary["rounds"][-1]["label_counts"] == counts
    # The classifier's labels: the satisfying controller of lowest objective, else the most
    # robust one, computed here instance by instance.
    final = []
    for r_i, c_i in zip(rho.tolist(), cost.tolist()):
        ok = [j for j in range(len(r_i)) if r_i[j] > 0]
        if ok:
            final.append(min(ok, key=lambda j: -r_i[j] + sc.gamma * c_i[j]))
        else:
            final.append(max(range(len(r_i)), key=lambda j: r_i[j]))
    assert summary["label"] == "objective"
    assert summary["final_label_counts"] == np.bincount(final, minlength=len(counts)).tolist()
    assert summary["rounds"][-1]["best_satisfied"] == pytest.approx(
        (rho.max(-1).values > 0).float().mean().item()
    )
    # Refined controllers were fine-tuned: they differ from the train stage's.
    first = load_module(copy / "models" / "cluster-1.safetensors")[0]
    if summary["rounds"][0]["label_counts"][0]:
        assert not torch.equal(first.out.weight, policy.controllers[0].out.weight)
    stamp = (copy / "models" / "refined" / "classifier.safetensors").stat().st_mtime_ns
    assert refine_stage(cfg, copy) == summary
    assert (copy / "models" / "refined" / "classifier.safetensors").stat().st_mtime_ns == stamp
    assert "clustered_refined" in evaluate_stage(cfg, copy)["metrics"]
    # Raising the rounds keeps the rounds already done.
    done = sorted((copy / "models" / "refined").glob("round1-*.safetensors"))
    stamps = [p.stat().st_mtime_ns for p in done]
    more = config_from_dict(
        {**TINY, "refine": {**refine, "rounds": 2}, "evaluate": {"n_test": 16, "cases": 2}}
    )
    assert len(refine_stage(more, copy)["rounds"]) == 3
    assert done and [p.stat().st_mtime_ns for p in done] == stamps
    # keep = "best": the latest round whose best controller serves the most instances, and
    # the refined policy is made of that round's controllers.
    best = config_from_dict(
        {
            **TINY,
            "refine": {**refine, "rounds": 2, "keep": "best"},
            "evaluate": {"n_test": 16, "cases": 2},
        }
    )
    kept = refine_stage(best, copy)
    served = [r["best_satisfied"] for r in kept["rounds"]]
    assert kept["kept_round"] == max(i for i, v in enumerate(served) if v == max(served))
    with torch.no_grad():
        rho = torch.stack(
            [
                robustness(
                    sc.spec(p),
                    rollout(sc.system, SinglePolicy(c), inst.x0, inst.params, sc.horizon)[0],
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
            "refine": {**refine, "rounds": 2, "keep": "best"},
            "evaluate": {"n_test": 16, "cases": 2, "simulate_pool": "rounds"},
        }
    )
    ev = evaluate_stage(pooled, copy)
    files = sorted((copy / "models").glob("cluster-*.safetensors")) + sorted(
        (copy / "models" / "refined").glob("round*-cluster-*.safetensors")
    )
    assert ev["simulate_pool"] == "rounds"
    assert ev["simulate_pools"]["clustered_refined_simulate"] == len(files)
    assert len(files) > len(policy.controllers)
    test = sc.instances(pooled.evaluate.seed, "test", range(16))
    tp = torch.as_tensor(test.params, dtype=torch.float32)
    rho_f, cost_f = [], []
    with torch.no_grad():
        for f in files:
            ctl = SinglePolicy(load_module(f)[0])
            X, U = rollout(sc.system, ctl, test.x0, test.params, sc.horizon)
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
        X, _ = rollout(sc.system, kept_sim, test.x0, test.params, sc.horizon, spec=sc.spec(tp))
    kept_ok = robustness(sc.spec(tp), X).numpy() > 0
    assert (arrays["clustered_refined_simulate.robustness"] > 0)[kept_ok].all()
    with pytest.raises(ConfigError, match="has no classifier"):
        load_policy(copy, "refined_rounds", rounds=2)
    with pytest.raises(ConfigError, match="simulate_pool must be kept or rounds"):
        config_from_dict({**TINY, "evaluate": {"simulate_pool": "all"}})
    # Disabled, the stage does nothing.
    assert refine_stage(config_from_dict(TINY), copy) == {}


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


# ------------------------------------------------------- integrity of the run folder's files

REFINE = {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 3, "keep": "last"}
FULL = {**TINY, "refine": REFINE, "evaluate": {"n_test": 16, "cases": 2}}
OTHER_SOLVE = {**TINY, "solve": {**TINY["solve"], "batched": {"iterations": 31}}}
STLSYNTH = [sys.executable, "-m", "stlsynth"]


@pytest.fixture(scope="module")
def full(run, tmp_path_factory):
    """A copy of ``run`` with every stage done under FULL (copy it before changing it)."""
    path = tmp_path_factory.mktemp("full") / "run"
    shutil.copytree(run, path, ignore=shutil.ignore_patterns("models", "logs", "train.json"))
    cfg = config_from_dict(FULL)
    for stage in (cluster_stage, classify_stage, train_stage, refine_stage, evaluate_stage):
        stage(cfg, path)
    return path


def _copy(folder, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    return copy


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


# The artifact, the stage that reads it first (with its options), and whether the report
# reads it.
READERS = [
    ("optimal.npz", cluster_stage, {"force": True}, True),
    ("clusters.npz", classify_stage, {"force": True}, False),
    ("clusters.json", cluster_stage, {}, True),
    ("classify.json", classify_stage, {}, True),
    ("train.json", train_stage, {}, True),
    ("refine.json", refine_stage, {}, True),
    ("evaluate.json", evaluate_stage, {}, True),
    ("evaluate.npz", evaluate_stage, {}, True),
    ("logs/single.jsonl", report_stage, {}, True),
]


@pytest.mark.parametrize(("name", "reader", "options", "reported"), READERS)
def test_a_truncated_artifact_is_refused_naming_it_and_deleting_it_recovers(
    full, tmp_path, name, reader, options, reported
):
    copy = _copy(full, tmp_path)
    cfg = config_from_dict(FULL)
    path = copy / name
    _truncate(path)
    with pytest.raises(StlsynthError) as err:
        reader(cfg, copy, **options)
    message = str(err.value)
    assert message.startswith(f"{path} does not match the SHA-256") and "\n" not in message
    assert "delete the file" in message and "--" not in message
    if reported:
        with pytest.raises(StlsynthError, match=f"^{path} does not match"):
            report_stage(cfg, copy)
    path.unlink()
    assert run_all(cfg, copy).is_file()  # the stages redo what is missing, then report


def test_recomputing_the_stage_recovers_a_damaged_summary(full, tmp_path):
    copy = _copy(full, tmp_path)
    cfg = config_from_dict(FULL)
    for name in ("clusters.json", "classify.json", "train.json", "evaluate.json"):
        _truncate(copy / name)
    assert cluster_stage(cfg, copy, force=True)["config_hash"]
    assert classify_stage(cfg, copy, force=True)["epochs"] == 5
    assert set(train_stage(cfg, copy, force=True)["controllers"]) >= {"single", "cluster-1"}
    assert "clustered_refined" in evaluate_stage(cfg, copy, force=True)["metrics"]
    assert report_stage(cfg, copy).is_file()


def test_cli_refuses_a_truncated_summary_in_one_line(full, tmp_path):
    copy = _copy(full, tmp_path)
    _truncate(copy / "clusters.json")
    config = tmp_path / "full.toml"
    config.write_text(dump_config(config_from_dict(FULL)))
    for command in ("cluster", "report"):
        proc = subprocess.run(
            [*STLSYNTH, command, "--run", str(copy), "--config", str(config)],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 2, command
        [line] = proc.stderr.strip().splitlines()
        assert line.startswith(f"stlsynth: error: {copy / 'clusters.json'} does not match")


def test_refused_solve_keeps_config_toml_and_cluster_still_uses_it(run, tmp_path):
    copy = _copy(run, tmp_path)
    cluster_stage(config_from_dict(TINY), copy)
    before = (copy / "config.toml").read_bytes()
    other = tmp_path / "other.toml"
    other.write_text(dump_config(config_from_dict(OTHER_SOLVE)))
    proc = subprocess.run(
        [*STLSYNTH, "solve", "--config", str(other), "--out", str(copy)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "holds shards for another configuration" in proc.stderr
    assert (copy / "config.toml").read_bytes() == before
    # Up to date under the run's own configuration: the CLI recomputes nothing.
    stamp = (copy / "clusters.npz").stat().st_mtime_ns
    proc = subprocess.run([*STLSYNTH, "cluster", "--run", str(copy)], capture_output=True)
    assert proc.returncode == 0, proc.stderr
    assert (copy / "clusters.npz").stat().st_mtime_ns == stamp


def test_cluster_refuses_an_optimal_set_of_another_configuration(run):
    with pytest.raises(StlsynthError, match=r"optimal\.npz was computed for another config"):
        cluster_stage(config_from_dict(OTHER_SOLVE), run, force=True)


def test_classify_refuses_clusters_of_another_clustering(run, tmp_path):
    copy = _copy(run, tmp_path)
    cluster_stage(config_from_dict(TINY), copy)
    classify_stage(config_from_dict(TINY), copy)
    before = {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()}
    other = config_from_dict({**TINY, "cluster": {**TINY["cluster"], "criterion": "mic"}})
    with pytest.raises(StlsynthError, match=r"clusters\.npz was computed for another config"):
        classify_stage(other, copy)
    # Refused, it changed nothing (the classifier of the other configuration included).
    assert {p: p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()} == before
