"""The solve stage: resumable after a fault, identical across executors, and the CLI."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from stlsynth.config import config_from_dict
from stlsynth.data import OptimalSet
from stlsynth.parallel import LocalExecutor
from stlsynth.pipeline import solve_stage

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
def reference(tmp_path_factory):
    cfg = config_from_dict(TINY)
    return solve_stage(cfg, tmp_path_factory.mktemp("ref"))


def test_resume_after_a_fault_gives_identical_arrays(reference, tmp_path):
    cfg = config_from_dict(TINY)
    with pytest.raises(_Kill):
        solve_stage(cfg, tmp_path, progress=_KillAfter(2))
    shards = sorted(p.name for p in (tmp_path / "solve").glob("shard-*.npz"))
    assert shards == ["shard-00000.npz"]
    t0 = time.perf_counter()
    resumed = solve_stage(cfg, tmp_path)
    assert len(resumed) == 6 and resumed.index.tolist() == list(range(6))
    _assert_same(reference, resumed)
    # A finished stage is not recomputed.
    t1 = time.perf_counter()
    again = solve_stage(cfg, tmp_path)
    assert time.perf_counter() - t1 < (t1 - t0) and np.array_equal(again.X, resumed.X)


def test_process_pool_gives_the_same_results(reference, tmp_path):
    cfg = config_from_dict(TINY)
    with LocalExecutor(2) as pool:
        pooled = solve_stage(cfg, tmp_path, executor=pool)
    _assert_same(reference, pooled)


def test_ray_executor_gives_the_same_results(reference, tmp_path):
    ray = pytest.importorskip("ray")
    from stlsynth.parallel import RayExecutor

    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        result = solve_stage(config_from_dict(TINY), tmp_path, executor=RayExecutor())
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
