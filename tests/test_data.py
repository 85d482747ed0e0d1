"""The containers: round trips, sorting, a damaged file refused in one line naming it."""

from __future__ import annotations

import numpy as np
import pytest

from stlsynth.data import OptimalSet
from stlsynth.errors import StlsynthError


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


def test_optimal_set_load_of_a_truncated_file_is_one_line_naming_it(tmp_path):
    _optimal_set().save(tmp_path / "o.npz")
    data = (tmp_path / "o.npz").read_bytes()
    (tmp_path / "o.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(StlsynthError, match=r"o\.npz is not a readable \.npz archive"):
        OptimalSet.load(tmp_path / "o.npz")
