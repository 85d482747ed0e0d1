"""Robustness against RTAMT, an independent implementation (discrete time, offline)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from stl_reference import random_formula

from stlsynth.stl import (
    Always,
    And,
    Eventually,
    Formula,
    Halfspace,
    Implies,
    Not,
    Or,
    Until,
    comparison,
    robustness_trace,
)

rtamt = pytest.importorskip("rtamt")


def to_rtamt(phi: Formula, horizon: int) -> str:
    """RTAMT's text for a formula over comparisons ``x[i] > c`` / ``x[i] < c``."""

    def interval(iv):
        # RTAMT has no [a, inf): with windows cut at the last step, [a, T] is the same.
        end = horizon if iv.end is None else iv.end
        return f"[{iv.start}:{end}]"

    def go(node):
        if isinstance(node, Halfspace):
            (dim,) = node.dims
            a, b = float(node.normal[0]), float(node.offset)
            return f"(x{dim} > {b!r})" if a == 1.0 else f"(x{dim} < {-b!r})"
        if isinstance(node, Not):
            return f"(not {go(node.arg)})"
        if isinstance(node, (And, Or)):
            word = " and " if isinstance(node, And) else " or "
            text = go(node.args[0])
            for a in node.args[1:]:
                text = f"({text}{word}{go(a)})"
            return text
        if isinstance(node, Implies):
            return f"({go(node.left)} implies {go(node.right)})"
        if isinstance(node, Eventually):
            return f"(eventually{interval(node.interval)} {go(node.arg)})"
        if isinstance(node, Always):
            return f"(always{interval(node.interval)} {go(node.arg)})"
        if isinstance(node, Until):
            return f"({go(node.left)} until{interval(node.interval)} {go(node.right)})"
        raise TypeError(type(node))

    return go(phi)


def rtamt_trace(text: str, signal: np.ndarray) -> np.ndarray:
    spec = rtamt.StlDiscreteTimeSpecification()
    for i in range(signal.shape[1]):
        spec.declare_var(f"x{i}", "float")
    spec.spec = text
    spec.parse()
    data = {"time": list(range(signal.shape[0]))}
    data.update({f"x{i}": signal[:, i].tolist() for i in range(signal.shape[1])})
    return np.array([v for _, v in spec.evaluate(data)])


def test_random_formulas_against_rtamt():
    rng = np.random.default_rng(11)
    horizon, n = 8, 2
    for _ in range(150):
        phi = random_formula(
            rng, int(rng.integers(1, 5)), n, horizon, geometric=False, rtamt_until=True
        )
        signal = rng.normal(size=(horizon + 1, n))
        ours = robustness_trace(phi, torch.from_numpy(signal[None]))[0].numpy()
        theirs = rtamt_trace(to_rtamt(phi, horizon), signal)
        np.testing.assert_allclose(ours, theirs, atol=1e-9, rtol=0, err_msg=str(phi))


def test_until_differs_from_rtamt_exactly_where_documented():
    # RTAMT leaves t1 out of the left operand's window; the paper (and stlsynth) keep it.
    x = np.array([[0.1], [-0.3], [0.5], [0.2], [-0.1]])
    p, q = comparison(0, ">", 0.0), comparison(0, "<", 0.0)
    ours = robustness_trace(Until(p, q, (0, 2)), torch.from_numpy(x[None]))[0].numpy()
    theirs = rtamt_trace("((x0 > 0.0) until[0:2] (x0 < 0.0))", x)
    assert ours[0] == pytest.approx(-0.1) and theirs[0] == pytest.approx(0.1)
    # The RTAMT value is ours with the left window shortened by one step, by hand:
    # t1=1: min(q1=0.3, p0=0.1) = 0.1.
    assert theirs[0] == pytest.approx(max(-0.1, min(0.3, 0.1), min(-0.5, 0.1, -0.3)))
    assert not math.isclose(ours[0], theirs[0])
