"""A JSON codec for frozen dataclasses of scalars, tuples, dicts and nested records: the
form in which the stages' results are written to a run folder and read back, every field
checked against its type hint on the way in, a wrong one named in one line
(``evaluate.json: field 'metrics.single.accuracy' must be a number, got 'x'``).

It is JSON's counterpart of :func:`stlsynth.validation.check_fields`, which checks a
configuration's fields: JSON has no tuples (lists are read as tuples), objects keyed by
names are dicts of rows, a number may be NaN (a mean over nothing), and a record's
fields are read by name, so the checks differ from a configuration's.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

from stlsynth.errors import StlsynthError
from stlsynth.validation import show

__all__ = ["JsonRecord", "decode", "encode", "refuse"]

R = TypeVar("R", bound="JsonRecord")

_SCALARS = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}


def refuse(source: str, where: str, problem: str) -> StlsynthError:
    """The error for the field at ``where`` of the file ``source``: ``problem`` in words."""
    return StlsynthError(f"{source}: field {where!r} {problem}")


def _scalar(value: Any, hint: type, source: str, where: str) -> Any:
    """``value`` as the scalar type ``hint``; an int is accepted as a float."""
    wanted = (int, float) if hint is float else hint
    if isinstance(value, bool) is not (hint is bool) or not isinstance(value, wanted):
        raise refuse(source, where, f"must be {_SCALARS[hint]}, got {show(value)}")
    return float(value) if hint is float else value


def decode(value: Any, hint: Any, source: str, where: str) -> Any:
    """``value`` (parsed JSON) as the type ``hint``, checked all the way down."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return decode(value, inner, source, where)
    if isinstance(hint, type) and issubclass(hint, JsonRecord):
        return hint.decode(value, source, where)
    if dataclasses.is_dataclass(hint):
        return _decode_fields(hint, value, source, where)
    if origin is tuple:
        if not isinstance(value, list):
            raise refuse(source, where, f"must be a list, got {show(value)}")
        return tuple(decode(v, args[0], source, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise refuse(source, where, f"must be an object, got {show(value)}")
        return {k: decode(v, args[1], source, f"{where}.{k}") for k, v in value.items()}
    return _scalar(value, hint, source, where)


def _decode_fields(cls: type, data: Any, source: str, where: str) -> Any:
    """An instance of the dataclass ``cls`` from the JSON object ``data``."""
    if not isinstance(data, dict):
        raise refuse(source, where or "(top level)", f"must be an object, got {show(data)}")
    prefix = f"{where}." if where else ""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    # A field with a default may be absent (the writer left it at its default).
    missing = [f.name for f in fields if f.name not in data and _no_default(f)]
    if missing:
        raise refuse(source, prefix + missing[0], "is missing")
    unknown = [k for k in data if k not in names]
    if unknown:
        raise refuse(source, prefix + str(unknown[0]), "is not one of this result's fields")
    return cls(**{n: decode(data[n], hints[n], source, prefix + n) for n in names if n in data})


def _no_default(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def encode(value: Any) -> Any:
    """The JSON form of a result, a row, a tuple, a dict or a scalar."""
    if isinstance(value, JsonRecord):
        return value.to_json()
    if dataclasses.is_dataclass(value):
        return {f.name: encode(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [encode(v) for v in value]
    if isinstance(value, dict):
        return {k: encode(v) for k, v in value.items()}
    return value


class JsonRecord:
    """``to_json``/``from_json`` for a frozen dataclass of scalars, tuples, dicts and rows."""

    artifact: ClassVar[str] = "result"
    """The file of the run folder the record mirrors, named in messages."""

    def to_json(self) -> dict:
        """The record as the JSON object its stage writes."""
        return {f.name: encode(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_json(cls: type[R], data: Mapping[str, Any]) -> R:
        """Read a record from its JSON object.

        Raises
        ------
        StlsynthError
            Naming the first field that is missing, unknown or of the wrong type.
        """
        return cls.decode(data, cls.artifact, "")

    @classmethod
    def decode(cls: type[R], data: Any, source: str, where: str) -> R:
        """Read a record found at ``where`` in the file ``source`` (see :meth:`from_json`)."""
        return _decode_fields(cls, data, source, where)
