"""Built-in configurations by name, the default experiment, and a self-contained repository."""

from __future__ import annotations

import contextlib
import importlib.metadata
import subprocess
from pathlib import Path

import pytest

import stlsynth
import stlsynth.stages
from stlsynth.builtin_configs import config_names, config_path, config_summary, resolve_config
from stlsynth.cli import main
from stlsynth.config import load_config
from stlsynth.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_packaged_configs_are_the_repository_configs():
    repo = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))
    assert [f"{n}.toml" for n in config_names()] == repo
    for name in config_names():
        assert config_path(name).read_bytes() == (ROOT / "configs" / f"{name}.toml").read_bytes()
        assert config_summary(name)


def test_resolve_config_takes_a_file_a_name_or_nothing(tmp_path):
    assert resolve_config(None) == config_path("quick")
    assert resolve_config("paper") == config_path("paper")
    assert resolve_config("paper.toml") == config_path("paper")
    own = tmp_path / "mine.toml"
    own.write_text("[solve]\nn = 3\n")
    assert resolve_config(own) == own


def test_unknown_config_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match=r"built-in: hard_either_or, .*paper, .*quick"):
        resolve_config("no_such_experiment")
    with pytest.raises(ConfigError, match="does not exist"):
        resolve_config("some/folder/missing.toml")


def test_a_config_naming_a_directory_says_so(tmp_path, monkeypatch):
    folder = tmp_path / "configs.d"
    folder.mkdir()
    for value in (folder, str(folder) + "/"):
        with pytest.raises(ConfigError, match=r"'.*configs\.d' is a directory, not a file$"):
            resolve_config(value)
    with pytest.raises(ConfigError, match=r"configs\.d' is a directory, not a file$"):
        load_config(folder)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    with pytest.raises(ConfigError, match=r"^config file 'mine' is a directory, not a file$"):
        resolve_config("mine")
    (tmp_path / "quick").mkdir()  # a built-in name is the built-in configuration
    assert resolve_config("quick") == config_path("quick")


@pytest.mark.parametrize("command", ["solve", "run"])
def test_the_command_line_with_a_directory_as_config_is_one_line_with_status_2(
    tmp_path, capsys, command
):
    folder = tmp_path / "configs.d"
    folder.mkdir()
    assert main([command, "--config", str(folder), "--out", str(tmp_path / "r")]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"stlsynth: error: config file {str(folder)!r} is a directory, not a file\n"
    assert not (tmp_path / "r").exists()


def test_run_without_config_is_the_quick_experiment(tmp_path, monkeypatch):
    seen = {}

    class Stop(Exception):
        pass

    def fake_run(config, out, **kwargs):
        seen["config"] = config
        raise Stop

    monkeypatch.setattr(stlsynth.stages, "run", fake_run)
    with pytest.raises(Stop):
        main(["run", "--out", str(tmp_path / "r")])
    assert seen["config"] == load_config(ROOT / "configs" / "quick.toml")


def test_bad_config_name_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["run", "--config", "nonesuch", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "built-in: " in err[0]
    assert not (tmp_path / "r").exists()


def test_configs_lists_every_built_in_configuration_with_its_summary(capsys):
    assert main(["configs"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == config_names()
    for line, name in zip(lines, config_names(), strict=True):
        assert line.endswith(config_summary(name))


def test_configs_show_takes_a_name_with_or_without_toml(capsys):
    assert main(["configs", "show", "quick.toml"]) == 0
    assert capsys.readouterr().out == config_path("quick").read_text(encoding="utf-8")


def test_configs_show_prints_the_file_so_that_it_loads_back(tmp_path, capsys):
    for name in config_names():
        assert main(["configs", "show", name]) == 0
        text = capsys.readouterr().out
        assert text == config_path(name).read_text(encoding="utf-8")
        copy = tmp_path / f"{name}.toml"
        copy.write_text(text, encoding="utf-8")
        assert load_config(copy) == load_config(config_path(name))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["configs", "show", "nonesuch"], "built-in: hard_either_or, hard_reach_avoid, paper"),
        (["configs", "show"], "needs the NAME"),
        (["configs", "remove", "quick"], "invalid choice"),
    ],
)
def test_configs_with_a_bad_name_or_action_is_one_line_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) if argv[1] == "remove" else contextlib.nullcontext():
        assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_version_is_the_installed_distributions(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"stlsynth {importlib.metadata.version('stlsynth')}"
    assert importlib.metadata.version("stlsynth") == stlsynth.__version__


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / line for line in out.splitlines() if (ROOT / line).is_file()]


def test_repository_cites_no_document_outside_it():
    # Users never see the documents the project was started from: the repository must not
    # send them there (the names are split so that this file does not cite them either).
    outside = ["SCENARIO" + ".md", "FIELD" + "-NOTES", "DESIGN" + ".md", "../" + "shared"]
    offenders = []
    for path in _tracked_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        offenders += [f"{path.relative_to(ROOT)}: {w}" for w in outside if w in text]
    assert offenders == []
