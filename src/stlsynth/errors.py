"""Exceptions raised by stlsynth.

Every error that bad input can cause is one of these, so a caller (the CLI among them) can
tell a user's mistake from a bug by catching :class:`StlsynthError`.
"""

from __future__ import annotations

__all__ = ["CheckError", "ConfigError", "SignalError", "SpecError", "StlsynthError"]


class StlsynthError(Exception):
    """Base class of the errors that bad input to stlsynth raises."""


class SpecError(StlsynthError, ValueError):
    """An STL specification that cannot be parsed or built.

    Parameters
    ----------
    message
        What is wrong, naming the offending part.
    line, column
        1-based position in the specification text, when the error comes from parsing.
    """

    def __init__(self, message: str, line: int | None = None, column: int | None = None):
        self.line = line
        self.column = column
        if line is not None and column is not None:
            message = f"line {line}, column {column}: {message}"
        super().__init__(message)


class SignalError(StlsynthError, ValueError):
    """A signal (trajectory) or predicate parameter of the wrong shape, type or value."""


class ConfigError(StlsynthError, ValueError):
    """An option or configuration value that is out of range or of the wrong type."""


class CheckError(StlsynthError, AssertionError):
    """A system, scenario or controller that breaks its contract (:mod:`stlsynth.checks`).

    The message is one line naming the contract and the part that fails, e.g.
    ``"Bicycle.step_casadi disagrees with step in state component 2 (theta) by 0.37 ..."``.
    """
