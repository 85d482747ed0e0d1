"""The command line: check-spec output, and one-line errors with exit status 2."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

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


def _strict_json(text):
    def refuse(name):
        raise AssertionError(f"{name} is not JSON")

    return [json.loads(line, parse_constant=refuse) for line in text.splitlines()]


def test_check_spec_reads_a_csv_first_row_after_a_bom_as_data(tmp_path, capsys):
    path = tmp_path / "b.csv"
    path.write_bytes(b"\xef\xbb\xbf-1,0\n5,0\n5,0\n")
    assert main(["check-spec", "x[0] > 0", "--signal", str(path), "--json"]) == 0
    assert _strict_json(capsys.readouterr().out) == [
        {"signal": 0, "robustness": -1.0, "satisfied": False}
    ]


def test_check_spec_json_writes_a_non_finite_robustness_as_null_and_text(
    signal_file, capsys, monkeypatch
):
    import stlsynth.stl

    values = torch.tensor([float("inf"), float("-inf"), float("nan"), 0.25], dtype=torch.float64)
    monkeypatch.setattr(stlsynth.stl, "robustness", lambda *args, **kwargs: values)
    assert main(["check-spec", "x[0] > 0", "--signal", str(signal_file), "--json"]) == 0
    out = capsys.readouterr().out
    assert "Infinity" not in out and "NaN" not in out
    assert _strict_json(out) == [
        {"signal": 0, "robustness": None, "satisfied": True, "robustness_text": "inf"},
        {"signal": 1, "robustness": None, "satisfied": False, "robustness_text": "-inf"},
        {"signal": 2, "robustness": None, "satisfied": False, "robustness_text": "nan"},
        {"signal": 3, "robustness": 0.25, "satisfied": True},
    ]


@pytest.mark.parametrize(
    ("formula", "text"), [("F[0,3] G[2,2] x[0] > 0", "inf"), ("G[0,3] F[2,2] x[0] > 0", "-inf")]
)
def test_check_spec_json_stays_strict_when_a_window_lies_past_the_end(
    tmp_path, capsys, formula, text
):
    path = tmp_path / "s.csv"
    path.write_text("1\n1\n1\n1\n")  # T = 3: G[2,2] at step 2 looks at step 4
    status = main(["check-spec", formula, "--signal", str(path), "--json"])
    out, err = capsys.readouterr()
    if status == 0:  # the evaluator gives an infinite robustness ...
        row = {"signal": 0, "robustness": None, "satisfied": text == "inf"}
        assert _strict_json(out) == [{**row, "robustness_text": text}]
    else:  # ... or refuses the signal as too short
        assert status == 2 and out == ""
        assert err.startswith("stlsynth: error: ") and err.count("\n") == 1


def _npz_bytes():
    buffer = io.BytesIO()
    np.savez(buffer, x=np.zeros((3, 2)))
    return buffer.getvalue()


def _npy_bytes(array, allow_pickle=False):
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def _huge_header_npy():
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, 2), }"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 32


_BAD_SIGNALS = [
    ("s.csv", b"-1,0,\n5,0,\n", "line 1, column 3: empty cell"),
    ("s.csv", b"-1,\n5,0\n", "line 1, column 2: empty cell"),
    ("s.csv", b"-1,\x000\n5,0\n", "line 1, column 2: a NUL byte"),
    ("s.csv", b"x,y\n1,\xff\n", "line 2: not UTF-8 text"),
    ("s.csv", b"x,y\n1,nan\n", "line 2, column 2: 'nan' is not a finite number"),
    ("s.csv", b"x,y\n1,2,3\n", "line 2 has 3 columns but line 1 has 2"),
    ("s.csv", b"", "holds no data rows"),
    ("s.npy", b"", "is empty"),
    ("s.npy", _npz_bytes(), "is a zip archive"),
    ("s.npy", _huge_header_npy(), "declares shape (1000000000000, 2)"),
    ("s.npy", _npy_bytes(np.ones((3, 2)) + 1j), "complex"),
    ("s.npy", _npy_bytes(np.array([[0, "a"]], dtype=object), True), "Python objects"),
    ("s.npy", _npy_bytes(np.array([[0.0, np.inf]])), "at step 0, component 1"),
    ("s.npy", _npy_bytes(np.zeros(3)), "expected (T+1, n) or (B, T+1, n)"),
    ("s.txt", b"1,2\n", "must end in .npy or .csv"),
]


@pytest.mark.parametrize(("name", "content", "match"), _BAD_SIGNALS)
def test_check_spec_bad_signal_file_is_one_error_line_with_status_2(
    tmp_path, capsys, name, content, match
):
    path = tmp_path / name
    path.write_bytes(content)
    assert main(["check-spec", "x[0] > 0", "--signal", str(path), "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith(f"stlsynth: error: signal file {str(path)!r}")
    assert err.count("\n") == 1 and match in err


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["F[0,2 x[0] > 1"], "line 1, column 7"),
        (["x[0] >"], "line 1"),
        (["F x[5] > 1"], "reads component 5"),
        (["x[0] > 0", "--temperature", "nan"], "temperature"),
        (["x[0] > 0", "--temperature", "-1"], "temperature"),
    ],
)
def test_check_spec_bad_formula_or_option_is_one_error_line_with_status_2(
    signal_file, capsys, argv, match
):
    assert main(["check-spec", *argv, "--signal", str(signal_file)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("stlsynth: error: ")
    assert err.count("\n") == 1 and match in err


@pytest.mark.parametrize("kind", ["missing", "directory", "unreadable"])
def test_check_spec_signal_path_that_cannot_be_read_is_one_error_line(
    tmp_path, capsys, monkeypatch, kind
):
    path = tmp_path / "s.npy"
    if kind == "directory":
        path.mkdir()
    elif kind == "unreadable":
        path.write_bytes(_npy_bytes(np.zeros((2, 1))))
        original = Path.open

        def refuse(self, *args, **kwargs):
            if self == path:
                raise PermissionError(13, "Permission denied", str(self))
            return original(self, *args, **kwargs)

        monkeypatch.setattr(Path, "open", refuse)
    assert main(["check-spec", "x[0] > 0", "--signal", str(path)]) == 2
    out, err = capsys.readouterr()
    expected = {
        "missing": "does not exist",
        "directory": "is a directory, not a file",
        "unreadable": "cannot be read: Permission denied",
    }[kind]
    assert out == "" and err == f"stlsynth: error: signal file {str(path)!r} {expected}\n"


@pytest.mark.parametrize(
    "argv", [["solve", "--out", "", "--n", "1"], ["run", "--out", "  "], ["train", "--run", ""]]
)
def test_an_empty_run_folder_is_one_line_with_status_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must name a run folder" in err[0]
    assert not any(tmp_path.iterdir())
