"""The command line: check-spec output, and one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from stlsynth.cli import main


@pytest.fixture
def signal_file(tmp_path):
    path = tmp_path / "sig.npy"
    np.save(path, np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 1.0]]))
    return path


def test_check_spec_prints_robustness_and_satisfaction(signal_file, capsys):
    assert main(["check-spec", "F[0,2] x[0] > 2.5", "--signal", str(signal_file)]) == 0
    out = capsys.readouterr().out
    assert "robustness = 0.5, satisfied" in out


def test_check_spec_csv_with_header_json_and_smooth(tmp_path, capsys):
    path = tmp_path / "sig.csv"
    path.write_text("p1,p2\n0,0\n1,2\n3,1\n")
    assert main(["check-spec", "G x[1] > 0.5", "--signal", str(path), "--json"]) == 0
    row = json.loads(capsys.readouterr().out.strip())
    assert row == {"signal": 0, "robustness": -0.5, "satisfied": False}
    assert main(["check-spec", "F x[0] > 0", "--signal", str(path), "--temperature", "1"]) == 0
    out = capsys.readouterr().out
    expected = np.log(np.exp(0.0) + np.exp(1.0) + np.exp(3.0))
    assert f"= {expected:.6g}" in out


def test_batch_of_signals(tmp_path, capsys):
    path = tmp_path / "batch.npy"
    np.save(path, np.stack([np.ones((4, 1)), -np.ones((4, 1))]))
    assert main(["check-spec", "G x[0] > 0", "--signal", str(path)]) == 0
    assert "satisfied: 1 of 2" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["check-spec", "F[0,2 x[0] > 1", "--signal", "SIG"], "line 1, column 7"),
        (["check-spec", "F x[5] > 1", "--signal", "SIG"], "reads component 5"),
        (["check-spec", "F x[0] > 1", "--signal", "missing.npy"], "does not exist"),
        (["check-spec", "F x[0] > 1", "--signal", "SIG", "--temperature", "0"], "temperature"),
        (["check-spec", "F x[0] > 1"], "--signal"),
        (["nope"], "invalid choice"),
    ],
)
def test_errors_are_one_line_with_status_2(argv, match, signal_file):
    argv = [str(signal_file) if a == "SIG" else a for a in argv]
    proc = subprocess.run(
        [sys.executable, "-m", "stlsynth", *argv], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("stlsynth") and match in lines[0]
