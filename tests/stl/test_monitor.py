"""The online monitor: after every step, the interval holds the robustness of the signal
that then arrives (any continuation: the rest of the signal is random), it is the exact
robustness once the signal is whole, and it matches hand computations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stl_reference import comparison_atoms, formula_trees, naive_interval

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import Box, Circle, parse, robustness
from stlsynth.stl.monitor import OnlineMonitor

WIDTH = 3
PREDICATES = [Box((0.0, 0.0), (1.0, 1.0), name="box"), Circle((0.5, 0.5), 0.4, name="disc")]
FORMULAS = st.recursive(comparison_atoms(PREDICATES, WIDTH - 1), formula_trees(6, 3), max_leaves=8)


@settings(max_examples=150, deadline=None)
@given(FORMULAS, st.integers(0, 2**32 - 1), st.integers(0, 12))
def test_every_prefix_interval_holds_the_robustness_of_what_follows(phi, seed, extra):
    length = phi.min_horizon + 1 + extra
    rng = np.random.default_rng(seed)
    signal = rng.normal(0.5, 1.0, (4, length, WIDTH))
    true = robustness(phi, torch.as_tensor(signal)).numpy()
    monitor = OnlineMonitor(phi, length)
    widths = []
    for k in range(length):
        lo, hi = monitor.update(signal[:, k]).interval()
        assert (lo <= true + 1e-12).all() and (true <= hi + 1e-12).all()
        finite = np.isfinite(lo) & np.isfinite(hi)
        widths.append(np.where(finite, hi - np.where(finite, lo, 0), np.inf))
    # The same min and max of the same predicate values, up to their rounding.
    np.testing.assert_allclose(lo, true, rtol=0, atol=1e-12)
    np.testing.assert_allclose(hi, true, rtol=0, atol=1e-12)
    # Knowing more never widens the interval.
    assert all((b <= a).all() for a, b in itertools.pairwise(widths))


@settings(max_examples=60, deadline=None)
@given(FORMULAS, st.integers(0, 2**32 - 1), st.integers(0, 6))
def test_every_interval_is_that_of_interval_arithmetic_on_the_definitions(phi, seed, extra):
    # The incremental bounds against a naive recursion over every step and node.
    length = phi.min_horizon + 1 + extra
    signal = np.random.default_rng(seed).normal(0.5, 1.0, (length, WIDTH))
    monitor = OnlineMonitor(phi, length)
    for k in range(length):
        lo, hi = monitor.update(signal[None, k]).interval()
        want = naive_interval(phi, signal, k + 1)
        np.testing.assert_allclose([lo[0], hi[0]], want, rtol=0, atol=1e-12)


def _run(text, rows, length):
    monitor = OnlineMonitor(parse(text), length)
    return [monitor.update([row]).interval() for row in rows], monitor


def test_eventually_by_hand():
    # F[0,3] x[0] > 1 on 0.5, 0.7, ...: unknown steps could still reach any value.
    steps, monitor = _run("F[0,3] x[0] > 1", [[0.5], [0.7]], 4)
    bounds = [(float(lo[0]), float(hi[0])) for lo, hi in steps]
    assert bounds == [(0.5 - 1, math.inf), (0.7 - 1, math.inf)]
    assert monitor.verdict() == ["undecided"]
    monitor.update([[0.0]]).update([[0.2]])
    assert monitor.verdict() == ["violated"] and float(monitor.interval()[1][0]) == 0.7 - 1


def test_always_by_hand_and_a_sure_violation_before_the_end():
    steps, monitor = _run("G[0,4] x[0] > 0", [[2.0], [-1.0]], 5)
    assert (float(steps[0][0][0]), float(steps[0][1][0])) == (-math.inf, 2.0)
    assert (float(steps[1][0][0]), float(steps[1][1][0])) == (-math.inf, -1.0)
    assert monitor.verdict() == ["violated"]  # no continuation can undo step 1


def test_until_and_a_sure_satisfaction_before_the_end():
    # x[0] > 0 U[1,3] x[1] > 0: held at 0 and 1, reached at 1.
    steps, monitor = _run("x[0] > 0 U[1,3] x[1] > 0", [[1.0, -1.0], [2.0, 0.5]], 6)
    assert float(steps[0][1][0]) == 1.0  # capped by left at step 0
    assert float(steps[1][0][0]) == 0.5 and monitor.verdict() == ["satisfied"]


def test_a_window_past_the_end_is_cut_there_as_the_offline_robustness_does():
    phi = parse("G[0,10] x[0] > 0")
    monitor = OnlineMonitor(phi, 3)
    signal = np.array([[[1.0], [3.0], [2.0]]])
    for k in range(3):
        monitor.update(signal[:, k])
    assert monitor.interval()[0][0] == robustness(phi, torch.as_tensor(signal))[0] == 1.0


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: OnlineMonitor("x[0] > 0", 3), SpecError, "formula must be an STL Formula"),
        (lambda: OnlineMonitor(parse("x[0] > 0"), 0), SignalError, "length must be"),
        (lambda: OnlineMonitor(parse("F[5,6] x[0] > 0"), 3), SignalError, "needs at least"),
        (lambda: OnlineMonitor(parse("x[0] > 0"), 2).interval(), SignalError, "no step yet"),
        (lambda: OnlineMonitor(parse("x[2] > 0"), 2).update([[1.0]]), SignalError, "reads"),
        (lambda: OnlineMonitor(parse("x[0] > 0"), 2).update([1.0]), SignalError, "shape"),
        (lambda: OnlineMonitor(parse("x[0] > 0"), 2).update([[np.nan]]), SignalError, "non-fin"),
        (
            lambda: OnlineMonitor(parse("x[0] > 0"), 1).update([[1.0]]).update([[1.0]]),
            SignalError,
            "all its 1 steps",
        ),
    ],
)
def test_bad_use_is_one_clear_error(make, error, match):
    with pytest.raises(error, match=match):
        make()


@settings(max_examples=60, deadline=None)
@given(FORMULAS, st.integers(0, 2**32 - 1), st.integers(0, 6), st.integers(0, 100))
def test_completed_is_the_robustness_of_the_whole_signal(phi, seed, extra, cut):
    length = phi.min_horizon + 1 + extra
    signal = np.random.default_rng(seed).normal(0.5, 1.0, (3, length, WIDTH))
    monitor = OnlineMonitor(phi, length)
    known = 1 + cut % length
    for k in range(known):
        monitor.update(signal[:, k])
    before = monitor.interval()
    true = robustness(phi, torch.as_tensor(signal)).numpy()
    if known < length:
        np.testing.assert_allclose(monitor.completed(signal[:, known:]), true, atol=1e-12)
    np.testing.assert_array_equal(monitor.interval(), before)  # left as it was


def test_a_world_that_changes_judges_each_step_by_its_own_obstacle():
    # G !disc with the disc at (0, 0) for steps 0-1, then at (3, 0): min_t |x_t - c_t| - r.
    def spec(center):
        return parse("G !disc", predicates={"disc": Circle(center, 1.0)})

    x = np.array([[2.0, 0.0], [3.0, 0.0], [0.5, 0.0], [0.0, 2.5]])
    centers = [(0.0, 0.0)] * 2 + [(3.0, 0.0)] * 2
    want = min(np.hypot(*(x[t] - centers[t])) - 1.0 for t in range(4))
    monitor = OnlineMonitor(spec((0.0, 0.0)), 4)
    monitor.update(x[None, 0]).update(x[None, 1])
    moved = spec((3.0, 0.0))
    assert monitor.completed(x[None, 2:]) < want  # the old disc: step 2 inside it
    monitor.update(x[None, 2], moved)
    assert float(monitor.completed(x[None, 3:])[0]) == pytest.approx(want, abs=1e-12)
    monitor.update(x[None, 3])
    lo, hi = monitor.interval()
    assert float(lo[0]) == float(hi[0]) == pytest.approx(want, abs=1e-12)
    with pytest.raises(SpecError, match="not the monitored formula"):
        OnlineMonitor(spec((0.0, 0.0)), 4).update(x[None, 0], parse("F x[0] > 0"))
