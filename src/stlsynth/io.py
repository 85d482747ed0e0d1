"""Files written atomically (a temporary file, then ``os.replace``) with the permissions the
umask allows, and ``.npz`` archives read without pickle: content that is not a readable
archive raises a one-line error naming the file."""

from __future__ import annotations

import io
import os
import secrets
import struct
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from stlsynth.errors import StlsynthError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "check_writable_place",
    "load_npz",
    "load_npz_bytes",
    "npz_bytes",
    "save_npz",
]


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, whole.

    The file is created with mode ``0o666`` less the process's umask, as ``open`` would.
    """
    path = Path(path)
    check_writable_place(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _new_temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_writable_place(path: Path) -> None:
    """Refuse, naming it, a folder (or other non-file) where the file ``path`` is to go."""
    if path.exists() and not path.is_file():
        raise StlsynthError(f"{path} is not a file but must become one: move or delete it")


def _new_temporary(path: Path) -> tuple[int, Path]:
    """A new, empty, hidden file next to ``path`` (unlike ``mkstemp``, the umask applies)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:  # pragma: no cover - 64 random bits collide
            continue


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The content of an ``.npz`` file holding ``arrays`` (readable without pickle)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays to an ``.npz`` file atomically (readable without pickle)."""
    atomic_write_bytes(Path(path), npz_bytes(arrays))


# What numpy and zipfile raise on damaged archives (found by fuzzing truncated, scribbled and
# random content; see tests/test_io.py).
_UNREADABLE = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    IndexError,
    TypeError,
    OverflowError,
    MemoryError,
    RuntimeError,  # zipfile: "encrypted, password required"; NotImplementedError is one
    SyntaxError,
    struct.error,
    tokenize.TokenError,
    zipfile.BadZipFile,
    zlib.error,
)


def load_npz_bytes(data: bytes, source: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file's content, read without pickle.

    Raises
    ------
    StlsynthError
        One line naming ``source`` when ``data`` is not a readable ``.npz`` archive.
    """
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError("it holds a single array, not named arrays")
        with loaded as npz:
            return {k: npz[k] for k in npz.files}
    except _UNREADABLE as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
    raise StlsynthError(f"{source} is not a readable .npz archive: {reason}")


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file (see :func:`load_npz_bytes`)."""
    return load_npz_bytes(Path(path).read_bytes(), path)
