"""stlsynth as users install it: the wheel, in a fresh virtual environment outside the
repository, runs the built-in quick experiment (shrunk by overrides) end to end.

Slow (it installs every dependency into a new environment); ``.ci/run`` runs it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The quick experiment, small enough to run in a minute.
TINY = [
    "solve.n=12", "solve.workers=1", "solve.batched.iterations=30",
    "cluster.n_landmarks=8", "cluster.mds_dims=4", "classify.epochs=5",
    "train.n_train=24", "train.epochs=2", "train.batch_size=8", "train.hidden=8",
    "train.workers=1", "train.compile=false", "refine.rounds=1", "refine.epochs=1",
    "refine.classifier_epochs=3", "evaluate.n_test=16", "evaluate.cases=2",
]  # fmt: skip


def _run(argv: list[str], cwd: Path, env: dict[str, str], timeout: int) -> str:
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{argv[:3]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.mark.slow
def test_the_wheel_installed_in_a_fresh_environment_runs_the_quick_experiment(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env |= {"OMP_WAIT_POLICY": "passive", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist)], ROOT, env, 600)
    (wheel,) = dist.glob("stlsynth-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "stlsynth/configs/quick.toml" in names and "stlsynth/py.typed" in names
    assert not any(n.startswith(("tests/", "configs/", "docs/")) for n in names)

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env, 300)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    _run([*pip, "-c", str(ROOT / "constraints.txt"), str(wheel)], tmp_path, env, 1500)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    stlsynth = str(venv / "bin" / "stlsynth")
    where = _run([str(venv / "bin" / "python"), "-c", "import stlsynth; print(stlsynth.__file__)"],
                 elsewhere, env, 120)  # fmt: skip
    assert Path(where.strip()).is_relative_to(venv)
    assert "quick" in _run([stlsynth, "configs"], elsewhere, env, 120)
    overrides = [arg for key in TINY for arg in ("--set", key)]
    out = _run([stlsynth, "run", "--config", "quick", "--out", "runs/q", *overrides],
               elsewhere, env, 1200)  # fmt: skip
    run = elsewhere / "runs" / "q"
    assert "report: " in out and (run / "report.md").is_file()
    metrics = json.loads((run / "evaluate.json").read_text())["metrics"]
    assert {"single", "clustered"} <= set(metrics)
    for row in metrics.values():
        assert 0.0 <= row["accuracy"] <= 1.0
