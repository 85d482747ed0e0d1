"""write_report: a whole report says what the report said before it was split into
sections, and a missing or malformed result is named in one line."""

from __future__ import annotations

import json
import re

import pytest

from stlsynth.config import config_from_dict
from stlsynth.errors import StlsynthError
from stlsynth.report import write_report
from stlsynth.rundir import write_json_artifact

from .run_folder import DATA, RUN, run_folder


def _facts(text: str) -> list[str]:
    """The headings and the numbers of a markdown text, in order (whitespace ignored)."""
    facts = []
    for line in text.splitlines():
        if line.startswith("#"):
            facts.append(" ".join(line.split()))
        facts += re.findall(r"-?\d+(?:\.\d+)?|\bnan\b|\binf\b", line)
    return facts


def _without_section(text: str, heading: str) -> str:
    """``text`` without the section that starts with the line ``heading``."""
    head, found, rest = text.partition(heading + "\n")
    assert found, heading
    return head + rest[rest.index("\n## ") + 1 :]


def test_the_report_says_what_the_single_template_report_said(tmp_path):
    run = run_folder(tmp_path / "report_run")
    text = write_report(config_from_dict(RUN), run).read_text()
    before = (DATA / "report_before.md").read_text()
    # The per-cluster table is new; every other heading and number is as before.
    assert _facts(_without_section(text, "## Per cluster")) == _facts(before)
    assert "| 3 | 32 | 0.031 / -3.637 | 0.031 / -2.683 |" in text
    for figure in ("fig_environment.png", "fig_trajectories.png", "fig_training.png"):
        assert (run / figure).stat().st_size > 1000, figure


def test_the_facts_of_a_report_are_its_headings_and_numbers():
    assert _facts("## Table V\n| 0.25 [0.1, 0.5] | nan |\nround 2: -3 s") == [
        "## Table V",
        "0.25",
        "0.1",
        "0.5",
        "nan",
        "2",
        "-3",
    ]


def test_write_report_names_the_missing_results(tmp_path):
    run = run_folder(tmp_path)
    (run / "train.json").unlink()
    (run / "evaluate.npz").unlink()
    with pytest.raises(StlsynthError, match=r"lacks train\.json, evaluate\.npz: run the earlier"):
        write_report(config_from_dict(RUN), run)


def test_write_report_refuses_a_malformed_result_naming_the_field(tmp_path):
    run = run_folder(tmp_path)
    data = json.loads((run / "classify.json").read_text())
    del data["val_accuracy"]
    write_json_artifact(run, "classify.json", data)
    with pytest.raises(StlsynthError, match=r"classify\.json: field 'val_accuracy' is missing"):
        write_report(config_from_dict(RUN), run)
