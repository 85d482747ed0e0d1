"""The lock of a run folder: an advisory ``flock`` on its ``.lock``, re-entrant within a
process, which the system releases when its holder dies (see :mod:`stlsynth.rundir`)."""

from __future__ import annotations

import errno
import fcntl
import functools
import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from stlsynth.errors import StlsynthError

__all__ = ["LOCK", "locked", "run_lock"]

log = logging.getLogger("stlsynth.rundir")

LOCK = ".lock"
"""The lock file of a run folder."""


_held: dict[Path, tuple[int, int]] = {}  # lock file -> (descriptor, depth) in this process

F = TypeVar("F", bound=Callable[..., Any])


@contextmanager
def run_lock(run_dir: str | Path, *, create: bool = False) -> Iterator[None]:
    """Hold the lock of ``run_dir`` for the ``with`` block (re-entrant in one process).

    Parameters
    ----------
    run_dir
        The run folder.
    create
        Create the folder if it does not exist (otherwise a missing folder is an error).

    Raises
    ------
    StlsynthError
        When another process holds the lock (the message gives its pid), or the folder
        does not exist and ``create`` is false.
    """
    run_dir = Path(run_dir)
    created = create and not run_dir.exists()
    if create:
        run_dir.mkdir(parents=True, exist_ok=True)
    elif not run_dir.is_dir():
        raise StlsynthError(f"run folder {run_dir} does not exist: run the solve stage first")
    path = (run_dir / LOCK).resolve()
    if path.exists() and not path.is_file():
        raise StlsynthError(f"{path} is not a file but must become one: move or delete it")
    if path in _held:
        fd, depth = _held[path]
        _held[path] = (fd, depth + 1)
    else:
        _held[path] = (_acquire(path), 1)
    failed = False
    try:
        yield
    except BaseException:
        failed = True
        raise
    finally:
        fd, depth = _held.pop(path)
        if depth > 1:
            _held[path] = (fd, depth - 1)
        else:
            path.unlink(missing_ok=True)  # before unlocking: see _acquire
            os.close(fd)
            if created and failed and not any(run_dir.iterdir()):
                run_dir.rmdir()  # a refused command leaves no empty folder behind


def locked(create: bool = False) -> Callable[[F], F]:
    """Decorate a stage ``f(config, run_dir, ...)`` to run holding :func:`run_lock`."""

    def decorate(stage: F) -> F:
        @functools.wraps(stage)
        def wrapper(config: Any, run_dir: str | Path, *args: Any, **kwargs: Any) -> Any:
            with run_lock(run_dir, create=create):
                return stage(config, run_dir, *args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def _acquire(path: Path) -> int:
    """Lock ``path`` for this process; its descriptor. The file then holds our pid.

    A holder deletes the file before it unlocks, so a lock taken on a file that is no
    longer at ``path`` is dropped and taken again on the new one.
    """
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            who = f"pid {holder}" if holder is not None else "another process"
            raise StlsynthError(
                f"run folder {path.parent} is in use by {who} (lock file {path.name}); wait "
                "for it to finish"
            ) from None
        if _is_at(fd, path):
            break
        os.close(fd)
    stale = _read_pid(fd)
    if stale is not None and stale != os.getpid():
        log.warning("run folder %s: taking over the lock of pid %d, gone", path.parent, stale)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _is_at(fd: int, path: Path) -> bool:
    """Whether the open file ``fd`` is still the file at ``path``."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def _read_pid(fd: int) -> int | None:
    """The pid a lock file holds, or None if it holds none."""
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isascii() and text.isdigit() else None
