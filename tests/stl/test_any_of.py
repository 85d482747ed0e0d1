"""AnyOf, the union of predicates, against the disjunction it stands for: torch (exact and
smooth), CasADi, and the online monitor."""

from __future__ import annotations

import casadi
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.errors import SpecError
from stlsynth.stl import (
    AnyOf,
    Box,
    Circle,
    Exact,
    OnlineMonitor,
    Smooth,
    parse,
    robustness,
    to_casadi,
)

SHAPES = [Box((0.0, 0.0), (1.0, 2.0)), Circle((3.0, 1.0), 0.5), Box((-2.0, 1.0), (-1.0, 3.0))]
TEXTS = ["G[0,6] !s", "F[1,4] s & G[0,8] x[0] > -5", "(s U[0,5] x[1] > 2) | F s"]


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    k=st.integers(1, 3),
    text=st.sampled_from(TEXTS),
    temperature=st.floats(1.0, 30.0),
)
def test_any_of_is_the_disjunction_of_its_members(seed, k, text, temperature):
    members = SHAPES[:k]
    union = parse(text, {"s": AnyOf(tuple(members))})
    names = {f"m{i}": m for i, m in enumerate(members)}
    disjunction = parse(text.replace("s", "(" + " | ".join(names) + ")"), names)
    X = torch.as_tensor(np.random.default_rng(seed).normal(0, 2, (8, 11, 2)))
    for sem in (Exact(), Smooth(temperature)):
        torch.testing.assert_close(robustness(union, X, sem), robustness(disjunction, X, sem))
    traj = casadi.DM(X[0].numpy())
    got = float(to_casadi(union, traj))
    assert got == pytest.approx(float(robustness(union, X[:1])[0]), abs=1e-9)
    monitor = OnlineMonitor(union, 11)
    for k in range(11):
        monitor.update(X[:, k].numpy())
    lo, hi = monitor.interval()
    np.testing.assert_allclose(lo, robustness(union, X).numpy(), atol=1e-9)
    np.testing.assert_allclose(hi, robustness(union, X).numpy(), atol=1e-9)


def test_any_of_needs_predicates():
    with pytest.raises(SpecError, match="at least one predicate"):
        AnyOf(())
