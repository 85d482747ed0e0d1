"""Fuzzing the parser: random texts over the grammar's alphabet and random formula trees.

The property: ``parse`` either raises :class:`SpecError` or returns a formula that prints,
parses back to itself, and evaluates on a random finite signal that is long enough for it
(exact and smooth robustness, the trace, and CasADi for small cases) to the value of the naive
reference, finite wherever the signal covers the formula's whole horizon. Nothing else may be
raised. A modest number of examples runs with the suite; the same properties run far longer
under ``-m slow``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stl_reference import comparison_atoms, formula_trees, naive_robustness

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import (
    MAX_LENGTH,
    Always,
    Box,
    Circle,
    Eventually,
    Formula,
    Predicate,
    Smooth,
    Until,
    parse,
    robustness,
    robustness_trace,
    to_casadi,
)

PREDICATES = {
    "goal": Box((0.5, 0.5), (1.5, 1.5)),
    "obs": Circle((0.0, 0.0), 0.7),
    "t1": Box((-1.0, -1.0), (0.0, 0.0)),
}
NAMED = {k: type(v)(**{**v.__dict__, "name": k}) for k, v in PREDICATES.items()}
WIDTH = 4  # signal components; formulas reading more must be refused for a narrower signal
LONGEST = 40  # the longest signal drawn (steps after step 0)

TOKENS = [
    "F", "G", "U", "!", "~", "&", "&&", "|", "||", "->", "(", ")", "[", "]", ",", ":", "x",
    "inf", "goal", "obs", "t1", "nope", "F1", "0", "1", "3", "25", "007", "-1.5", "+2", ".5",
    "1e3", "1e308", "1e309", "-0", "9" * 30, ">", "<", ">=", "<=", "=", "x[0]", "x[3]",
    "x[9]", "[0,5]", "[2:inf]", "[3,1]", "[0,100]", "\n", "\t", "$", "\x00", "\ufeff",
]  # fmt: skip
CHARS = "FGUx!~&|-<>=()[],:.+e0123456789 \n_abgolinf"

UNITS = ["!", "~", "F ", "G[0,2] ", "F[1,1] ", "x[0] > 0 -> ", "goal & (", "(x[0] > 0 U "]


def deep_text(unit: str, count: int, atom: str) -> str:
    """``count`` nested copies of ``unit`` around ``atom``, parentheses closed."""
    return unit * count + atom + ")" * (unit.count("(") * count)


NUMBERS = st.sampled_from(["0", "2.5", "-1", "+3", ".5", "1e3", "-0", "1e309", "007"]) | st.floats(
    allow_nan=False, allow_infinity=False
).map(repr)
STEPS = st.integers(0, 15).map(str)
GRAMMAR_INTERVALS = st.just("") | st.builds(
    "[{}{}{}]".format, STEPS, st.sampled_from([",", ":", " , "]), STEPS | st.just("inf")
)
GRAMMAR_ATOMS = st.one_of(
    st.sampled_from(["goal", "obs", "t1", "nope"]),
    st.builds(
        "x[{}] {} {}".format, st.integers(0, 6), st.sampled_from([">", "<", ">=", "<="]), NUMBERS
    ),
    st.builds("{} {} x[{}]".format, NUMBERS, st.sampled_from([">", "<"]), st.integers(0, 6)),
)


def _grammar_extend(child):
    return st.one_of(
        st.builds("{}{}".format, st.sampled_from(["!", "~", "! "]), child),
        st.builds("{}{} {}".format, st.sampled_from(["F", "G"]), GRAMMAR_INTERVALS, child),
        st.builds("{} {} {}".format, child, st.sampled_from(["&", "&&", "|", "||", "->"]), child),
        st.builds("{} U{} {}".format, child, GRAMMAR_INTERVALS, child),
        child.map("({})".format),
    )


# Texts written by the grammar (some still wrong: a U b U c, start > end, unknown names).
GRAMMAR_TEXTS = st.recursive(GRAMMAR_ATOMS, _grammar_extend, max_leaves=12)


def mutate(text: str, where: int, token: str, delete: bool) -> str:
    """``text`` with one character deleted or ``token`` inserted at ``where`` (mod length)."""
    i = where % (len(text) + 1)
    return text[:i] + text[i + 1 :] if delete else text[:i] + token + text[i:]


TEXTS = st.one_of(
    GRAMMAR_TEXTS,
    st.builds(mutate, GRAMMAR_TEXTS, st.integers(0, 200), st.sampled_from(TOKENS), st.booleans()),
    st.lists(st.sampled_from(TOKENS), max_size=25).map(" ".join),
    st.lists(st.sampled_from(TOKENS), max_size=25).map("".join),
    st.text(alphabet=CHARS, max_size=60),
    st.text(max_size=30),
    st.builds(
        deep_text,
        st.sampled_from(UNITS),
        st.integers(90, 110),
        st.sampled_from(["x[0] > 0", "goal", "obs", "x[2] < -1"]),
    ),
)

ATOMS = comparison_atoms(NAMED.values(), WIDTH + 1)
EXTEND = formula_trees(12, 3)


WRAPS = {
    "not": lambda f: ~f,
    "and": lambda f: f & NAMED["goal"],
    "or": lambda f: f | NAMED["obs"],
    "implies": lambda f: NAMED["t1"].implies(f),
    "F": lambda f: Eventually(f, (0, 1)),
    "G": lambda f: Always(f),
    "U": lambda f: Until(f, NAMED["goal"], (0, 2)),
}


def wrapped(base: Formula, wraps: list[str]) -> Formula | None:
    """``base`` inside the operators ``wraps``, or None where that goes past the depth limit
    (which must be a SpecError)."""
    phi = base
    for name in wraps:
        try:
            phi = WRAPS[name](phi)
        except SpecError as exc:
            assert "nested too deeply" in str(exc)
            return None
    return phi


TREES = st.recursive(ATOMS, EXTEND, max_leaves=10) | st.builds(
    wrapped,
    st.recursive(ATOMS, EXTEND, max_leaves=4),
    st.lists(st.sampled_from(sorted(WRAPS)), min_size=80, max_size=120),
)
SEEDS = st.integers(0, 2**32 - 1)


def required_width(phi: Formula) -> int:
    return max((n.required_width for n in phi.walk() if isinstance(n, Predicate)), default=0)


def check_text(text: str, seed: int) -> None:
    """The property for a text: a SpecError, or a sound formula."""
    try:
        phi = parse(text, predicates=PREDICATES)
    except SpecError:
        return
    assert isinstance(phi, Formula)
    check_formula(phi, seed)


def check_formula(phi: Formula, seed: int) -> None:
    """The property for a formula: it prints, parses back, and evaluates soundly."""
    text = str(phi)
    if len(text) > MAX_LENGTH:  # only for trees built in code; parsed ones never print longer
        with pytest.raises(SpecError, match="MAX_LENGTH"):
            parse(text, predicates=PREDICATES)
        return
    assert parse(text, predicates=PREDICATES) == phi
    rng = np.random.default_rng(seed)
    if required_width(phi) > WIDTH:  # refused first, whatever the length (which may be huge)
        with pytest.raises(SignalError, match="components"):
            robustness(phi, rng.normal(size=(1, min(phi.min_horizon, LONGEST) + 1, WIDTH)))
        return
    if phi.min_horizon > LONGEST:
        with pytest.raises(SignalError, match="needs at least"):
            robustness(phi, rng.normal(size=(1, LONGEST + 1, WIDTH)))
        return
    covered = phi.horizon is not None and phi.horizon <= LONGEST
    last = int(rng.integers(phi.horizon if covered else phi.min_horizon, LONGEST + 1))
    check_values(phi, rng.normal(scale=2.0, size=(2, last + 1, WIDTH)), covered)


def check_values(phi: Formula, signal: np.ndarray, covered: bool) -> None:
    """Exact robustness equals the naive reference (finite when the signal covers the
    horizon); smooth is finite exactly where exact is; trace and CasADi agree."""
    s = torch.from_numpy(signal)
    exact = robustness(phi, s)
    assert not torch.isnan(exact).any(), text_of(phi)
    if covered:
        assert torch.isfinite(exact).all(), text_of(phi)
    if phi.size <= 40:
        want = [naive_robustness(phi, x, 0) for x in signal]
        np.testing.assert_allclose(exact.numpy(), want, rtol=1e-12, atol=1e-9)
    smooth = robustness(phi, s, Smooth(4.0))
    assert torch.equal(torch.isfinite(smooth), torch.isfinite(exact)), text_of(phi)
    assert not torch.isnan(smooth).any()
    trace = robustness_trace(phi, s)
    assert trace.shape == signal.shape[:2]
    torch.testing.assert_close(trace[:, 0], exact, rtol=1e-12, atol=1e-9)
    if phi.size <= 12 and signal.shape[1] <= 12:
        value = float(to_casadi(phi, signal[0]))
        assert value == exact[0].item() or math.isclose(value, exact[0].item(), abs_tol=1e-9)


def text_of(phi: Formula) -> str:
    return str(phi)[:300]


@settings(max_examples=250, deadline=None)
@given(TEXTS, SEEDS)
def test_parse_of_random_text_is_a_spec_error_or_a_sound_formula(text, seed):
    check_text(text, seed)


@settings(max_examples=120, deadline=None)
@given(TREES, SEEDS)
def test_random_formula_trees_print_parse_back_and_evaluate(phi, seed):
    if phi is not None:
        check_formula(phi, seed)


@pytest.mark.slow
@settings(max_examples=20_000, deadline=None)
@given(TEXTS, SEEDS)
def test_parse_of_random_text_long_run(text, seed):
    check_text(text, seed)


@pytest.mark.slow
@settings(max_examples=5_000, deadline=None)
@given(TREES, SEEDS)
def test_random_formula_trees_long_run(phi, seed):
    if phi is not None:
        check_formula(phi, seed)
