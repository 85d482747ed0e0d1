"""The stages composed (``stlsynth.stages``): the pipeline's order, ``run`` and the command
line built from the stage list, a new stage registered in one line; the integrity of the
run folder across stages (a damaged artifact refused by the stage that reads it, naming
it, and recovered from)."""

from __future__ import annotations

import json
import subprocess

import pytest

import stlsynth
import stlsynth.cli
import stlsynth.stages
from stlsynth.cli import build_parser, main
from stlsynth.config import config_from_dict, dump_config
from stlsynth.errors import StlsynthError
from stlsynth.results import (
    ClassifyResult,
    ClusterResult,
    EvaluateResult,
    RefineResult,
    TrainResult,
)
from stlsynth.rundir import RunDir
from stlsynth.stages import (
    ORDER,
    PIPELINE,
    Stage,
    classify,
    cluster,
    evaluate,
    refine,
    report,
    stage,
    train,
)
from stlsynth.stages.keys import key_steps

from .tiny import FULL, STLSYNTH, copy_folder

# --------------------------------------------------------------------------- composition


def test_the_pipeline_runs_the_keyed_stages_in_their_order_then_the_report():
    keyed = [name for name, _ in key_steps() if name in ORDER]  # less the stages' parts
    assert [s.name for s in PIPELINE] == keyed == list(ORDER)
    assert [s.name for s in PIPELINE] == [stlsynth.stages.__dict__[n].STAGE.name for n in ORDER]
    assert stage("train") is train.STAGE
    with pytest.raises(ValueError, match=r"unknown stage 'nope' \(known: solve, cluster,"):
        stage("nope")


def test_every_stage_has_a_sub_command_with_its_options(capsys):
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["nope"])
    commands = ["check-spec", "check-scenario", "configs", *ORDER, "run", "export"]
    choices = ", ".join(repr(n) for n in commands)
    assert f"(choose from {choices})" in capsys.readouterr().err
    args = parser.parse_args(["train", "--run", "r", "--controllers", "single", "--force"])
    assert (args.run, args.config, args.controllers, args.force) == ("r", None, "single", True)
    args = parser.parse_args(["solve", "--out", "r", "--n", "3", "--ray-address", "a"])
    assert (args.out, args.n, args.ray_address, args.solver) == ("r", 3, "a", None)
    with pytest.raises(SystemExit):
        parser.parse_args(["report", "--run", "r", "--force"])  # the report has no --force
    assert "unrecognized arguments: --force" in capsys.readouterr().err


def _counting_stage(calls):
    """A stage of the test's own, which records its calls and returns its ``times``."""

    def run(config, rundir, *, force=False, progress=None, times=1):
        calls.append((RunDir(rundir), force, times))
        return times

    return Stage(
        name="count",
        help="count the calls",
        run=run,
        describe=lambda result, config, rundir: f"counted {result} in {rundir}",
        arguments=(stlsynth.stages.Argument("--times", "how many", int, default=1),),
    )


def test_a_stage_added_to_the_pipeline_runs_in_run_and_gets_a_sub_command(
    tmp_path, monkeypatch, capsys
):
    calls = []
    counting = _counting_stage(calls)
    # Registering a stage is one entry of the stage list; nothing else changes.
    monkeypatch.setattr(stlsynth.stages, "PIPELINE", (counting,))
    monkeypatch.setattr(stlsynth.cli, "PIPELINE", (counting,))
    results = stlsynth.run(config_from_dict(FULL), tmp_path / "r", force=True)
    assert dict(results) == {"count": 1} and calls == [(RunDir(tmp_path / "r"), True, 1)]
    (tmp_path / "r" / "config.toml").write_text(dump_config(config_from_dict(FULL)))
    assert main(["count", "--run", str(tmp_path / "r"), "--times", "3"]) == 0
    assert capsys.readouterr().out == f"counted 3 in {tmp_path / 'r'}\n"
    assert calls[-1] == (RunDir(tmp_path / "r"), False, 3)


def test_stlsynth_run_is_the_stages_run():
    assert stlsynth.run is stlsynth.stages.run
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = stlsynth.nothing


# ------------------------------------------------------- integrity of the run folder's files


@pytest.fixture(scope="module")
def full(solved, tmp_path_factory):
    """A copy of ``solved`` with every stage done under FULL (copy it before changing it)."""
    path = copy_folder(solved, tmp_path_factory.mktemp("full"))
    results = stlsynth.stages.run(config_from_dict(FULL), path)
    assert list(results) == list(ORDER)
    return path


def test_run_returns_every_stage_result_found_where_the_run_folder_says(full):
    results = stlsynth.stages.run(config_from_dict(FULL), full)  # all done: read back
    rundir = RunDir(full)
    typed = {
        "cluster": ClusterResult,
        "classify": ClassifyResult,
        "train": TrainResult,
        "refine": RefineResult,
        "evaluate": EvaluateResult,
    }
    for name, cls in typed.items():
        assert isinstance(results[name], cls)
        # As JSON text: NaN (a mean over no jointly satisfied instance) is not equal to NaN.
        written = rundir.read_json(rundir.summary(name))
        assert json.dumps(results[name].to_json()) == json.dumps(written)
    assert results["report"] == rundir.report and rundir.report.is_file()
    assert len(results["solve"]) == 12


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


# The artifact, the stage that reads it first (with its options), and whether the report
# reads it.
READERS = [
    ("optimal.npz", cluster.run, {"force": True}, True),
    ("clusters.npz", classify.run, {"force": True}, False),
    ("clusters.json", cluster.run, {}, True),
    ("classify.json", classify.run, {}, True),
    ("train.json", train.run, {}, True),
    ("refine.json", refine.run, {}, True),
    ("evaluate.json", evaluate.run, {}, True),
    ("evaluate.npz", evaluate.run, {}, True),
    ("logs/single.jsonl", report.run, {}, True),
]


@pytest.mark.parametrize(("name", "reader", "options", "reported"), READERS)
def test_a_truncated_artifact_is_refused_naming_it_and_deleting_it_recovers(
    full, tmp_path, name, reader, options, reported
):
    copy = copy_folder(full, tmp_path)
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
            report.run(cfg, copy)
    path.unlink()
    # The stages redo what is missing, then report.
    assert stlsynth.stages.run(cfg, copy)["report"].is_file()


def test_recomputing_the_stage_recovers_a_damaged_summary(full, tmp_path):
    copy = copy_folder(full, tmp_path)
    cfg = config_from_dict(FULL)
    for name in ("clusters.json", "classify.json", "train.json", "evaluate.json"):
        _truncate(copy / name)
    assert cluster.run(cfg, copy, force=True).config_hash
    assert classify.run(cfg, copy, force=True).epochs == 5
    assert set(train.run(cfg, copy, force=True).controllers) >= {"single", "cluster-1"}
    assert "clustered_refined" in evaluate.run(cfg, copy, force=True).metrics
    assert report.run(cfg, copy).is_file()


def test_cli_refuses_a_truncated_summary_in_one_line(full, tmp_path):
    copy = copy_folder(full, tmp_path)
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


def test_report_refuses_an_evaluation_of_another_configuration(full, tmp_path):
    copy = copy_folder(full, tmp_path)
    other = config_from_dict({**FULL, "evaluate": {"n_test": 15, "cases": 2}})
    with pytest.raises(
        StlsynthError,
        match=r"evaluate\.json was computed for another config.*"
        r"recompute the evaluate stage for this one$",
    ):
        report.run(other, copy)


@pytest.mark.parametrize("name", ORDER)
def test_a_stage_called_from_python_checks_its_configuration_before_the_folder(tmp_path, name):
    """Each stage's ``run`` refuses a scenario option its scenario does not have, in one line
    naming the key, before the run folder is created or touched."""
    from stlsynth.config import config_from_dict
    from stlsynth.errors import ConfigError

    bad = config_from_dict({"scenario": {"name": "reach_via_transit", "nope": 1}})
    folder = tmp_path / "run"
    with pytest.raises(ConfigError, match=r"^scenario\.nope: unknown key"):
        stage(name).run(bad, folder)
    assert not folder.exists()


def test_the_pipeline_refuses_a_bad_configuration_before_the_folder(tmp_path):
    from stlsynth.config import config_from_dict
    from stlsynth.errors import ConfigError

    bad = config_from_dict({"scenario": {"name": "reach_via_transit", "nope": 1}})
    with pytest.raises(ConfigError, match=r"^scenario\.nope: unknown key"):
        stlsynth.run(bad, tmp_path / "run")
    assert not (tmp_path / "run").exists()
