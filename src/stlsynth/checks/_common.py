"""What the three checks share: one-line failures, calls into user code, number formats."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from stlsynth.errors import CheckError

__all__: list[str] = []


def fail(message: str) -> None:
    """Raise :class:`CheckError` with ``message`` folded onto one line."""
    raise CheckError(" ".join(str(message).split()))


@contextmanager
def calling(what: str) -> Iterator[None]:
    """Turn any exception of the user's code (but a :class:`CheckError`) into one that names
    ``what`` was called: ``"Bicycle.step raised ValueError: ..."``."""
    try:
        yield
    except CheckError:
        raise
    except Exception as exc:
        text = " ".join(str(exc).split()) or "(no message)"
        fail(f"{what} raised {type(exc).__name__}: {text}")


def named(piece: Any, base: type, samples: int) -> str:
    """The class name of ``piece``, an instance of ``base`` (else a CheckError), to be
    tried on ``samples >= 1`` samples (else a ValueError)."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    if isinstance(piece, type):
        what = "a subclass" if issubclass(piece, base) else "not a subclass"
        fail(f"{piece.__name__} is a class ({what} of {base.__name__}); pass an instance")
    name = type(piece).__name__
    if not isinstance(piece, base):
        fail(f"{name} is not a {base.__module__.split('.')[0]} {base.__name__}")
    return name


def call(what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, its exceptions named as :func:`calling` does."""
    with calling(what):
        return fn(*args, **kwargs)


def show(values: Any) -> str:
    """A short one-line text of an array or tensor: ``[0.06, 2.991, 0, 0]`` (4 significant
    digits, at most 8 entries)."""
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    flat = np.asarray(values, dtype=float).ravel()
    text = ", ".join(f"{v:.4g}" for v in flat[:8])
    return f"[{text}{', ...' if len(flat) > 8 else ''}]"


def shape_of(value: Any) -> str:
    """The shape of an array or tensor, or the type of anything else, as text."""
    shape = getattr(value, "shape", None)
    return str(tuple(shape)) if shape is not None else f"a {type(value).__name__}"


def worst(error: np.ndarray) -> tuple[int, ...]:
    """The index of the largest entry of ``error`` (NaN counts as the largest)."""
    error = np.asarray(error, dtype=float)
    error = np.where(np.isnan(error), np.inf, error)
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(error)), error.shape))


def differs(a: Any, b: Any, rtol: float) -> tuple[int, ...] | None:
    """Where ``a`` and ``b`` differ most, relative to ``1 + max(|a|, |b|)``, if by more
    than ``rtol`` (a NaN in one only, or an infinity in one only, differs); else ``None``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(invalid="ignore"):
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        scale = 1.0 + np.maximum(np.abs(a), np.abs(b))
        error = np.where(same, 0.0, np.abs(a - b) / scale)
    bad = np.isnan(error) | (error > rtol)
    return worst(np.where(bad, error, 0.0)) if bad.any() else None
