"""Containers and the shard store: round trips, atomic writes, refusal to mix configs."""

from __future__ import annotations

import numpy as np
import pytest

from stlsynth.data import OptimalSet, ShardStore, atomic_write_text, instance_rng, stable_hash
from stlsynth.errors import ConfigError


def _optimal_set(n=4, offset=0):
    rng = np.random.default_rng(offset)
    return OptimalSet(
        index=np.arange(offset, offset + n),
        x0=rng.normal(size=(n, 5)),
        params=rng.normal(size=(n, 2, 3)),
        X=rng.normal(size=(n, 4, 5)),
        U=rng.normal(size=(n, 3, 2)),
        robustness=rng.normal(size=n),
        control_cost=rng.uniform(size=n),
        objective=rng.normal(size=n),
        status=np.array(["Solve_Succeeded"] * n),
        failed=np.zeros(n, bool),
        iterations=np.arange(n),
        solve_time=rng.uniform(size=n),
        method=np.array(["ipopt"] * n),
        start=np.array(["zero"] * n),
    )


def test_optimal_set_round_trip_and_sort(tmp_path):
    s = OptimalSet.concatenate([_optimal_set(3, 5), _optimal_set(2, 0)])
    s.save(tmp_path / "o.npz")
    back = OptimalSet.load(tmp_path / "o.npz")
    for k, v in s.to_arrays().items():
        np.testing.assert_array_equal(back.to_arrays()[k], v)
    assert back.sorted().index.tolist() == [0, 1, 5, 6, 7]
    assert back.satisfied.tolist() == list(s.robustness > 0)


def test_shard_store_resumes_and_refuses_another_config(tmp_path):
    store = ShardStore(tmp_path / "s", "abc", n_items=10, shard_size=4)
    assert store.n_shards == 3 and list(store.shard_items(2)) == [8, 9]
    store.write(1, _optimal_set(4, 4).to_arrays())
    again = ShardStore(tmp_path / "s", "abc", n_items=10, shard_size=4)
    assert again.pending() == [0, 2] and again.read(1)["index"].tolist() == [4, 5, 6, 7]
    with pytest.raises(ConfigError, match="another configuration"):
        ShardStore(tmp_path / "s", "xyz", n_items=10, shard_size=4)
    with pytest.raises(ConfigError, match="n must be > 0"):
        ShardStore(tmp_path / "t", "abc", n_items=0, shard_size=4)


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "f.txt"
    atomic_write_text(path, "old")

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("os.replace", boom)
    with pytest.raises(OSError):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_seeds_and_hashes_are_stable():
    a = instance_rng(1, "solve", 3).uniform()
    assert a == instance_rng(1, "solve", 3).uniform()
    assert a != instance_rng(1, "solve", 4).uniform() != instance_rng(1, "test", 3).uniform()
    assert stable_hash({"b": 1, "a": [1, 2]}) == stable_hash({"a": [1, 2], "b": 1})
