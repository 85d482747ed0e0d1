"""Run-folder integrity: recorded hashes of the artifacts, and the folder's lock."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import signal
import stat
import subprocess
import sys

import numpy as np
import pytest

from stlsynth.errors import StlsynthError
from stlsynth.io import atomic_write_bytes
from stlsynth.rundir import (
    LEDGER,
    LOCK,
    locked,
    read_artifact,
    read_json_artifact,
    read_npz_artifact,
    run_lock,
    verify_artifact,
    write_artifact,
    write_json_artifact,
    write_npz_artifact,
)

# A second process that takes the lock of the folder argv[1] and holds it.
HOLD = """
import sys, time
from stlsynth.rundir import run_lock
with run_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(120)
"""


@contextlib.contextmanager
def holder(folder):
    """A real second process holding the lock of ``folder`` for the ``with`` block."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"held"
        yield proc
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


def _ledger(folder):
    return json.loads((folder / LEDGER).read_text())["files"]


# -------------------------------------------------------------------------------- hashes


def test_artifacts_record_the_sha256_of_their_content(tmp_path):
    summary = {"config_hash": "k", "sizes": [3, 2]}
    write_json_artifact(tmp_path, "clusters.json", summary)
    write_npz_artifact(tmp_path, "clusters.npz", {"labels": np.arange(5)}, key="k")
    write_artifact(tmp_path, "logs/single.jsonl", b'{"epoch": 1}\n')
    ledger = _ledger(tmp_path)
    for name in ("clusters.json", "clusters.npz", "logs/single.jsonl"):
        digest = hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
        assert [v["sha256"] for v in ledger[name]] == [digest]
    assert ledger["clusters.npz"][0]["key"] == "k" and ledger["clusters.json"][0]["key"] is None
    assert read_json_artifact(tmp_path, "clusters.json") == summary
    assert read_npz_artifact(tmp_path, "clusters.npz", key="k")["labels"].tolist() == [
        0,
        1,
        2,
        3,
        4,
    ]
    assert verify_artifact(tmp_path, "clusters.npz") == "k"


@pytest.mark.parametrize("damage", ["truncate", "flip", "append", "empty"])
def test_a_changed_artifact_is_refused_in_one_line_naming_it(tmp_path, damage):
    write_json_artifact(tmp_path, "train.json", {"config_hash": "k", "controllers": {}})
    path = tmp_path / "train.json"
    content = path.read_bytes()
    changed = {
        "truncate": content[: len(content) // 2],
        "flip": content[:5] + bytes([content[5] ^ 1]) + content[6:],
        "append": content + b" ",
        "empty": b"",
    }[damage]
    path.write_bytes(changed)
    with pytest.raises(StlsynthError) as err:
        read_json_artifact(tmp_path, "train.json")
    message = str(err.value)
    assert message.startswith(f"{path} does not match the SHA-256") and "\n" not in message
    assert "recompute the train stage or delete the file" in message and "--" not in message


def test_an_artifact_without_a_recorded_hash_is_refused(tmp_path):
    # A folder written before hashes were recorded, or a file put there by hand.
    (tmp_path / "optimal.npz").write_bytes(b"whatever")
    with pytest.raises(StlsynthError, match=r"optimal\.npz has no recorded SHA-256.*solve stage"):
        read_artifact(tmp_path, "optimal.npz")
    with pytest.raises(StlsynthError, match=r"evaluate\.npz does not exist: run the evaluate"):
        read_artifact(tmp_path, "evaluate.npz")


def test_an_artifact_of_another_configuration_is_refused(tmp_path):
    write_npz_artifact(tmp_path, "optimal.npz", {"index": np.arange(3)}, key="solve-a")
    assert read_npz_artifact(tmp_path, "optimal.npz", key="solve-a")["index"].tolist() == [0, 1, 2]
    with pytest.raises(StlsynthError, match="computed for another configuration: recompute"):
        read_npz_artifact(tmp_path, "optimal.npz", key="solve-b")


def test_recorded_content_that_is_not_an_archive_is_one_line(tmp_path):
    write_artifact(tmp_path, "evaluate.npz", b"not a zip file")
    with pytest.raises(StlsynthError, match=r"evaluate\.npz is not a readable \.npz archive"):
        read_npz_artifact(tmp_path, "evaluate.npz")
    write_artifact(tmp_path, "refine.json", b"[1, 2]")
    with pytest.raises(StlsynthError, match=r"refine\.json is not a JSON object"):
        read_json_artifact(tmp_path, "refine.json")


@pytest.mark.parametrize(
    "content",
    [bytes(range(256)), b"", b"[]", b'{"files": []}', b'{"files": {"a.json": 5}}', b"[" * 10**5],
)
def test_a_damaged_ledger_is_refused_naming_it(tmp_path, content):
    write_json_artifact(tmp_path, "classify.json", {"config_hash": "k"})
    (tmp_path / LEDGER).write_bytes(content)
    with pytest.raises(StlsynthError) as err:
        read_json_artifact(tmp_path, "classify.json")
    assert f"{tmp_path / LEDGER} is not a record of artifact hashes" in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("fail_at", [1, 2, 3])
def test_an_interrupted_write_leaves_the_old_or_the_new_content(tmp_path, monkeypatch, fail_at):
    # A write is three atomic file writes: the ledger, the artifact, the ledger again.
    # Interrupted before any of them, the file on disk must still be accepted.
    write_json_artifact(tmp_path, "evaluate.json", {"config_hash": "old"})
    real, calls = atomic_write_bytes, []

    def interrupted(path, data):
        calls.append(path)
        if len(calls) == fail_at:
            raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr("stlsynth.rundir.ledger.atomic_write_bytes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_json_artifact(tmp_path, "evaluate.json", {"config_hash": "new"})
    monkeypatch.undo()
    assert [p.name for p in calls] == [LEDGER, "evaluate.json", LEDGER][:fail_at]
    expected = "old" if fail_at <= 2 else "new"
    assert read_json_artifact(tmp_path, "evaluate.json")["config_hash"] == expected
    # The next write completes and leaves one version recorded.
    write_json_artifact(tmp_path, "evaluate.json", {"config_hash": "last"})
    assert len(_ledger(tmp_path)["evaluate.json"]) == 1


@contextlib.contextmanager
def _umask(mask):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600)])
def test_artifacts_ledger_and_lock_honour_the_umask(tmp_path, mask, mode):
    with _umask(mask), run_lock(tmp_path):
        lock_mode = stat.S_IMODE((tmp_path / LOCK).stat().st_mode)
        write_json_artifact(tmp_path, "classify.json", {"config_hash": "k"})
    assert lock_mode == mode
    for name in ("classify.json", LEDGER):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode


# --------------------------------------------------------------------------------- locks


def test_the_lock_is_reentrant_and_leaves_no_file(tmp_path):
    with run_lock(tmp_path):
        assert (tmp_path / LOCK).read_text().strip() == str(os.getpid())
        with run_lock(tmp_path):
            pass
        assert (tmp_path / LOCK).is_file()  # the outer block still holds it
    assert not (tmp_path / LOCK).exists()


def test_a_locked_stage_can_call_another_locked_stage(tmp_path):
    @locked()
    def inner(config, run_dir):
        return (run_dir / LOCK).read_text().strip()

    @locked(create=True)
    def outer(config, run_dir):
        return inner(config, run_dir)

    assert outer(None, tmp_path / "new") == str(os.getpid())
    assert not (tmp_path / "new" / LOCK).exists()


def test_the_lock_refuses_a_missing_folder_unless_asked_to_create_it(tmp_path):
    with pytest.raises(StlsynthError, match="does not exist: run the solve stage first"):
        with run_lock(tmp_path / "none"):
            pass
    assert not (tmp_path / "none").exists()
    with run_lock(tmp_path / "made", create=True):
        assert (tmp_path / "made").is_dir()


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path):
    with holder(tmp_path) as proc:
        with pytest.raises(StlsynthError) as err:
            with run_lock(tmp_path):
                pass
        message = str(err.value)
        assert f"run folder {tmp_path} is in use by pid {proc.pid}" in message
        assert "\n" not in message
        assert (tmp_path / LOCK).read_text().strip() == str(proc.pid)  # left to its holder


def test_the_lock_of_a_killed_process_is_taken_over(tmp_path, caplog):
    with holder(tmp_path) as proc:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # The killed process left its lock file, with its pid, behind.
    assert (tmp_path / LOCK).read_text().strip() == str(proc.pid)
    with caplog.at_level(logging.WARNING, logger="stlsynth.rundir"):
        with run_lock(tmp_path):
            assert (tmp_path / LOCK).read_text().strip() == str(os.getpid())
    assert f"taking over the lock of pid {proc.pid}" in caplog.text
    assert not (tmp_path / LOCK).exists()


def test_a_stale_lock_file_of_a_dead_pid_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK).write_text(f"{dead.pid}\n")
    with run_lock(tmp_path):
        assert (tmp_path / LOCK).read_text().strip() == str(os.getpid())
    (tmp_path / LOCK).write_bytes(b"\x00garbage")
    with run_lock(tmp_path):
        assert (tmp_path / LOCK).read_text().strip() == str(os.getpid())


def test_a_folder_in_place_of_the_lock_file_is_one_line_naming_it(tmp_path):
    (tmp_path / LOCK).mkdir()
    with pytest.raises(StlsynthError, match=r"\.lock is not a file but must become one"):
        with run_lock(tmp_path):
            pass


def test_a_refused_command_in_a_new_folder_leaves_no_folder_behind(tmp_path):
    target = tmp_path / "new" / "run"
    with pytest.raises(ValueError, match="refused"):
        with run_lock(target, create=True):
            raise ValueError("refused")
    assert not target.exists()
    with run_lock(target, create=True):
        (target / "kept.txt").write_text("x")
    assert (target / "kept.txt").is_file()


def test_a_file_in_place_of_the_shard_folder_is_one_line_naming_it(tmp_path):
    from stlsynth.shards import ShardStore

    (tmp_path / "solve").write_text("")
    with pytest.raises(StlsynthError, match=r"solve is not a folder but must be one"):
        ShardStore(tmp_path / "solve", "abc", n_items=4, shard_size=2)


def test_a_folder_in_place_of_a_model_file_says_so(tmp_path):
    from stlsynth.checkpoints import load_module

    (tmp_path / "single.safetensors").mkdir()
    with pytest.raises(StlsynthError, match="is not a file"):
        load_module(tmp_path / "single.safetensors")
