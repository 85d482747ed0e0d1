"""The exact epigraph encoding: the tree equals the exact robustness, the encoding is
feasible at its initial guess with r equal to rho, maximising r reaches rho, and shared
sub-trees are encoded once."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import casadi
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stl"))
from stl_reference import random_formula, random_predicate

from stlsynth.errors import SpecError
from stlsynth.stl import Always, And, Eventually, Interval, Or, parse, robustness
from stlsynth.stl.casadi import MinMaxNode, robustness_tree
from stlsynth.trajopt.epigraph import build_epigraph, exact_value


def _rho(phi, signal):
    """The exact robustness of ``phi`` on one signal (T+1, n), by the torch semantics."""
    return robustness(phi, torch.from_numpy(signal[None]))[0].item()


def _cases(seed, count, horizon, make):
    """``count`` random formulas ``make(rng)`` over two components with a normal signal:
    ``(formula, signal (T+1, 2), symbolic X, tree on X, exact robustness)`` each."""
    rng = np.random.default_rng(seed)
    X = casadi.SX.sym("X", horizon + 1, 2)
    for _ in range(count):
        phi = make(rng)
        signal = rng.normal(size=(horizon + 1, 2))
        yield phi, signal, X, robustness_tree(phi, X), _rho(phi, signal)


def test_tree_and_epigraph_are_exact_on_random_formulas():
    checked = 0
    cases = _cases(8, 60, 6, lambda rng: random_formula(rng, int(rng.integers(1, 4)), 2, 6))
    for phi, signal, X, root, want in cases:
        value = exact_value(root)
        got = (
            float(casadi.Function("v", [X], [value])(signal))
            if not isinstance(value, float)
            else value
        )
        assert got == want or abs(got - want) < 1e-9, str(phi)
        if not np.isfinite(want):
            continue
        epi = build_epigraph(root)
        w = casadi.vertcat(*epi.variables)
        guess = casadi.Function("g", [X], [casadi.vertcat(*epi.guesses)])(signal)
        g = casadi.Function("c", [X, w], [casadi.vertcat(*epi.g)])(signal, guess)
        g = np.asarray(g).ravel()
        assert np.all(g >= np.asarray(epi.g_lower) - 1e-9), str(phi)
        assert np.all(g <= np.asarray(epi.g_upper) + 1e-9), str(phi)
        assert float(guess[0]) == want or abs(float(guess[0]) - want) < 1e-9
        checked += 1
    assert checked > 30


def _nested_formula(rng, depth, n):
    """Temporal operators nested ``depth`` deep with overlapping windows, sometimes joined
    with a predicate: their trees share sub-trees between neighbouring steps."""
    phi = random_predicate(rng, n, True)
    for _ in range(depth):
        start, width = int(rng.integers(0, 2)), int(rng.integers(1, 3))
        op = Eventually if rng.random() < 0.5 else Always
        phi = op(phi, Interval(start, start + width))
        if rng.random() < 0.4:
            phi = (Or if rng.random() < 0.5 else And)(phi, random_predicate(rng, n, True))
    return phi


def _edges(root):
    """(distinct min/max nodes, edges out of them) of a tree, each shared node once."""
    seen, stack = {}, [root]
    while stack:
        node = stack.pop()
        if isinstance(node, MinMaxNode) and id(node) not in seen:
            seen[id(node)] = node
            stack.extend(node.children)
    return len(seen), sum(len(node.children) for node in seen.values())


def _shared(root):
    """Whether some min/max node of the tree has more than one parent."""
    parents, stack, done = {}, [root], set()
    while stack:
        node = stack.pop()
        if not isinstance(node, MinMaxNode) or id(node) in done:
            continue
        done.add(id(node))
        for child in node.children:
            if isinstance(child, MinMaxNode):
                parents[id(child)] = parents.get(id(child), 0) + 1
                stack.append(child)
    return any(count > 1 for count in parents.values())


def _max_r(epi, X, signal):
    """The largest ``r`` the encoding allows on a fixed signal, by IPOPT from an infeasible
    ``r`` (the guess plus one). IPOPT relaxes variable bounds by 1e-8 by default, which a
    ``z`` unbounded below can turn into a larger ``r``; the bounds are kept as stated."""
    nlp = {"x": casadi.vertcat(*epi.variables), "p": casadi.vec(X), "f": -epi.r}
    nlp["g"] = casadi.vertcat(*epi.g)
    options = {"print_level": 0, "sb": "yes", "tol": 1e-10, "bound_relax_factor": 0.0}
    solver = casadi.nlpsol("max_r", "ipopt", nlp, {"ipopt": options, "print_time": False})
    w0 = np.asarray(casadi.Function("g", [X], [casadi.vertcat(*epi.guesses)])(signal)).ravel()
    w0[0] += 1.0
    p = signal.reshape(-1, order="F")
    bounds = {"lbx": epi.lower, "ubx": epi.upper, "lbg": epi.g_lower, "ubg": epi.g_upper}
    return float(solver(x0=w0, p=p, **bounds)["x"][0])


def test_maximising_r_under_the_encoding_of_shared_trees_reaches_the_robustness():
    # Sound (no r above rho) and exact (rho reached) where shared nodes are encoded once.
    shared = 0
    cases = _cases(5, 30, 12, lambda rng: _nested_formula(rng, int(rng.integers(2, 5)), 2))
    for phi, signal, X, root, want in cases:
        shared += _shared(root)
        assert abs(_max_r(build_epigraph(root), X, signal) - want) < 1e-6, str(phi)
    assert shared >= 10  # the check does exercise shared sub-trees


def test_epigraph_of_a_depth_30_formula_with_shared_subtrees_is_small_fast_and_exact():
    # G[0,1] F[0,1] G[0,1] ... x[0] > 0: each node is shared by two parents, so the tree has
    # about 2^30 root-to-leaf paths but only hundreds of nodes.
    phi = parse("x[0] > 0")
    for level in range(29):
        phi = (Eventually if level % 2 else Always)(phi, Interval(0, 1))
    assert phi.depth == 30
    horizon = 31
    X = casadi.SX.sym("X", horizon + 1, 1)
    t0 = time.perf_counter()
    root = robustness_tree(phi, X)
    epi = build_epigraph(root)
    value = casadi.Function("v", [X], [exact_value(root)])
    guess = casadi.Function("g", [X], [casadi.vertcat(*epi.guesses)])
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0
    nodes, edges = _edges(root)
    assert _shared(root) and nodes < 2000
    assert len(epi.variables) <= 1 + 2 * edges and len(epi.g) <= nodes + edges
    w = casadi.vertcat(*epi.variables)
    constraints = casadi.Function("c", [X, w], [casadi.vertcat(*epi.g)])
    for signal in np.random.default_rng(2).normal(size=(5, horizon + 1, 1)):
        want = _rho(phi, signal)
        assert float(value(signal)) == want
        start = guess(signal)
        assert float(start[0]) == want
        g = np.asarray(constraints(signal, start)).ravel()
        assert np.all(g >= np.asarray(epi.g_lower) - 1e-9)
        assert np.all(g <= np.asarray(epi.g_upper) + 1e-9)


def test_epigraph_of_an_unsatisfiable_tree_is_refused():
    with pytest.raises(SpecError, match="cannot be satisfied within the horizon"):
        build_epigraph(MinMaxNode("min", (casadi.SX.sym("a"), -math.inf)))
