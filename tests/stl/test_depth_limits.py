"""Nesting, size and length limits: deep formulas are refused with a SpecError (with a
position when parsed), and every formula within the limits prints, parses back, compares,
hashes and evaluates without exhausting the stack."""

from __future__ import annotations

import sys

import casadi
import numpy as np
import pytest
import torch

from stlsynth.errors import SpecError
from stlsynth.stl import (
    MAX_DEPTH,
    MAX_LENGTH,
    MAX_NODES,
    Always,
    And,
    Eventually,
    Implies,
    Not,
    Or,
    Smooth,
    Until,
    comparison,
    parse,
    robustness,
    robustness_trace,
    to_casadi,
    to_casadi_trace,
)
from stlsynth.stl.casadi import robustness_tree

P = comparison(0, ">", 0.0)
Q = comparison(1, "<", 1.0)

# One level of nesting per step, for every kind of operator.
WRAPPERS = {
    "not": lambda phi: ~phi,
    "and-or": lambda phi: (phi & Q) | P,  # two levels per step
    "implies-right": lambda phi: P.implies(phi),
    "implies-left": lambda phi: phi.implies(Q),
    "eventually": lambda phi: Eventually(phi, (0, 1)),
    "always": lambda phi: Always(phi, (0, None)),
    "until-left": lambda phi: Until(phi, Q, (0, 2)),
    "until-right": lambda phi: Until(P, phi, (0, 2)),
}


def nested(kind: str, depth: int):
    """A formula of exactly ``depth`` levels built with ``WRAPPERS[kind]``."""
    phi, wrap = P, WRAPPERS[kind]
    while phi.depth < depth:
        phi = wrap(phi) if phi.depth + 2 <= depth or kind != "and-or" else phi & Q
    assert phi.depth == depth
    return phi


def call_with_stack_in_use(frames: int, fn, *args):
    """``fn(*args)`` called ``frames`` Python frames deeper than here."""
    if frames <= 0:
        return fn(*args)
    return call_with_stack_in_use(frames - 1, fn, *args)


@pytest.mark.parametrize("kind", sorted(WRAPPERS))
def test_formula_at_the_depth_limit_prints_parses_compares_and_evaluates(kind):
    phi = nested(kind, MAX_DEPTH)
    signal = torch.linspace(-1.0, 1.0, 12, dtype=torch.float64).reshape(1, 6, 2)
    traj = casadi.SX.sym("X", 6, 2)

    def everything():
        text = str(phi)
        again = parse(text)
        assert again == phi and hash(again) == hash(phi) and repr(again) == repr(phi)
        exact = robustness(phi, signal)
        smooth = robustness(phi, signal, Smooth(5.0))
        assert robustness_trace(phi, signal).shape == (1, 6)
        numeric = float(to_casadi(phi, signal[0].numpy()))
        assert numeric == pytest.approx(exact.item())
        assert to_casadi_trace(phi, traj, Smooth(5.0)).shape == (6, 1)
        robustness_tree(phi, traj)
        return exact, smooth

    # Callers have frames of their own: leave them a good part of the default stack.
    exact, smooth = call_with_stack_in_use(sys.getrecursionlimit() // 3, everything)
    assert torch.isfinite(exact).all() and torch.isfinite(smooth).all()


@pytest.mark.parametrize("kind", sorted(WRAPPERS))
def test_building_a_formula_deeper_than_the_limit_is_a_spec_error(kind):
    phi = nested(kind, MAX_DEPTH)
    if kind != "and-or":
        deeper = WRAPPERS[kind]
    else:  # one level more: & on an Or, | on an And (& on an And would merge into it)
        deeper = (lambda f: f | P) if isinstance(phi, And) else (lambda f: f & Q)
    with pytest.raises(SpecError, match=rf"nested too deeply: {MAX_DEPTH + 1} levels"):
        deeper(phi)


def test_operator_chains_built_in_a_loop_stop_at_the_limit_not_with_recursion_error():
    phi = P
    with pytest.raises(SpecError, match="MAX_DEPTH"):
        for _ in range(10 * MAX_DEPTH):
            phi = ~phi
    assert phi.depth == MAX_DEPTH
    assert str(phi) == "!" * (MAX_DEPTH - 1) + "(x[0] > 0.0)"


def test_sharing_a_subformula_cannot_blow_up_the_size():
    # size(k+1) = 1 + size(k) + (1 + size(k)), size(0) = 1: size(k) = 3 * 2**k - 2, so
    # step 15 would make 3 * 2**16 - 2 = 196606 nodes, over MAX_NODES = 100000.
    phi = P
    for k in range(15):
        phi = Or(phi, Not(phi))
        assert phi.size == 3 * 2 ** (k + 1) - 2
    assert phi.size <= MAX_NODES
    with pytest.raises(SpecError, match=r"196606 nodes; the limit is MAX_NODES = 100000"):
        Or(phi, Not(phi))


@pytest.mark.parametrize(
    ("text", "column"),
    [
        # 500 right-nested implications of 12 characters each: the one that reaches depth 101
        # is the 401st from the left (depth 501 - i for the i-th, counting from 0).
        ("x[0] > 0 -> " * 500 + "x[0] > 0", 12 * 400 + 1),
        # 350 negations: the 251st is the first at depth 101.
        ("!" * 350 + "x[0] > 0", 251),
        # 200 nested Untils "(x[0] > 0 U ": the 101st from the left starts after its '('.
        ("(x[0] > 0 U " * 200 + "x[0] > 0" + ")" * 200, 12 * 100 + 2),
        ("F[0,2] " * 150 + "x[0] > 0", 7 * 50 + 1),
    ],
)
def test_parse_refuses_formula_deeper_than_limit_with_its_position(text, column):
    with pytest.raises(SpecError, match="nested too deeply: 101 levels") as info:
        parse(text)
    assert (info.value.line, info.value.column) == (1, column)


def test_parse_accepts_formula_at_the_depth_limit_and_deep_parentheses():
    assert parse("!" * (MAX_DEPTH - 1) + "x[0] > 0").depth == MAX_DEPTH
    # Parentheses add no level to the formula.
    assert parse("(" * 4000 + "x[0] > 0" + ")" * 4000) == P


def test_parse_refuses_text_longer_than_the_limit_before_reading_it():
    # The text starts with a syntax error; the length is what is reported, so the long text
    # was never handed to the parser.
    text = "$" + "x[0] > 0 & " * 40_000
    with pytest.raises(SpecError, match=rf"{len(text)} characters; the limit is MAX_LENGTH"):
        parse(text)
    just = "x[0]>0" + "&x[0]>0" * ((MAX_LENGTH - 6) // 7)
    assert len(just) <= MAX_LENGTH
    with pytest.raises(SpecError, match="prints to"):
        parse(just)  # accepted text, but str() of it would be too long to parse back


def _generated_spec(rng: np.random.Generator, n_chars: int) -> tuple[str, list]:
    """A conjunction of pairs ``(G[a,b] (x[i] > c) | F[a,b] (x[j] < d))``, written as ``str``
    prints it, of at least ``n_chars`` characters; and its terms, to evaluate by hand."""
    pairs, text = [], ""
    while len(text) < n_chars:
        a, i, j = (int(v) for v in rng.integers(0, 3, 3))
        b = a + int(rng.integers(0, 5))
        c, d = (round(float(v), 2) for v in rng.uniform(-1, 1, 2))
        pairs.append(((a, b, i, c), (a, b, j, d)))
        term = f"(G[{a},{b}] (x[{i}] > {c}) | F[{a},{b}] (x[{j}] < {d}))"
        text = term if not text else f"{text} & {term}"
    return text, pairs


def _robustness_by_hand(pairs: list, x: np.ndarray) -> float:
    """Robustness at step 0 of :func:`_generated_spec`'s formula on one signal ``x`` (T+1, n),
    from the definitions: G is the min over its window, F the max, | the max, & the min."""
    values = []
    for (a, b, i, c), (_, _, j, d) in pairs:
        always = min(x[t, i] - c for t in range(a, b + 1))
        eventually = max(d - x[t, j] for t in range(a, b + 1))
        values.append(max(always, eventually))
    return min(values)


def test_a_raised_length_limit_parses_a_generated_spec_of_40000_characters():
    rng = np.random.default_rng(7)
    text, pairs = _generated_spec(rng, 40_000)
    assert 40_000 <= len(text) < 40_100
    with pytest.raises(SpecError, match=r"the limit is MAX_LENGTH = 20000 \(parse\(\.\.\., max_"):
        parse(text)  # the default refuses it
    with pytest.raises(
        SpecError, match=rf"{len(text)} characters; the limit is max_length = 40000"
    ):
        parse(text, max_length=40_000)
    phi = parse(text, max_length=len(text))
    assert str(phi) == text and phi.depth == 4  # And, Or, G or F, the predicate
    x = rng.normal(size=(3, 8, 3))
    rho = robustness(phi, x).numpy()
    np.testing.assert_allclose(rho, [_robustness_by_hand(pairs, s) for s in x], rtol=0, atol=1e-12)


def test_a_formula_printing_past_a_raised_limit_is_refused_with_that_limit():
    text = "x[0]>0" + "&x[0]>0" * 5000  # 35 006 characters
    printed = "x[0] > 0.0" + " & x[0] > 0.0" * 5000  # 10 + 13 * 5000 = 65 010
    assert str(parse(text, max_length=65_010)) == printed
    with pytest.raises(SpecError, match=r"prints to 65010 characters .* max_length = 65009$"):
        parse(text, max_length=65_009)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "40000", None])
def test_a_length_limit_that_is_not_a_positive_integer_is_refused(bad):
    with pytest.raises(ValueError, match=rf"max_length must be an integer >= 1, got {bad!r}"):
        parse("x[0] > 0", max_length=bad)


def test_parse_refuses_numbers_with_more_digits_than_python_converts():
    with pytest.raises(SpecError, match="interval end has too many digits") as info:
        parse("F[0," + "9" * 5000 + "] x[0] > 0")
    assert (info.value.line, info.value.column) == (1, 5)
    with pytest.raises(SpecError, match="component index has too many digits"):
        parse("x[" + "9" * 5000 + "] > 0")


def test_depth_size_and_horizons_by_hand():
    g = Always(P, (10, 20))
    assert (g.depth, g.size, g.min_horizon, g.horizon) == (2, 2, 10, 20)
    # F[1,3] (p & G[2,5] q): starts 1 + 2, ends 3 + 5.
    phi = Eventually(And(P, Always(Q, (2, 5))), (1, 3))
    assert (phi.depth, phi.size, phi.min_horizon, phi.horizon) == (4, 5, 3, 8)
    # Until's left operand is needed from Until's own step, its right one from the start.
    u = Until(Always(P, (5, 5)), Eventually(Q, (1, 1)), (2, 3))
    assert (u.min_horizon, u.horizon) == (max(5, 2 + 1), 3 + max(5, 1))
    assert Implies(P, Eventually(Q, (4, None))).horizon is None
    assert Implies(P, Eventually(Q, (4, None))).min_horizon == 4
    assert Not(Or(P, Q)).min_horizon == 0 and Not(Or(P, Q)).horizon == 0


def test_unpickled_or_copied_formulas_keep_their_measures():
    import copy
    import pickle

    phi = Eventually(And(P, Always(Q, (2, 5))), (1, 3))
    for twin in (pickle.loads(pickle.dumps(phi)), copy.deepcopy(phi)):
        assert twin == phi
        assert (twin.depth, twin.size, twin.min_horizon, twin.horizon) == (4, 5, 3, 8)
    assert np.array_equal(pickle.loads(pickle.dumps(P)).normal, P.normal)


def test_robustness_tree_merges_repeated_entries_instead_of_copying_them():
    # G G ... G p at step 0 on T = 5 is the min of p over steps 0..5: six entries, however
    # deep the nesting (the overlapping windows used to be copied once per path).
    phi = nested("always", MAX_DEPTH - 1)
    root = robustness_tree(phi, casadi.SX.sym("X", 6, 2))
    assert root.op == "min" and len(root.children) == 6
    negated = robustness_tree(Not(phi), casadi.SX.sym("X", 6, 2))
    assert negated.op == "max" and len(negated.children) == 6
