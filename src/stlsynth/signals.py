"""Reading signal files: ``.npy`` arrays and ``.csv`` tables, checked before they are trusted.

A signal file holds one signal of shape (T+1, n) or a batch of shape (B, T+1, n): ``T+1``
steps of ``n`` real components. Nothing in a file is taken on trust:

* ``.npy``: the header is read and checked first. Only real integer or floating-point dtypes
  are accepted (never objects, which would need unpickling, nor structured, complex, boolean,
  string or time dtypes), and the shape the header declares must account for exactly the bytes
  the file holds, so a corrupt header can neither allocate more than the file's size nor be
  read past its end.
* ``.csv``: UTF-8 text (a leading byte-order mark is ignored), a row per step and a
  comma-separated column per component. The first row is a header only when every cell of it
  is a plain ASCII name (an ASCII letter or ``_``, then letters, digits, ``_ . [ ] ( ) -`` or
  spaces) and none is a number; every other row, the first included, must hold a decimal
  number in every cell. Lines starting with ``#`` are skipped, and so are blank lines before
  the first row and after the last (a blank line between rows could be a missing value: it
  is refused).

Every value must be finite. Whatever is wrong is a :class:`~stlsynth.errors.SignalError`
naming the file and, for a CSV, the line and column.
"""

from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path
from tokenize import TokenError
from typing import BinaryIO

import numpy as np
from numpy.lib import format as npy_format

from stlsynth.errors import SignalError

__all__ = ["load_signal"]

# A decimal number as a CSV cell may write it (ASCII digits, no digit-group underscores),
# and the words Python reads as non-finite floats: those are refused as non-finite.
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_CELL_SPACE = " \t"
# A header cell: a plain ASCII name, so that a number in another script is never taken for one.
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.\[\]() -]*", re.ASCII)
_ZIP_MAGIC = b"PK\x03\x04"
_SHOWN_CHARS = 24
# What numpy's header reader raises on a header of corrupt text (tokenizer included).
_HEADER_ERRORS = (
    ValueError,
    TypeError,
    SyntaxError,
    TokenError,
    RecursionError,
    MemoryError,
    OverflowError,
)


def load_signal(path: str | Path) -> np.ndarray:
    """Read a signal from a ``.npy`` or ``.csv`` file.

    Parameters
    ----------
    path
        A ``.npy`` file holding an array of shape (T+1, n) or (B, T+1, n), or a ``.csv``
        file holding one signal (a row per step, a column per component, an optional header
        row of names).

    Returns
    -------
    numpy.ndarray
        Shape (B, T+1, n), float64, every value finite.

    Raises
    ------
    SignalError
        The file is missing, not a regular file, unreadable, of another kind than its suffix
        says, corrupt, of a non-real dtype, of the wrong shape, empty, or holds a value that
        is not a finite number.
    """
    path = Path(path)
    name = _describe(path)
    _check_regular_file(path, name)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".csv"):
        raise SignalError(f"{name} must end in .npy or .csv")
    try:
        with path.open("rb") as fp:
            data = _read_npy(fp, name) if suffix == ".npy" else _read_csv(fp.read(), name)
    except OSError as exc:
        raise SignalError(f"{name} cannot be read: {exc.strerror or exc}") from None
    return _as_batch(data, name)


def _describe(path: Path) -> str:
    return f"signal file {str(path)!r}"


def _check_regular_file(path: Path, name: str) -> None:
    """Refuse a path that does not exist, a directory, or a device, pipe or socket."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise SignalError(f"{name} does not exist") from None
    except (OSError, ValueError) as exc:
        raise SignalError(
            f"{name} cannot be read: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    if stat.S_ISDIR(mode):
        raise SignalError(f"{name} is a directory, not a file")
    if not stat.S_ISREG(mode):
        raise SignalError(f"{name} is not a regular file")


# --------------------------------------------------------------------------- .npy


def _read_npy(fp: BinaryIO, name: str) -> np.ndarray:
    """The array of an open ``.npy`` file, its header checked before any data is read."""
    shape, fortran_order, dtype = _read_npy_header(fp, name)
    _check_npy_dtype(dtype, name)
    _check_npy_shape(shape, name)
    count = math.prod(shape)
    expected = count * dtype.itemsize
    available = os.fstat(fp.fileno()).st_size - fp.tell()
    if available != expected:
        raise SignalError(
            f"{name} is corrupt: its .npy header declares shape {shape} of {dtype} "
            f"({expected} bytes of data) but {available} bytes follow the header"
        )
    buffer = fp.read(expected)
    if len(buffer) != expected:
        raise SignalError(f"{name} changed while it was read")
    array = np.frombuffer(buffer, dtype=dtype, count=count)
    return array.reshape(shape, order="F" if fortran_order else "C")


def _read_npy_header(fp: BinaryIO, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, Fortran order and dtype from the header of a ``.npy`` file."""
    start = fp.read(len(_ZIP_MAGIC))
    if not start:
        raise SignalError(f"{name} is empty")
    if start == _ZIP_MAGIC:
        raise SignalError(f"{name} is a zip archive (an .npz?), not a .npy array")
    fp.seek(0)
    try:
        version = npy_format.read_magic(fp)
    except ValueError:
        raise SignalError(f"{name} is not a .npy file (it lacks the .npy magic string)") from None
    readers = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}
    if version not in readers:
        raise SignalError(
            f"{name} uses .npy format version {version[0]}.{version[1]}; "
            "a numeric array is stored in version 1.0 or 2.0"
        )
    try:
        shape, fortran_order, dtype = readers[version](fp)
    except _HEADER_ERRORS as exc:
        message = " ".join(str(exc).split())[:200]
        raise SignalError(f"{name} has a corrupt .npy header: {message}") from None
    return shape, fortran_order, dtype


def _check_npy_dtype(dtype: np.dtype, name: str) -> None:
    """Accept real integers and floats only."""
    if dtype.hasobject:
        raise SignalError(f"{name} holds Python objects (dtype {dtype}); they are never unpickled")
    if dtype.names is not None or dtype.subdtype is not None:
        raise SignalError(
            f"{name} holds a structured array (dtype {dtype}); expected a plain numeric array"
        )
    if dtype.kind == "c":
        raise SignalError(f"{name} holds complex values (dtype {dtype}); a signal is real")
    if dtype.kind not in "iuf":
        raise SignalError(
            f"{name} does not hold numbers (dtype {dtype}); expected integers or floats"
        )


def _check_npy_shape(shape: tuple[int, ...], name: str) -> None:
    """Refuse a shape with negative, non-integer or zero entries, or of a rank but 2 or 3."""
    if not all(type(d) is int and d >= 0 for d in shape):
        raise SignalError(f"{name} has a corrupt .npy header: shape {shape}")
    if len(shape) not in (2, 3):
        raise SignalError(f"{name} holds shape {shape}; expected (T+1, n) or (B, T+1, n)")
    if 0 in shape:
        raise SignalError(f"{name} holds no values (shape {shape})")


# --------------------------------------------------------------------------- .csv


def _read_csv(raw: bytes, name: str) -> np.ndarray:
    """The (rows, columns) values of a CSV signal file's bytes."""
    rows: list[list[float]] = []
    width, width_line, blank = 0, 0, 0
    for number, line in _csv_lines(raw, name):
        if not line.strip(_CELL_SPACE):
            blank = blank or (number if width_line else 0)
            continue
        if blank:
            raise SignalError(f"{name}: line {blank} is blank, between rows")
        cells = [cell.strip(_CELL_SPACE) for cell in line.split(",")]
        if not width_line and _is_header(cells):
            width, width_line = len(cells), number
            continue
        values = [_csv_value(cell, name, number, col) for col, cell in enumerate(cells, 1)]
        if not width_line:
            width, width_line = len(cells), number
        if len(cells) != width:
            raise SignalError(
                f"{name}: line {number} has {len(cells)} columns but line {width_line} has {width}"
            )
        rows.append(values)
    if not rows:
        raise SignalError(f"{name} holds no data rows")
    return np.array(rows, dtype=np.float64)


def _csv_lines(raw: bytes, name: str) -> list[tuple[int, str]]:
    """The (1-based number, text) of each line that is not a comment."""
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise SignalError(
            f"{name}: line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})"
        ) from None
    lines = []
    for number, line in enumerate(text.split("\n"), 1):
        line = line.removesuffix("\r")
        if not line.strip(_CELL_SPACE).startswith("#"):
            lines.append((number, line))
    return lines


def _is_number(cell: str) -> bool:
    return bool(_NUMBER.fullmatch(cell) or _NONFINITE.fullmatch(cell))


def _is_header(cells: list[str]) -> bool:
    """A header row: every cell a plain ASCII name (see ``_NAME``), none of them a number."""
    return all(_NAME.fullmatch(cell) and not _is_number(cell) for cell in cells)


def _csv_value(cell: str, name: str, line: int, column: int) -> float:
    """The finite number a data cell holds."""
    where = f"{name}: line {line}, column {column}"
    if not cell:
        raise SignalError(f"{where}: empty cell")
    if "\x00" in cell:
        raise SignalError(f"{where}: a NUL byte in {_show(cell)}")
    if not _is_number(cell):
        raise SignalError(f"{where}: {_show(cell)} is not a number")
    value = float(cell)
    if not math.isfinite(value):
        raise SignalError(f"{where}: {_show(cell)} is not a finite number")
    return value


def _show(cell: str) -> str:
    """A cell as a short quoted literal for a message."""
    if len(cell) > _SHOWN_CHARS:
        return repr(cell[:_SHOWN_CHARS]) + "..."
    return repr(cell)


# --------------------------------------------------------------------------- checks


def _as_batch(data: np.ndarray, name: str) -> np.ndarray:
    """``data`` as float64 of shape (B, T+1, n): no empty axis, every value finite."""
    if 0 in data.shape:
        raise SignalError(f"{name} holds no values (shape {data.shape})")
    with np.errstate(over="ignore", invalid="ignore"):
        values = data.astype(np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        labels = ("step", "component") if values.ndim == 2 else ("signal", "step", "component")
        where = ", ".join(f"{label} {i}" for label, i in zip(labels, index))
        raise SignalError(
            f"{name} holds a value that is not a finite float64, {data[index]}, at {where}"
        )
    return values[None] if values.ndim == 2 else values
