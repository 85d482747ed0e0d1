"""The solve stage: resumable after a fault, identical across executors, refusing shards
and folders it cannot trust (and recovering), leaving a refused folder as it was, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

from stlsynth.config import config_from_dict, dump_config
from stlsynth.data import OptimalSet
from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.parallel import LocalExecutor
from stlsynth.rundir import RunDir
from stlsynth.stages import solve

TINY = {
    "solve": {
        "n": 6,
        "shard_size": 2,
        "workers": 1,
        "ipopt": {"max_iter": 60, "max_starts": 2, "random_starts": 1},
    }
}


def _assert_same(a: OptimalSet, b: OptimalSet) -> None:
    for key, value in a.to_arrays().items():
        if key != "solve_time":  # wall time is the one thing that differs between runs
            np.testing.assert_array_equal(b.to_arrays()[key], value, err_msg=key)


class _Kill(Exception):
    pass


class _KillAfter:
    """A progress sink that raises once ``limit`` instances are solved (a simulated kill)."""

    def __init__(self, limit):
        self.limit = limit

    def update(self, done, total, **info):
        if done >= self.limit:
            raise _Kill


@pytest.fixture(scope="module")
def ref_dir(tmp_path_factory):
    """A finished solve folder of TINY (copy it before changing anything)."""
    path = tmp_path_factory.mktemp("ref")
    solve.run(config_from_dict(TINY), path)
    return path


@pytest.fixture(scope="module")
def reference(ref_dir):
    return OptimalSet.load(RunDir(ref_dir).optimal)


def test_the_solve_stage_returns_the_optimal_set_it_writes_where_the_run_folder_says(tmp_path):
    result = solve.run(config_from_dict({"solve": {**TINY["solve"], "n": 2}}), tmp_path)
    _assert_same(OptimalSet.load(RunDir(tmp_path).optimal), result)
    assert RunDir(tmp_path).config.is_file() and RunDir(tmp_path).shards.is_dir()


class _Bar:
    """A progress bar that records its updates and whether it was closed."""

    def __init__(self, name, unit):
        self.name, self.unit, self.updates, self.closed = name, unit, [], False

    def update(self, done, total, **info):
        self.updates.append((done, total, sorted(info)))

    def close(self):
        self.closed = True


def test_the_solve_bar_counts_solved_instances_and_is_closed(tmp_path):
    bars = []

    def make(name, unit):
        bars.append(_Bar(name, unit))
        return bars[-1]

    solve.run(config_from_dict(TINY), tmp_path, progress=make)
    [bar] = bars
    assert (bar.name, bar.unit, bar.closed) == ("solve", "solved", True)
    # 6 instances in shards of 2: before the first shard, then after each.
    assert [u[0] for u in bar.updates] == [0, 2, 4, 6]
    assert all(total == 6 and info == ["satisfied"] for _, total, info in bar.updates)


def test_resume_after_a_fault_gives_identical_arrays(reference, tmp_path):
    cfg = config_from_dict(TINY)
    with pytest.raises(_Kill):
        solve.run(cfg, tmp_path, progress=lambda name, unit: _KillAfter(2))
    shards = sorted(p.name for p in (tmp_path / "solve").glob("shard-*.npz"))
    assert shards == ["shard-00000.npz"]
    t0 = time.perf_counter()
    resumed = solve.run(cfg, tmp_path)
    assert len(resumed) == 6 and resumed.index.tolist() == list(range(6))
    _assert_same(reference, resumed)
    # A finished stage is not recomputed.
    t1 = time.perf_counter()
    again = solve.run(cfg, tmp_path)
    assert time.perf_counter() - t1 < (t1 - t0) and np.array_equal(again.X, resumed.X)


def test_process_pool_gives_the_same_results(reference, tmp_path):
    cfg = config_from_dict(TINY)
    with LocalExecutor(2) as pool:
        pooled = solve.run(cfg, tmp_path, executor=pool)
    _assert_same(reference, pooled)


def test_ray_executor_gives_the_same_results(reference, tmp_path):
    ray = pytest.importorskip("ray")
    from stlsynth.parallel import RayExecutor

    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        result = solve.run(config_from_dict(TINY), tmp_path, executor=RayExecutor())
    finally:
        ray.shutdown()
    _assert_same(reference, result)


def test_cli_solve_and_errors(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[solve]\nn = 2\nshard_size = 2\nworkers = 1\n[solve.batched]\niterations = 20\n"
    )
    run = [sys.executable, "-m", "stlsynth", "solve", "--config", str(cfg), "--out"]
    proc = subprocess.run(
        [*run, str(tmp_path / "r"), "--solver", "batched"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert "solved 2 instances with batched" in proc.stdout
    assert "solved/s" in proc.stderr and "satisfied=" in proc.stderr
    assert OptimalSet.load(tmp_path / "r" / "optimal.npz").method.tolist() == ["batched"] * 2
    bad = subprocess.run([*run, str(tmp_path / "r2"), "--n", "0"], capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["stlsynth: error: solve.n must be >= 1, got 0"]


def _copy(ref_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(ref_dir, copy)
    return copy


def _snapshot(folder):
    """Every file under ``folder``: relative path -> (bytes, mode)."""
    return {
        p.relative_to(folder).as_posix(): (p.read_bytes(), p.stat().st_mode)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _cli_solve(config_path, out):
    cmd = [sys.executable, "-m", "stlsynth", "solve", "--config", str(config_path)]
    return subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True)


def test_solve_refuses_a_shard_copied_over_another_and_recovers(ref_dir, reference, tmp_path):
    run = _copy(ref_dir, tmp_path)
    cfg = config_from_dict(TINY)
    shutil.copyfile(run / "solve" / "shard-00001.npz", run / "solve" / "shard-00002.npz")
    before = _snapshot(run)
    with pytest.raises(StlsynthError, match=r"shard-00002\.npz does not match the SHA-256"):
        solve.run(cfg, run)
    assert _snapshot(run) == before  # refused: nothing written, config.toml included
    # Deleting the refused file recomputes that shard alone.
    (run / "solve" / "shard-00002.npz").unlink()
    kept = (run / "solve" / "shard-00000.npz").stat().st_mtime_ns
    _assert_same(reference, solve.run(cfg, run))
    assert (run / "solve" / "shard-00000.npz").stat().st_mtime_ns == kept
    # Recomputing the stage (force) recovers too.
    shutil.copyfile(run / "solve" / "shard-00001.npz", run / "solve" / "shard-00002.npz")
    _assert_same(reference, solve.run(cfg, run, force=True))


def test_refused_solve_leaves_the_folder_and_config_toml_unchanged(ref_dir, tmp_path):
    run = _copy(ref_dir, tmp_path)
    before = _snapshot(run)
    other = config_from_dict({"solve": {**TINY["solve"], "ipopt": {"max_iter": 61}}})
    with pytest.raises(ConfigError, match="holds shards for another configuration"):
        solve.run(other, run)
    assert _snapshot(run) == before
    assert (run / "config.toml").read_text() == dump_config(config_from_dict(TINY))


@pytest.mark.parametrize("content", [bytes(range(255, 0, -4)), b"[]", b'{"config_hash": []}'])
def test_cli_solve_refuses_a_damaged_manifest_in_one_line(ref_dir, tmp_path, content):
    run = _copy(ref_dir, tmp_path)
    (run / "solve" / "manifest.json").write_bytes(content)
    before = _snapshot(run)
    config = tmp_path / "c.toml"
    config.write_text(dump_config(config_from_dict(TINY)))
    proc = _cli_solve(config, run)
    assert proc.returncode == 2
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith(f"stlsynth: error: {run / 'solve' / 'manifest.json'} is not a shard")
    assert _snapshot(run) == before


# A second process that takes the lock of the folder argv[1] and holds it.
HOLD = """
import sys, time
from stlsynth.rundir import run_lock
with run_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(120)
"""


def test_cli_solve_refuses_a_folder_in_use_by_another_process(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    config = tmp_path / "c.toml"
    config.write_text(dump_config(config_from_dict(TINY)))
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"held"
        refused = _cli_solve(config, run)
        assert sorted(p.name for p in run.iterdir()) == [".lock"]  # nothing computed
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"stlsynth: error: run folder {run} is in use by pid {proc.pid} (lock file .lock); "
        "wait for it to finish"
    ]


def test_solve_files_honour_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        solve.run(config_from_dict({"solve": {**TINY["solve"], "n": 2}}), tmp_path)
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {"optimal.npz", "config.toml", "manifest.json"}
    assert {stat.S_IMODE(p.stat().st_mode) for p in files} == {0o640}


def test_solve_refuses_the_manifest_of_an_older_folder_naming_it(ref_dir, tmp_path):
    # A folder written before hashes were recorded: file names only, no artifacts.json.
    run = _copy(ref_dir, tmp_path)
    manifest = json.loads((run / "solve" / "manifest.json").read_text())
    manifest["shards"] = {k: v["file"] for k, v in manifest["shards"].items()}
    (run / "solve" / "manifest.json").write_text(json.dumps(manifest))
    (run / "artifacts.json").unlink()
    stamps = [p.stat().st_mtime_ns for p in sorted((run / "solve").glob("shard-*.npz"))]
    with pytest.raises(StlsynthError) as err:
        solve.run(config_from_dict(TINY), run)
    message = str(err.value)
    assert "manifest.json is not a shard manifest (shard '0': not an object)" in message
    assert "\n" not in message and "delete the file" in message
    assert [p.stat().st_mtime_ns for p in sorted((run / "solve").glob("shard-*.npz"))] == stamps


def test_solve_raises_when_every_instance_failed_after_writing_the_results(tmp_path):
    data = {"solve": {**TINY["solve"], "n": 2}}
    config = config_from_dict(data)
    from stlsynth.trajopt import run as trajopt_run

    def failing(scenario, options, items):
        arrays = trajopt_run.solve_shard(scenario, options, items)
        arrays["failed"] = np.ones_like(arrays["failed"])
        arrays["status"] = np.array(["error: boom"] * len(arrays["failed"]))
        return arrays

    class _Exec(LocalExecutor):
        def map_unordered(self, fn, tasks):
            return super().map_unordered(failing, tasks)

    with pytest.raises(StlsynthError, match=r"every one of the 2 instances failed.*error: boom"):
        solve.run(config, tmp_path, executor=_Exec(1))
    written = OptimalSet.load(RunDir(tmp_path).optimal)
    assert len(written) == 2 and written.failed.all()


@pytest.mark.parametrize(
    "scenario",
    [{"n_obstacles": 1000}, {"clearance": 1e6}, {"max_tries": 1, "n_obstacles": 8}],
)
def test_a_scenario_that_cannot_draw_an_instance_is_refused_before_anything_is_written(
    tmp_path, scenario
):
    config = config_from_dict({**TINY, "scenario": scenario})
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="could not place") as info:
        solve.run(config, out)
    assert "\n" not in str(info.value)
    assert not out.exists()
