"""The report reads every artifact through the run folder's ledger: a file changed after it
was recorded is refused in one line naming it, by the library functions themselves (not
only by the report stage), before any figure or the report is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlsynth.config import config_from_dict
from stlsynth.errors import StlsynthError
from stlsynth.report import draw_figures, read_figure_inputs, read_results, write_report
from stlsynth.rundir import write_artifact, write_npz_artifact
from stlsynth.scenarios import build_scenario

from .run_folder import RUN, run_folder

LOG = b'{"epoch": 0, "satisfied": 0.25}\n{"epoch": 1, "satisfied": 0.5}\n'


def _with_flights_and_a_log(path: Path) -> Path:
    """:func:`run_folder` with a recorded ``flown.npz`` and epoch log."""
    run_folder(path)
    write_artifact(path, "logs/single.jsonl", LOG)
    flights = {"params": np.zeros((2, 3, 3)), "clustered_backup.X": np.zeros((2, 26, 4))}
    write_npz_artifact(path, "flown.npz", flights)
    return path


def _flip(path: Path) -> None:
    """Change one byte of ``path`` (after the ledger recorded its SHA-256)."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_the_figure_inputs_are_read_as_recorded(tmp_path):
    run = _with_flights_and_a_log(tmp_path)
    inputs = read_figure_inputs(run)
    assert inputs.logs == {
        "single": [{"epoch": 0, "satisfied": 0.25}, {"epoch": 1, "satisfied": 0.5}]
    }
    assert inputs.environment.ndim == 2 and len(inputs.rollouts["params"]) == 40
    assert inputs.flights is not None and inputs.flights["clustered_backup.X"].shape == (2, 26, 4)


@pytest.mark.parametrize(
    ("name", "stage"),
    [
        ("optimal.npz", "solve"),
        ("evaluate.npz", "evaluate"),
        ("flown.npz", "evaluate"),
        ("logs/single.jsonl", "train"),
        ("classify.json", "classify"),
        ("evaluate.json", "evaluate"),
    ],
)
def test_write_report_refuses_an_artifact_changed_after_it_was_recorded(tmp_path, name, stage):
    run = _with_flights_and_a_log(tmp_path)
    _flip(run / name)
    with pytest.raises(StlsynthError) as info:
        write_report(config_from_dict(RUN), run)
    message = str(info.value)
    assert message == (
        f"{run / name} does not match the SHA-256 recorded when the {stage} stage wrote it "
        f"(changed or damaged): recompute the {stage} stage or delete the file"
    )
    assert not (run / "report.md").exists()
    assert not any(run.glob("fig_*")), "a figure was drawn from the run before the refusal"


@pytest.mark.parametrize("name", ["optimal.npz", "evaluate.npz", "flown.npz", "logs/single.jsonl"])
def test_draw_figures_refuses_a_changed_input_before_drawing(tmp_path, name):
    run = _with_flights_and_a_log(tmp_path)
    _flip(run / name)
    config = config_from_dict(RUN)
    with pytest.raises(StlsynthError, match="does not match the SHA-256 recorded") as info:
        draw_figures(config, build_scenario(config.scenario), run)
    assert "\n" not in str(info.value)
    assert not any(run.glob("fig_*"))


def test_read_results_refuses_a_changed_optimal_set(tmp_path):
    run = run_folder(tmp_path)
    _flip(run / "optimal.npz")
    with pytest.raises(StlsynthError, match=r"optimal\.npz does not match the SHA-256"):
        read_results(run, refine=True)


def test_an_artifact_the_ledger_never_recorded_is_refused(tmp_path):
    run = _with_flights_and_a_log(tmp_path)
    (run / "logs" / "cluster-1.jsonl").write_bytes(LOG)  # written by hand
    with pytest.raises(StlsynthError, match=r"cluster-1\.jsonl has no recorded SHA-256"):
        write_report(config_from_dict(RUN), run)
