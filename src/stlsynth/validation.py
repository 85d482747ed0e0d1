"""Declared ranges of option fields, and the one checker every options dataclass calls.

A field states its constraints where it is declared::

    @dataclass(frozen=True)
    class Options:
        seed: int = option(0, at_least(0))
        lr: float = option(1e-3, positive())
        hidden: tuple[int, ...] = option((64,), non_empty(), each(at_least(1)))

        def __post_init__(self) -> None:
            check_fields(self, "train")

:func:`check_fields` checks every field against its type hint first (an ``int`` field takes
an integer of magnitude at most :data:`MAX_INTEGER` and not a bool; a ``float`` field takes
any real number and stores it as a ``float``, always finite; a ``tuple`` takes a list or
tuple of the right length; a ``Literal`` one of its choices), then against the declared
rules, and stores the normalised value. The first failure raises a :class:`FieldError`, a
:class:`~stlsynth.errors.ConfigError` (hence a ``ValueError``) of one line naming
``section.key``, e.g. ``solve.seed must be >= 0, got -1``; a configuration reader names the
key by where it read it (:meth:`FieldError.readdressed`).

A field also states, once, how it enters the cache keys of the stages that use it (a
:class:`KeyRole`, read by :func:`stlsynth.stages.keys.stage_key`)::

    workers: int = option(0, at_least(0), affects_results=False)  # where work runs
    rounds: int = option(2, at_least(0), first_stage="refine")
    ipopt: IpoptOptions = field(
        default_factory=IpoptOptions, metadata=nested(used_if=("solver", "ipopt", "hybrid"))
    )

and nested options whose keys a configuration file writes in the table of the options that
hold them are declared with ``metadata=nested(inline=True)``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import reprlib
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from stlsynth.errors import ConfigError

__all__ = [
    "MAX_C_INT",
    "MAX_INTEGER",
    "MAX_SEED",
    "Box",
    "Each",
    "FieldError",
    "Interval",
    "KeyRole",
    "NonEmpty",
    "Ordered",
    "Rule",
    "Table",
    "at_least",
    "at_most",
    "between",
    "box",
    "check_fields",
    "each",
    "field_key_role",
    "field_rules",
    "frozen",
    "is_inline",
    "nested",
    "non_empty",
    "option",
    "ordered",
    "positive",
    "same_as",
    "seed_option",
    "show",
    "typed_value",
]

#: The largest seed: every random generator the project seeds takes it.
MAX_SEED = 2**32 - 1

#: The largest magnitude of any integer field (a count, a size, a seed): larger values
#: would overflow the fixed-width integers of the libraries they reach.
MAX_INTEGER = MAX_SEED

#: The largest value of a field handed to a C ``int`` (an IPOPT iteration limit).
MAX_C_INT = 2**31 - 1

_RULES = "stlsynth.rules"
_KEY_ROLE = "stlsynth.key_role"
_INLINE = "stlsynth.inline"


class _Short(reprlib.Repr):
    """``repr`` cut short, with tuples shown as the lists a configuration file writes."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel, self.maxstring, self.maxother, self.maxlong = 3, 40, 40, 40

    def repr_tuple(self, x: tuple, level: int) -> str:
        return self.repr_list(list(x), level)


_SHOW = _Short()


def show(value: Any) -> str:
    """A short one-line ``repr`` of a value for error messages (tuples as lists)."""
    return _SHOW.repr(value)


class FieldError(ConfigError):
    """A value of one field that its type or declared rules refuse.

    Parameters
    ----------
    key
        The field, with indices into it where one entry is wrong (``hidden_a[0]``); ``""``
        for the options as a whole.
    problem
        What is wrong, e.g. ``"must be >= 0, got -1"``.
    section
        Where the options belong (``"solve.ipopt"``), or ``None``.
    colon
        Whether a colon separates the key from the problem: ``ipopt: no starts enabled``
        rather than ``solve.seed must be >= 0, got -1``.
    """

    def __init__(self, key: str, problem: str, section: str | None = None, colon: bool = False):
        self.key, self.problem, self.section, self.colon = key, problem, section, colon
        where = ".".join(part for part in (section, key) if part)
        super().__init__(f"{where}{':' if colon else ''} {problem}")

    def readdressed(self, section: str | None) -> FieldError:
        """The same error, naming the key under ``section``."""
        return FieldError(self.key, self.problem, section, self.colon)


# ------------------------------------------------------------------------------ rules


class Rule:
    """A constraint on one value; subclasses say what they require."""

    def problem(self, value: Any) -> str | None:
        """What is wrong with ``value`` (``None``: nothing)."""
        raise NotImplementedError

    def check(self, value: Any, key: str) -> None:
        """Raise a :class:`FieldError` naming ``key`` if ``value`` breaks the rule."""
        problem = self.problem(value)
        if problem is not None:
            raise FieldError(key, f"{problem}, got {show(value)}")


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)


@dataclass(frozen=True)
class Interval(Rule):
    """``lo <= value <= hi`` (strict where open); the values in ``also`` are allowed too."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    also: tuple[float, ...] = ()

    def contains(self, value: float) -> bool:
        """Whether the rule allows ``value``."""
        if value in self.also:
            return True
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def problem(self, value: Any) -> str | None:
        return None if self.contains(value) else f"must be {self.describe()}"

    def describe(self) -> str:
        """The allowed values in words: ``>= 0``, ``in (0, 1]``, ``0 or >= 2``."""
        if math.isinf(self.hi):
            text = f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        elif math.isinf(self.lo):
            text = f"{'<' if self.hi_open else '<='} {_num(self.hi)}"
        else:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            text = f"in {left}{_num(self.lo)}, {_num(self.hi)}{right}"
        return " or ".join([*(_num(v) for v in self.also), text])


@dataclass(frozen=True)
class NonEmpty(Rule):
    """A list with at least one entry."""

    def problem(self, value: Any) -> str | None:
        return "must not be empty" if len(value) == 0 else None


@dataclass(frozen=True)
class Ordered(Rule):
    """A range ``[min, max]`` with ``min <= max`` (``min < max`` if ``strict``)."""

    strict: bool = False

    def problem(self, value: Any) -> str | None:
        lo, hi = value
        if lo < hi or (lo == hi and not self.strict):
            return None
        return f"must be [min, max] with min {'<' if self.strict else '<='} max"


@dataclass(frozen=True)
class Box(Rule):
    """A box ``[[x_min, y_min], [x_max, y_max]]`` with every min below its max."""

    def problem(self, value: Any) -> str | None:
        lo, hi = value
        if all(a < b for a, b in zip(lo, hi, strict=True)):
            return None
        return "must be [[x_min, y_min], [x_max, y_max]] with each min below its max"


@dataclass(frozen=True)
class Each(Rule):
    """Every entry of a list obeys ``rules`` (the error names the entry, ``key[i]``)."""

    rules: tuple[Rule, ...]

    def problem(self, value: Any) -> str | None:
        """Nothing about the list as a whole (:meth:`check` names the wrong entry)."""
        return None

    def check(self, value: Any, key: str) -> None:
        for i, entry in enumerate(value):
            for rule in self.rules:
                rule.check(entry, f"{key}[{i}]")


def at_least(lo: float) -> Interval:
    """``value >= lo``."""
    return Interval(lo=lo)


def at_most(hi: float) -> Interval:
    """``value <= hi``."""
    return Interval(hi=hi)


def positive() -> Interval:
    """``value > 0``."""
    return Interval(lo=0, lo_open=True)


def between(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Interval:
    """``lo <= value <= hi``, either end open on request."""
    return Interval(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open)


def non_empty() -> NonEmpty:
    """A list with at least one entry."""
    return NonEmpty()


def ordered(strict: bool = False) -> Ordered:
    """A pair ``[min, max]`` with ``min <= max`` (``<`` if ``strict``)."""
    return Ordered(strict)


def box() -> Box:
    """A box ``[[x_min, y_min], [x_max, y_max]]`` with every min below its max."""
    return Box()


def each(*rules: Rule) -> Each:
    """Apply ``rules`` to every entry of a list."""
    return Each(rules)


# ---------------------------------------------------------------------- declarations


@dataclass(frozen=True)
class KeyRole:
    """How a field enters the cache keys of the stages (see :func:`stlsynth.stages.keys.stage_key`).

    Parameters
    ----------
    affects_results
        ``False`` for a field that says only where or how fast work runs, never what it
        computes: it enters no key, so changing it reuses every result.
    first_stage
        The first stage whose key the field enters (and every later one's); ``""``: the
        first stage that reads the field's section.
    used_if
        ``(field, value, ...)``: the field enters the keys only while the field ``field`` of
        the same options holds one of the values (options of a solver not in use do not
        count); empty: always.
    effective
        The attribute of the options that holds the value the field takes in effect (a 0
        that means "the default" resolved), which the key holds instead; ``""``: the field.
    omit_default
        Whether the field enters no key while it holds its default: for a field added after
        results were computed with what is now its default, so they stay valid.
    """

    affects_results: bool = True
    first_stage: str = ""
    used_if: tuple[str, ...] = ()
    effective: str = ""
    omit_default: bool = False

    def __post_init__(self) -> None:
        if self.used_if and len(self.used_if) < 2:
            raise ValueError(f"used_if needs a field and at least one value, got {self.used_if}")

    def counts(self, options: Any) -> bool:
        """Whether the field enters the keys for these ``options`` (those that hold it)."""
        if not self.affects_results:
            return False
        return not self.used_if or getattr(options, self.used_if[0]) in self.used_if[1:]


def option(
    default: Any,
    *rules: Rule,
    affects_results: bool = True,
    first_stage: str = "",
    used_if: tuple[str, ...] = (),
    effective: str = "",
    omit_default: bool = False,
) -> Any:
    """A dataclass field with ``default``, the declared ``rules`` and its :class:`KeyRole`."""
    role = KeyRole(affects_results, first_stage, used_if, effective, omit_default)
    return dataclasses.field(default=default, metadata={_RULES: rules, _KEY_ROLE: role})


def nested(*, inline: bool = False, used_if: tuple[str, ...] = ()) -> dict[str, Any]:
    """The metadata of a field of nested options, for ``dataclasses.field``.

    Parameters
    ----------
    inline
        Whether a configuration file writes the nested options' keys in the table of the
        options holding them (``[train] epochs = 30``) rather than in a table of their own.
    used_if
        As :attr:`KeyRole.used_if`.
    """
    return {_KEY_ROLE: KeyRole(used_if=used_if), _INLINE: inline}


def seed_option(default: int = 0) -> Any:
    """A seed field: an integer in ``[0, MAX_SEED]``."""
    return option(default, at_least(0), at_most(MAX_SEED))


def same_as(cls: type, name: str) -> Any:
    """A field with the default and the rules of field ``name`` of dataclass ``cls``."""
    source = next(f for f in dataclasses.fields(cls) if f.name == name)
    return dataclasses.field(default=source.default, metadata=source.metadata)


def field_rules(f: dataclasses.Field) -> tuple[Rule, ...]:
    """The rules declared on a dataclass field (empty where none are)."""
    return tuple(f.metadata.get(_RULES, ()))


def field_key_role(f: dataclasses.Field) -> KeyRole:
    """How a dataclass field enters the cache keys (the default role where none is declared:
    it affects the results)."""
    return f.metadata.get(_KEY_ROLE, _COUNTS)


def is_inline(f: dataclasses.Field) -> bool:
    """Whether a field of nested options is written in the table of the options holding it."""
    return bool(f.metadata.get(_INLINE, False))


_COUNTS = KeyRole()


# --------------------------------------------------------------------------- checker


def check_fields(options: Any, section: str | None) -> None:
    """Check every field of a dataclass instance against its type and declared rules.

    Stores the normalised values (``float`` for a number in a ``float`` field, tuples for
    lists) on ``options``, which may be frozen.

    Parameters
    ----------
    options
        A dataclass instance (called from its ``__post_init__``).
    section
        Named in the error before the key (``"solve"`` gives ``solve.seed``), or ``None``.

    Raises
    ------
    FieldError
        For the first field whose value is of the wrong type or out of range.
    """
    hints = _hints(type(options))
    for f in dataclasses.fields(options):
        if not f.init:
            continue
        try:
            value = _typed(getattr(options, f.name), hints[f.name], f.name)
            if value is not None:
                for rule in field_rules(f):
                    rule.check(value, f.name)
        except FieldError as exc:
            raise exc.readdressed(section) from None
        object.__setattr__(options, f.name, value)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def typed_value(value: Any, tp: Any, key: str) -> Any:
    """``value`` checked against the type hint ``tp`` and normalised (lists as tuples,
    ``float`` for a number in a ``float`` field), as :func:`check_fields` checks a field.

    Raises
    ------
    FieldError
        Naming ``key``, for a value of the wrong type.
    """
    return _typed(value, tp, key)


def _typed(value: Any, tp: Any, key: str) -> Any:
    """``value`` checked against type hint ``tp`` and normalised."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return _choice(value, typing.get_args(tp), key)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        return _union(value, args, key)
    if origin is tuple:
        return _tuple(value, typing.get_args(tp), key)
    check = _SCALARS.get(tp)
    if check is not None:
        return check(value, key)
    if dataclasses.is_dataclass(tp) and not isinstance(value, tp):
        raise FieldError(key, f"must be {tp.__name__} options, got {show(value)}")
    return value


def _union(value: Any, types_: list[Any], key: str) -> Any:
    """``value`` as the first of ``types_`` that it checks as."""
    if len(types_) == 1:
        return _typed(value, types_[0], key)
    for tp in types_:
        try:
            return _typed(value, tp, key)
        except FieldError:
            pass
    wanted = ", or ".join(_described(tp) for tp in types_)
    raise FieldError(key, f"must be {wanted}, got {show(value)}")


def _described(tp: Any) -> str:
    """What a value of type hint ``tp`` is, in the words of the errors."""
    if typing.get_origin(tp) is Literal:
        return _alternatives(typing.get_args(tp))
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _choice(value: Any, choices: tuple[Any, ...], key: str) -> Any:
    if isinstance(value, str) and value in choices:
        return value
    raise FieldError(key, f"must be {_alternatives(choices)}, got {show(value)}")


def _alternatives(choices: tuple[Any, ...]) -> str:
    """``a, b or c``."""
    names = [str(c) for c in choices]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _tuple(value: Any, args: tuple[Any, ...], key: str) -> tuple[Any, ...]:
    if not isinstance(value, list | tuple):
        raise FieldError(key, f"must be a list, got {show(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_typed(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
    if len(value) != len(args):
        raise FieldError(key, f"must be a list of {len(args)} entries, got {show(value)}")
    return tuple(_typed(v, a, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))


def _bool(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise FieldError(key, f"must be true or false, got {show(value)}")
    return value


def _int(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise FieldError(key, f"must be an integer, got {show(value)}")
    if value > MAX_INTEGER:
        raise FieldError(key, f"must be <= {MAX_INTEGER}, got {value}")
    if value < -MAX_INTEGER:
        raise FieldError(key, f"must be >= {-MAX_INTEGER}, got {value}")
    return int(value)


def _float(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise FieldError(key, f"must be a number, got {show(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise FieldError(key, f"must be a finite number, got {show(value)}")
    return number


def _str(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise FieldError(key, f"must be a string, got {show(value)}")
    return value


class Table(Mapping[str, Any]):
    """A TOML table as an immutable, hashable mapping that keeps its order.

    Configurations freeze nested tables of scenario options into tables, so a configuration
    stays hashable; lists inside become tuples.
    """

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | None = None):
        self._items = tuple((str(k), frozen(v)) for k, v in (items or {}).items())

    def __getitem__(self, key: str) -> Any:
        for k, v in self._items:
            if k == key:
                return v
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return (k for k, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(self._items)

    def __eq__(self, other: object) -> bool:
        # Order counts (it is the drawing order of a task's object sets), as in the hash.
        return isinstance(other, Mapping) and tuple(self.items()) == tuple(
            (k, frozen(v)) for k, v in other.items()
        )

    def __repr__(self) -> str:
        return f"Table({dict(self._items)!r})"


def frozen(value: Any) -> Any:
    """``value`` with lists as tuples and tables as :class:`Table` (hashable), recursively."""
    if isinstance(value, list | tuple):
        return tuple(frozen(v) for v in value)
    if isinstance(value, Mapping) and not isinstance(value, Table):
        return Table(value)
    return value


def _table(value: Any, key: str) -> Table:
    if not isinstance(value, Mapping):
        raise FieldError(key, f"must be a table, got {show(value)}")
    return Table(value)


_SCALARS: dict[Any, Callable[[Any, str], Any]] = {
    bool: _bool,
    int: _int,
    float: _float,
    str: _str,
    Table: _table,
}
