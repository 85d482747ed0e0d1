"""The exact epigraph encoding: the tree equals the exact robustness, and the encoding is
feasible at its initial guess with r equal to rho."""

from __future__ import annotations

import sys
from pathlib import Path

import casadi
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stl"))
from stl_reference import random_formula

from stlsynth.stl import robustness
from stlsynth.stl.casadi import robustness_tree
from stlsynth.trajopt.epigraph import build_epigraph, exact_value


def test_tree_and_epigraph_are_exact_on_random_formulas():
    rng = np.random.default_rng(8)
    horizon, n = 6, 2
    X = casadi.SX.sym("X", horizon + 1, n)
    checked = 0
    for _ in range(60):
        phi = random_formula(rng, int(rng.integers(1, 4)), n, horizon)
        signal = rng.normal(size=(horizon + 1, n))
        want = robustness(phi, torch.from_numpy(signal[None]))[0].item()
        root = robustness_tree(phi, X)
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
