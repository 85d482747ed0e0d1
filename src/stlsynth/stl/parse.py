"""Text syntax of STL formulas (grammar written with lark).

Grammar, weakest binding first::

    phi ::= phi -> phi                      (right-associative)
          | phi | phi | ...                 (also ||)
          | phi & phi & ...                 (also &&)
          | phi U[a,b] phi                  (not associative: parenthesise chains)
          | !phi | ~phi | F[a,b] phi | G[a,b] phi
          | name | x[i] > c | x[i] < c | (phi)

Intervals are ``[a,b]`` or ``[a:b]`` in integer steps; ``b`` may be ``inf``; an omitted
interval (``F phi``) means ``[0,inf]``. ``>=`` and ``<=`` are read as ``>`` and ``<`` (they have
the same robustness). Names refer to the ``predicates`` mapping; ``F``, ``G``, ``U``, ``x`` and
``inf`` are reserved.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from functools import lru_cache

import lark

from stlsynth.errors import SpecError
from stlsynth.stl.formula import (
    Always,
    And,
    Eventually,
    Formula,
    Implies,
    Interval,
    Not,
    Or,
    Predicate,
    Until,
)
from stlsynth.stl.predicates import comparison

__all__ = ["parse"]

_GRAMMAR = r"""
start: formula

?formula: disj
        | disj IMPLIES_OP formula         -> implies

?disj: conj
     | conj (OR_OP conj)+                 -> or_

?conj: until
     | until (AND_OP until)+              -> and_

?until: unary
      | unary "U" interval? unary         -> until

?unary: atom
      | NOT_OP unary                      -> not_
      | "F" interval? unary               -> eventually
      | "G" interval? unary               -> always

?atom: NAME                               -> named
     | component CMP_OP SIGNED_NUMBER     -> compare
     | SIGNED_NUMBER CMP_OP component     -> compare_reversed
     | "(" formula ")"

component: "x" "[" INT "]"
interval: "[" INT (","|":") bound "]"
bound: INT | "inf"

IMPLIES_OP: "->"
OR_OP: "||" | "|"
AND_OP: "&&" | "&"
NOT_OP: "!" | "~"
CMP_OP: ">=" | "<=" | ">" | "<"
NAME: /[A-Za-z_][A-Za-z0-9_]*/

%import common.INT
%import common.SIGNED_NUMBER
%import common.WS
%ignore WS
"""

_TERMINAL_TEXT = {
    "IMPLIES_OP": "'->'",
    "OR_OP": "'|'",
    "AND_OP": "'&'",
    "NOT_OP": "'!'",
    "CMP_OP": "a comparison (> or <)",
    "NAME": "a predicate name",
    "INT": "an integer",
    "SIGNED_NUMBER": "a number",
    "LPAR": "'('",
    "RPAR": "')'",
    "LSQB": "'['",
    "RSQB": "']'",
    "COMMA": "','",
    "COLON": "':'",
    "MINUS": "'-'",
    "MORETHAN": "'>'",
    "F": "'F'",
    "G": "'G'",
    "U": "'U'",
    "X": "'x'",
    "INF": "'inf'",
    "$END": "the end of the formula",
}


@lru_cache(maxsize=1)
def _parser() -> lark.Lark:
    return lark.Lark(_GRAMMAR, parser="lalr", maybe_placeholders=False)


class _ToFormula(lark.Transformer):
    def __init__(self, predicates: Mapping[str, Predicate]):
        super().__init__()
        self._predicates = predicates

    def start(self, items):
        return items[0]

    def implies(self, items):
        return Implies(items[0], items[-1])

    def or_(self, items):
        return Or(*[i for i in items if isinstance(i, Formula)])

    def and_(self, items):
        return And(*[i for i in items if isinstance(i, Formula)])

    def until(self, items):
        left, *rest = items
        interval = rest[0] if len(rest) == 2 else Interval(0, None)
        return Until(left, rest[-1], interval)

    def not_(self, items):
        return Not(items[-1])

    def eventually(self, items):
        interval = items[0] if len(items) == 2 else Interval(0, None)
        return Eventually(items[-1], interval)

    def always(self, items):
        interval = items[0] if len(items) == 2 else Interval(0, None)
        return Always(items[-1], interval)

    def named(self, items):
        token = items[0]
        try:
            return self._predicates[str(token)]
        except KeyError:
            known = ", ".join(sorted(self._predicates)) or "none were given"
            raise SpecError(
                f"unknown predicate {str(token)!r} (known: {known})", token.line, token.column
            ) from None

    def component(self, items):
        return items[0]

    def compare(self, items):
        index, op, value = items
        return self._comparison(index, str(op), value)

    def compare_reversed(self, items):
        value, op, index = items
        flipped = {">": "<", "<": ">", ">=": "<=", "<=": ">="}[str(op)]
        return self._comparison(index, flipped, value)

    def _comparison(self, index, op, value):
        try:
            return comparison(int(index), op, float(value))
        except SpecError as exc:
            raise SpecError(str(exc), value.line, value.column) from None

    def interval(self, items):
        start, end = items[0], items[-1]
        try:
            return Interval(int(start), end)
        except SpecError as exc:
            raise SpecError(str(exc), start.line, start.column) from None

    def bound(self, items):
        return int(items[0]) if items else None


def _expected(exc: lark.exceptions.UnexpectedInput) -> str:
    names = sorted(getattr(exc, "expected", None) or getattr(exc, "allowed", None) or ())
    words = sorted({_TERMINAL_TEXT.get(n, n) for n in names if not n.startswith("__")})
    return ", ".join(words) if words else "something else"


def parse(text: str, predicates: Mapping[str, Predicate] | None = None) -> Formula:
    """Parse STL text into a :class:`~stlsynth.stl.Formula`.

    Parameters
    ----------
    text
        The formula, e.g. ``"F[0,25] goal & G[0,25] !obs1 & (F[0,25] t1 | F[0,25] t2)"``.
    predicates
        The predicates that names in ``text`` refer to. A predicate whose ``name`` differs
        from its key is renamed to the key, so ``str`` of the result round-trips.

    Returns
    -------
    Formula

    Raises
    ------
    SpecError
        A syntax error (with line, column and what was expected there), an unknown predicate
        name, or an invalid interval or threshold.

    Examples
    --------
    >>> from stlsynth.stl import parse
    >>> print(parse("G[0,10] (x[0] > 1 -> F[0,3] x[1] < 2)"))
    G[0,10] (x[0] > 1.0 -> F[0,3] (x[1] < 2.0))
    """
    if not isinstance(text, str):
        raise SpecError(f"formula text must be a string, got {type(text).__name__}")
    named: dict[str, Predicate] = {}
    for key, pred in (predicates or {}).items():
        if not isinstance(pred, Predicate):
            raise SpecError(f"predicates[{key!r}] must be a Predicate, got {type(pred).__name__}")
        named[key] = pred if pred.name == key else dataclasses.replace(pred, name=key)
    try:
        tree = _parser().parse(text)
    except lark.exceptions.UnexpectedCharacters as exc:
        raise SpecError(
            f"unexpected character {text[exc.pos_in_stream]!r}; expected {_expected(exc)}",
            exc.line,
            exc.column,
        ) from None
    except lark.exceptions.UnexpectedToken as exc:
        token = exc.token
        what = "end of the formula" if token.type == "$END" else repr(str(token))
        if token.type == "$END" or token.line is None:
            line, column = _last_line(text), _last_column(text)
        else:
            line, column = token.line, token.column
        raise SpecError(f"unexpected {what}; expected {_expected(exc)}", line, column) from None
    except lark.exceptions.UnexpectedEOF as exc:
        raise SpecError(
            f"unexpected end of the formula; expected {_expected(exc)}",
            _last_line(text),
            _last_column(text),
        ) from None
    except RecursionError:
        raise SpecError("formula is nested too deeply") from None
    try:
        return _ToFormula(named).transform(tree)
    except lark.exceptions.VisitError as exc:
        if isinstance(exc.orig_exc, SpecError):
            raise exc.orig_exc from None
        raise
    except RecursionError:
        raise SpecError("formula is nested too deeply") from None


def _last_line(text: str) -> int:
    return text.count("\n") + 1


def _last_column(text: str) -> int:
    return len(text) - (text.rfind("\n") + 1) + 1
