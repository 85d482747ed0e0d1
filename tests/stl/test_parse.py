"""The text syntax: round trips, precedence, and errors with positions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from stl_reference import comparison_atoms, formula_trees, random_formula

from stlsynth.errors import SpecError
from stlsynth.stl import (
    Always,
    And,
    Box,
    Circle,
    Eventually,
    Formula,
    Implies,
    Not,
    Or,
    Until,
    comparison,
    parse,
)

PREDICATES = {
    "goal": Box((6.0, 14.0), (10.0, 16.0)),
    "obs1": Circle((5.0, 5.0), 1.5),
    "t1": Box((0.0, 7.0), (3.0, 10.0)),
    "t2": Box((13.0, 7.0), (16.0, 10.0)),
}
NAMED = {k: v.__class__(**{**v.__dict__, "name": k}) for k, v in PREDICATES.items()}

formulas = st.recursive(comparison_atoms(NAMED.values(), 6), formula_trees(30, 4), max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(formulas)
def test_str_parses_back_to_an_equal_formula(phi):
    assert parse(str(phi), predicates=PREDICATES) == phi


def test_round_trip_on_random_numpy_formulas():
    rng = np.random.default_rng(5)
    for _ in range(300):
        phi = random_formula(rng, 4, 3, 10, geometric=False)
        assert parse(str(phi)) == phi


def test_examples_from_the_issue():
    phi = parse("F[0,25] goal & G[0,25] !obs1 & (F[0,25] t1 | F[0,25] t2)", predicates=PREDICATES)
    g, o, t1, t2 = (NAMED[k] for k in ("goal", "obs1", "t1", "t2"))
    assert phi == And(
        Eventually(g, (0, 25)),
        Always(Not(o), (0, 25)),
        Or(Eventually(t1, (0, 25)), Eventually(t2, (0, 25))),
    )
    p, q = comparison(0, ">", 2.5), comparison(1, "<", -1.0)
    assert parse("x[0] > 2.5 U[2,5] x[1] < -1") == Until(p, q, (2, 5))
    assert parse("G[0,10] (x[0] > 2.5 -> F[0,3] x[1] < -1)") == Always(
        Implies(p, Eventually(q, (0, 3))), (0, 10)
    )


def test_precedence_and_aliases():
    p, q, r = comparison(0, ">", 0.0), comparison(1, ">", 0.0), comparison(2, ">", 0.0)
    assert parse("x[0] > 0 & x[1] > 0 | x[2] > 0") == Or(And(p, q), r)
    assert parse("x[0] > 0 -> x[1] > 0 -> x[2] > 0") == Implies(p, Implies(q, r))
    assert parse("!x[0] > 0 & x[1] > 0") == And(Not(p), q)
    assert parse("F x[0] > 0 U[0,2] x[1] > 0") == Until(Eventually(p), q, (0, 2))
    assert parse("F[0:3] x[0] > 0 && ~x[1] > 0 || x[2] >= 0") == Or(
        And(Eventually(p, (0, 3)), Not(q)), r
    )
    assert parse("0 < x[0]") == p
    assert parse("F[2,inf] x[0] > 0") == Eventually(p, (2, None))
    assert parse("(x[0] > 0) & ((x[1] > 0) & x[2] > 0)") == And(p, And(q, r))


def test_names_are_renamed_to_their_keys_and_reserved_words_refused():
    phi = parse("goal", predicates={"goal": Box((0.0, 0.0), (1.0, 1.0), name="other")})
    assert phi.name == "goal" and str(phi) == "goal"
    with pytest.raises(SpecError, match="not usable"):
        parse("F", predicates={"F": Box((0.0, 0.0), (1.0, 1.0))})
    with pytest.raises(SpecError, match="must be a Predicate"):
        parse("a", predicates={"a": "box"})


@pytest.mark.parametrize(
    ("text", "line", "column", "match"),
    [
        ("F[0,25] goal & ", 1, 16, "expected"),
        ("F[0,25 goal", 1, 8, "unexpected 'goal'; expected"),
        ("G[0,25] (goal", 1, 14, "end of the formula"),
        ("goal &\n  nowhere", 2, 3, r"unknown predicate 'nowhere' \(known: goal, obs1, t1, t2\)"),
        ("F[5,2] goal", 1, 3, "start > end"),
        ("x[0] > 1e999", 1, 8, "finite"),
        ("goal $ t1", 1, 6, "unexpected character '\\$'"),
        ("x[0] U[0,1] x[1] > 0", 1, 6, "unexpected 'U'; expected a comparison"),
    ],
)
def test_errors_have_positions_and_say_what_was_expected(text, line, column, match):
    with pytest.raises(SpecError, match=match) as info:
        parse(text, predicates=PREDICATES)
    assert (info.value.line, info.value.column) == (line, column)
    assert str(info.value).startswith(f"line {line}, column {column}: ")


def test_non_string_and_deep_nesting():
    with pytest.raises(SpecError, match="string"):
        parse(42)
    deep = "(" * 5000 + "x[0] > 0" + ")" * 5000
    try:
        result = parse(deep)
    except SpecError as exc:
        assert "nested too deeply" in str(exc)
    else:
        assert result == comparison(0, ">", 0.0)


VOCAB = [
    "F", "G", "U", "!", "~", "&", "|", "->", "(", ")", "[", "]", ",", ":", "x", "inf",
    "goal", "t1", "nope", "0", "3", "25", "-1.5", "1e3", ">", "<", ">=", "x[0]", "[0,5]",
]  # fmt: skip


@settings(max_examples=500, deadline=None)
@given(st.lists(st.sampled_from(VOCAB), max_size=12).map(" ".join) | st.text(max_size=40))
def test_garbage_raises_only_spec_error(text):
    try:
        result = parse(text, predicates=PREDICATES)
    except SpecError:
        return
    assert isinstance(result, Formula)


def test_parse_refuses_predicates_that_are_not_a_mapping():
    with pytest.raises(SpecError, match="predicates must be a mapping"):
        parse("goal", predicates=[("goal", NAMED["goal"])])
