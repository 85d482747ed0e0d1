"""Exporting the policies of a run folder (stlsynth.stages.export.export_run and the CLI)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch

from stlsynth.config import config_from_dict
from stlsynth.models import rollout
from stlsynth.scenarios import build_scenario
from stlsynth.stages import classify, cluster, load_policy, train
from stlsynth.stages.keys import stage_key

from .tiny import STLSYNTH, TINY, copy_folder

ort = pytest.importorskip("onnxruntime")
export = pytest.importorskip("stlsynth.export")


@pytest.fixture(scope="module")
def trained(solved, tmp_path_factory):
    path = copy_folder(solved, tmp_path_factory.mktemp("export"))
    cfg = config_from_dict(TINY)
    for stage in (cluster, classify, train):
        stage.run(cfg, path)
    return path


def test_cli_export_writes_the_clustered_policy_that_onnxruntime_runs_as_torch_does(trained):
    proc = subprocess.run(
        [*STLSYNTH, "export", "--run", str(trained), "--policy", "clustered"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    path = trained / "clustered.onnx"
    assert proc.stdout.strip() == str(path)
    cfg = config_from_dict(TINY)
    scenario = build_scenario(cfg.scenario)
    meta = export.read_metadata(path)
    assert meta["config_hash"] == stage_key(cfg, "train") and meta["policy"] == "clustered"
    assert meta["spec"] == scenario.spec_text() and json.loads(meta["horizon"]) == 25
    assert json.loads(meta["u_max"]) == [float(v) for v in scenario.system.u_max]
    policy = load_policy(trained, "clustered")
    inst = scenario.sample(50, np.random.default_rng(9))
    x0 = torch.as_tensor(inst.x0, dtype=torch.float32)
    params = torch.as_tensor(inst.params, dtype=torch.float32)
    with torch.no_grad():
        X, U = rollout(policy, scenario.system, x0, params, scenario.horizon)
    session = ort.InferenceSession(str(path))
    state = np.zeros((50, int(meta["state_size"])), np.float32)
    for k in range(scenario.horizon):
        feed = {"x": X[:, k].numpy(), "environment": params.numpy(), "state": state}
        u, state = session.run(None, feed)
        np.testing.assert_allclose(u, U[:, k].numpy(), rtol=0, atol=1e-5)


def test_cli_export_of_a_policy_the_run_lacks_is_one_line_with_status_2(trained, tmp_path):
    out = tmp_path / "r.onnx"
    cmd = [*STLSYNTH, "export", "--run", str(trained), "--policy", "refined", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr and not out.exists()
    assert "does not exist: run the refine stage first" in proc.stderr


def test_export_run_refuses_a_checkpoint_changed_after_it_was_written(trained, tmp_path):
    from stlsynth.errors import StlsynthError
    from stlsynth.stages.export import export_run

    copy = copy_folder(trained, tmp_path, without=("*.onnx",))
    checkpoint = copy / "models" / "classifier.safetensors"
    data = bytearray(checkpoint.read_bytes())
    data[-8] ^= 0xFF  # a weight, well past the header
    checkpoint.write_bytes(bytes(data))
    with pytest.raises(StlsynthError, match=r"classifier\.safetensors") as info:
        export_run(copy, "clustered")
    assert "\n" not in str(info.value)
    assert not (copy / "clustered.onnx").exists()


def test_export_run_names_an_unknown_policy(trained):
    from stlsynth.errors import StlsynthError
    from stlsynth.stages.export import export_run

    with pytest.raises(StlsynthError, match=r"^policy must be one of single, clustered, refined"):
        export_run(trained, "ensemble")
