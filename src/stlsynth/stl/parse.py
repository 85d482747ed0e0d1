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

Limits: a text of at most :data:`MAX_LENGTH` characters (``max_length=`` raises or lowers it
for one call) whose formula also prints (``str``, which writes numbers and intervals in full)
in at most that many, and a formula nested at most
:data:`~stlsynth.stl.formula.MAX_DEPTH` levels deep (nodes on the longest root-to-leaf path,
the predicate included; parentheses do not count). Longer or deeper input raises
:class:`~stlsynth.errors.SpecError`, the depth error with the position of the operator that
goes past the limit. The text is parsed (LALR) and turned into a formula without recursion, so
any text within the length limit gives a formula or a ``SpecError``; a formula that parses
prints, parses back to itself and evaluates without exhausting the stack.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from functools import lru_cache
from typing import Any

import lark

from stlsynth.errors import SpecError
from stlsynth.stl import formula as nodes
from stlsynth.stl.formula import MAX_DEPTH, Formula, Predicate
from stlsynth.stl.predicates import comparison

__all__ = ["MAX_DEPTH", "MAX_LENGTH", "parse"]

#: The longest formula text :func:`parse` accepts, in characters, and the longest ``str`` of a
#: formula it returns (so that the text parses back). Parsing takes time linear in the length;
#: the limit bounds it, far above the length of any hand-written specification. A caller with
#: a longer, generated one passes ``parse(text, max_length=...)``.
MAX_LENGTH = 20_000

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
    return lark.Lark(_GRAMMAR, parser="lalr", maybe_placeholders=False, propagate_positions=True)


def _int(token: lark.Token, what: str) -> int:
    try:
        return int(token)
    except ValueError:  # more digits than Python converts
        raise SpecError(f"{what} has too many digits", token.line, token.column) from None


class _ToFormula:
    """Builds a formula from the parse tree bottom-up with an explicit stack (no recursion,
    so the depth of the tree is limited only by :data:`MAX_DEPTH`)."""

    def __init__(self, predicates: Mapping[str, Predicate]):
        self._predicates = predicates

    def transform(self, tree: lark.Tree) -> Formula:
        """The formula of ``tree``, children before parents."""
        todo: list[tuple[Any, bool]] = [(tree, False)]
        done: list[Any] = []
        while todo:
            node, ready = todo.pop()
            if not isinstance(node, lark.Tree):
                done.append(node)
            elif not ready:
                todo.append((node, True))
                todo.extend((child, False) for child in reversed(node.children))
            else:
                count = len(node.children)
                items = done[len(done) - count :]
                del done[len(done) - count :]
                done.append(self._build(node, items))
        return done[0]

    def _build(self, node: lark.Tree, items: list[Any]) -> Any:
        rule: Callable[[list[Any]], Any] = getattr(self, str(node.data))
        try:
            return rule(items)
        except SpecError as exc:
            if exc.line is not None or node.meta.empty:
                raise
            raise SpecError(str(exc), node.meta.line, node.meta.column) from None

    def start(self, items):
        return items[0]

    def implies(self, items):
        return nodes.Implies(items[0], items[-1])

    def or_(self, items):
        return nodes.Or(*[i for i in items if isinstance(i, Formula)])

    def and_(self, items):
        return nodes.And(*[i for i in items if isinstance(i, Formula)])

    def until(self, items):
        left, *rest = items
        interval = rest[0] if len(rest) == 2 else nodes.Interval(0, None)
        return nodes.Until(left, rest[-1], interval)

    def not_(self, items):
        return nodes.Not(items[-1])

    def eventually(self, items):
        interval = items[0] if len(items) == 2 else nodes.Interval(0, None)
        return nodes.Eventually(items[-1], interval)

    def always(self, items):
        interval = items[0] if len(items) == 2 else nodes.Interval(0, None)
        return nodes.Always(items[-1], interval)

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
        return _int(items[0], "component index")

    def compare(self, items):
        index, op, value = items
        return self._comparison(index, str(op), value)

    def compare_reversed(self, items):
        value, op, index = items
        flipped = {">": "<", "<": ">", ">=": "<=", "<=": ">="}[str(op)]
        return self._comparison(index, flipped, value)

    def _comparison(self, index, op, value):
        try:
            return comparison(index, op, float(value))
        except SpecError as exc:
            raise SpecError(str(exc), value.line, value.column) from None

    def interval(self, items):
        start, end = items[0], items[-1]
        try:
            return nodes.Interval(_int(start, "interval start"), end)
        except SpecError as exc:
            raise SpecError(str(exc), start.line, start.column) from None

    def bound(self, items):
        return _int(items[0], "interval end") if items else None


def _expected(exc: lark.exceptions.UnexpectedInput) -> str:
    names = sorted(getattr(exc, "expected", None) or getattr(exc, "allowed", None) or ())
    words = sorted({_TERMINAL_TEXT.get(n, n) for n in names if not n.startswith("__")})
    return ", ".join(words) if words else "something else"


def parse(
    text: str,
    predicates: Mapping[str, Predicate] | None = None,
    *,
    max_length: int = MAX_LENGTH,
) -> Formula:
    """Parse STL text into a :class:`~stlsynth.stl.Formula`.

    Parameters
    ----------
    text
        The formula, e.g. ``"F[0,25] goal & G[0,25] !obs1 & (F[0,25] t1 | F[0,25] t2)"``, at
        most ``max_length`` characters, nested at most :data:`MAX_DEPTH` levels deep.
    predicates
        The predicates that names in ``text`` refer to. A predicate whose ``name`` differs
        from its key is renamed to the key, so ``str`` of the result round-trips.
    max_length
        The longest text accepted, and the longest ``str`` of the formula returned (so that
        it parses back with the same limit), in characters; default :data:`MAX_LENGTH`.
        Parsing takes time linear in the length: raise it for a long generated
        specification, e.g. ``max_length=50_000``.

    Returns
    -------
    Formula
        ``parse(str(phi), predicates) == phi``.

    Raises
    ------
    SpecError
        A syntax error (with line, column and what was expected there), an unknown predicate
        name, an invalid interval or threshold, a text longer than ``max_length`` or a
        formula whose ``str`` is, or a formula nested deeper than :data:`MAX_DEPTH` (with the
        position where it goes past).
    ValueError
        When ``max_length`` is not an integer >= 1.

    Examples
    --------
    >>> from stlsynth.stl import parse
    >>> print(parse("G[0,10] (x[0] > 1 -> F[0,3] x[1] < 2)"))
    G[0,10] (x[0] > 1.0 -> F[0,3] (x[1] < 2.0))
    """
    if not isinstance(text, str):
        raise SpecError(f"formula text must be a string, got {type(text).__name__}")
    limit = _length_limit(max_length)
    if len(text) > max_length:
        raise SpecError(f"formula text has {len(text)} characters; the limit is {limit}")
    named = _named_predicates(predicates)
    formula = _ToFormula(named).transform(_syntax_tree(text))
    printed = len(str(formula))
    if printed > max_length:  # str(formula) must parse back, and it can be longer than text
        raise SpecError(
            f"formula prints to {printed} characters (numbers in full, intervals and spaces "
            f"written out); the limit is {limit}"
        )
    return formula


def _length_limit(max_length: Any) -> str:
    """How a message names the length limit ``max_length`` (ValueError if it is not one)."""
    if isinstance(max_length, bool) or not isinstance(max_length, int) or max_length < 1:
        raise ValueError(f"max_length must be an integer >= 1, got {max_length!r}")
    if max_length == MAX_LENGTH:
        return f"MAX_LENGTH = {MAX_LENGTH} (parse(..., max_length=N) raises it)"
    return f"max_length = {max_length}"


def _named_predicates(predicates: Mapping[str, Predicate] | None) -> dict[str, Predicate]:
    if predicates is not None and not isinstance(predicates, Mapping):
        raise SpecError(
            f"predicates must be a mapping of names to predicates, got {type(predicates).__name__}"
        )
    named: dict[str, Predicate] = {}
    for key, pred in (predicates or {}).items():
        if not isinstance(pred, Predicate):
            raise SpecError(f"predicates[{key!r}] must be a Predicate, got {type(pred).__name__}")
        if pred.name == key:
            named[key] = pred
        elif not dataclasses.is_dataclass(pred):
            raise SpecError(f"predicates[{key!r}] is named {pred.name!r} and cannot be renamed")
        else:
            named[key] = dataclasses.replace(pred, name=key)
    return named


@lru_cache(maxsize=32)  # a scenario parses the same text for every batch of parameters
def _syntax_tree(text: str) -> lark.Tree:
    """The syntax tree of ``text`` (shared between calls: the transformer only reads it)."""
    try:
        return _parser().parse(text)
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


def _last_line(text: str) -> int:
    return text.count("\n") + 1


def _last_column(text: str) -> int:
    return len(text) - (text.rfind("\n") + 1) + 1
