"""Executors that run independent tasks: a local process pool (the default) or Ray.

Tasks are pure functions of their arguments (every random draw inside comes from seeds in
the arguments), so the results are the same whichever executor runs them, in any order.
"""

from __future__ import annotations

import ctypes
import functools
import os
import signal
import socket
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from stlsynth.errors import StlsynthError

__all__ = [
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "check_reachable",
    "die_with_parent",
    "init_worker",
    "make_executor",
]

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
_WATCH_INTERVAL_S = 0.25  # how often a worker checks that its parent lives
_watching = False  # whether die_with_parent() ran in this process


def _spawned_by_main_thread(ppid: int) -> bool:
    """Whether this process was started by the main thread of its parent (Linux ``/proc``).

    The parent-death signal is sent when the parent *thread* ends: armed in a process
    that another thread started, it would kill the process while its parent lives on.
    """
    try:
        children = Path(f"/proc/{ppid}/task/{ppid}/children").read_text().split()
    except OSError:
        return False
    return str(os.getpid()) in children


def _set_parent_death_signal() -> None:
    """Ask Linux to SIGKILL this process when its parent ends (no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # no prctl in this C library: the watchdog remains
        return
    args = (signal.SIGKILL, 0, 0, 0)
    prctl(ctypes.c_int(_PR_SET_PDEATHSIG), *(ctypes.c_ulong(a) for a in args))


def _watch_parent(ppid: int) -> None:
    while os.getppid() == ppid:
        time.sleep(_WATCH_INTERVAL_S)
    os._exit(1)


def die_with_parent(parent: int | None = None) -> None:
    """Make this process end when its parent process ends, however the parent ends.

    Two mechanisms, so that a parent killed with SIGKILL (which runs no clean-up) leaves
    no worker behind to go on computing and writing files:

    - on Linux, where the parent's main thread started this process, the kernel's
      parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``), which also stops a
      worker busy in C code that holds the GIL;
    - a daemon thread that exits the process (``os._exit``, no clean-up) as soon as
      ``os.getppid()`` is no longer the parent, i.e. the process was handed to another
      parent (as POSIX systems do with orphans; Windows does not, and there this mechanism
      never fires).

    A process whose parent already ended exits at once (``os._exit``): the parent may die
    while this process starts, before either mechanism is armed, and both would then watch
    the process that adopted it.

    Idempotent: later calls in the same process do nothing.

    Parameters
    ----------
    parent
        The parent's pid as the parent recorded it before starting this process
        (``os.getpid()`` there), so that a parent that ended during this process's start-up
        is noticed; ``None``: ``os.getppid()`` now, which is already the adopting process
        when the parent ended before this call.
    """
    global _watching
    if _watching:
        return
    _watching = True
    ppid = os.getppid() if parent is None else parent
    if os.getppid() != ppid:  # the parent ended while this process started
        os._exit(1)
    if _spawned_by_main_thread(ppid):
        _set_parent_death_signal()
    threading.Thread(
        target=_watch_parent, args=(ppid,), name="die-with-parent", daemon=True
    ).start()
    if os.getppid() != ppid:  # the parent ended before the signal was armed
        os._exit(1)


def init_worker(parent: int | None = None) -> None:
    """Set up a worker process (the initializer of a pool's processes).

    The worker dies with its parent (:func:`die_with_parent`), OpenMP does not spin while
    it waits, and torch uses one thread per process (the workers share the cores, and the
    small per-step tensors of training gain nothing from more).

    Parameters
    ----------
    parent
        The parent's pid, recorded by the parent before it started the worker (a pool's
        ``initargs``), so that a worker whose parent ended while it started exits; ``None``:
        the worker's parent now.
    """
    die_with_parent(parent)
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    import torch

    torch.set_num_threads(1)


class Executor(ABC):
    """Runs ``fn(*args)`` for many argument tuples (abstract).

    A subclass says how to start a task (:meth:`starter`), wait for some to finish
    (:meth:`finished`), get a finished task's result (:meth:`result`), and how many tasks
    it keeps started at once (:attr:`in_flight`); :meth:`map_unordered` does the rest.
    """

    in_flight: float = float("inf")
    """How many tasks are started before one finishes."""

    def map_unordered(
        self,
        fn: Callable[..., Any],
        tasks: Sequence[tuple],
        *,
        while_waiting: Callable[[], None] | None = None,
        every: float = 2.0,
    ) -> Iterator[tuple[int, Any]]:
        """Yield ``(task number, result)`` as tasks finish, in any order.

        An exception in a task is raised here; tasks already yielded are unaffected.

        Parameters
        ----------
        fn
            The task function, picklable (a module-level function).
        tasks
            The argument tuple of each task.
        while_waiting
            Called every ``every`` seconds while no task finishes (to follow their
            progress).
        every
            Seconds, > 0.
        """
        start = self.starter(fn)
        pending: dict[Any, int] = {}
        queue = list(enumerate(tasks))[::-1]
        while queue or pending:
            while queue and len(pending) < self.in_flight:
                i, args = queue.pop()
                pending[start(args)] = i
            done = self.finished(list(pending), every)
            if not done and while_waiting is not None:
                while_waiting()
            for handle in done:
                yield pending.pop(handle), self.result(handle)

    @abstractmethod
    def starter(self, fn: Callable[..., Any]) -> Callable[[tuple], Any]:
        """``start(args)``: starts ``fn(*args)`` and returns a handle on the task."""

    @abstractmethod
    def finished(self, handles: list[Any], timeout: float) -> list[Any]:
        """The handles of tasks that have finished, waiting up to ``timeout`` seconds for
        one (an empty list when none has)."""

    @abstractmethod
    def result(self, handle: Any) -> Any:
        """The result of a finished task (its exception raised)."""

    def close(self, wait: bool = True) -> None:  # noqa: B027 - optional hook, a no-op here
        """Release workers (a no-op where there are none).

        Parameters
        ----------
        wait
            Wait for the tasks that are running; False: cancel the pending ones and return
            at once (as after an error or an interrupt).
        """

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        self.close(wait=exc_type is None)


class LocalExecutor(Executor):
    """A pool of ``workers`` processes (``spawn``); with one worker, tasks run in-process,
    one at a time.

    The workers end with this process, even when it is killed, and even while they start:
    each compares its parent with the pid this process recorded before starting it
    (:func:`die_with_parent`).
    At most 2 tasks per worker are started at once, so that an interrupt loses little work.

    Parameters
    ----------
    workers
        Number of processes, >= 1.

    Raises
    ------
    TypeError, ValueError
        When ``workers`` is not an integer, or below 1.
    """

    def __init__(self, workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int):
            raise TypeError(f"workers must be an integer >= 1, got {workers!r}")
        if workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.workers = workers
        self.in_flight = 2 * workers if workers > 1 else 1
        self._pool: ProcessPoolExecutor | None = None

    def starter(self, fn: Callable[..., Any]) -> Callable[[tuple], futures.Future]:
        if self.workers == 1:
            return functools.partial(_run_here, fn)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=get_context("spawn"),
                initializer=init_worker,
                initargs=(os.getpid(),),  # this process, as the workers must find it
            )
        pool = self._pool
        return lambda args: pool.submit(fn, *args)

    def finished(self, handles: list[futures.Future], timeout: float) -> list[futures.Future]:
        return list(futures.wait(handles, timeout, return_when=FIRST_COMPLETED)[0])

    def result(self, handle: futures.Future) -> Any:
        return handle.result()

    def close(self, wait: bool = True) -> None:
        """Shut the pool down; without ``wait`` (an error or an interrupt) its workers are
        stopped too, so that the process ends now rather than when their tasks would."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        # ProcessPoolExecutor stops its workers itself only from Python 3.14 (terminate_workers).
        workers = [] if wait else list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=wait, cancel_futures=True)
        for process in workers:
            process.terminate()


def _run_here(fn: Callable[..., Any], args: tuple) -> futures.Future:
    """``fn(*args)`` run in this process, as a finished future."""
    done: futures.Future = futures.Future()
    try:
        done.set_result(fn(*args))
    except Exception as exc:
        done.set_exception(exc)
    return done


class RayExecutor(Executor):
    """Tasks as Ray remote functions (one CPU each), all started at once.

    Parameters
    ----------
    address
        Address of an existing Ray cluster (``"host:port"``, ``"ray://host:10001"`` or
        ``"auto"``); empty to start a local one. A ``host:port`` is tried first, so that an
        address that cannot be reached is refused at once instead of waited on.
    num_cpus
        CPUs of a local cluster (ignored when connecting to an existing one).
    setting
        The configuration key that gave ``address``, named in errors.

    Where Ray already runs in this process (started by an earlier stage, or by the caller),
    its cluster is used as it is and ``address`` and ``num_cpus`` are not read.

    Raises
    ------
    StlsynthError
        When Ray is not installed, or the cluster at ``address`` cannot be reached.
    """

    def __init__(
        self, address: str = "", num_cpus: int | None = None, setting: str = "ray_address"
    ):
        try:
            import ray
        except ImportError:
            raise StlsynthError(
                "the Ray executor needs Ray, which is not installed (pip install 'stlsynth[ray]')"
            ) from None
        self._ray = ray
        self._running: set[Any] = set()
        if ray.is_initialized():
            return
        kwargs: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": False}
        if address:
            check_reachable(address, setting)
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = num_cpus
        try:
            ray.init(**kwargs, runtime_env={"env_vars": {"OMP_WAIT_POLICY": "passive"}})
        except (ConnectionError, ValueError, RuntimeError) as exc:
            message = " ".join(str(exc).split())
            raise StlsynthError(f"{setting} = {address!r}: Ray cannot start: {message}") from None

    def starter(self, fn: Callable[..., Any]) -> Callable[[tuple], Any]:
        def run(*args: Any) -> Any:
            init_worker()
            return fn(*args)

        remote = self._ray.remote(num_cpus=1)(run)

        def start(args: tuple) -> Any:
            handle = remote.remote(*args)
            self._running.add(handle)
            return handle

        return start

    def finished(self, handles: list[Any], timeout: float) -> list[Any]:
        return self._ray.wait(handles, num_returns=1, timeout=timeout)[0]

    def result(self, handle: Any) -> Any:
        """The task's result; a task's own error is raised as it was raised in the task
        (a :class:`StlsynthError` or ``OSError`` stays one line), a failure of Ray (a
        worker lost, out of memory) as a one-line :class:`StlsynthError`."""
        self._running.discard(handle)
        try:
            return self._ray.get(handle)
        except self._ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, StlsynthError | OSError):
                raise exc.cause from None
            raise
        except self._ray.exceptions.RayError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise StlsynthError(f"a Ray task failed: {first}") from None

    def close(self, wait: bool = True) -> None:
        """Cancel the tasks still running unless ``wait`` (as after an error or an
        interrupt), so that none goes on writing after this process stops."""
        if not wait:
            for handle in self._running:
                self._ray.cancel(handle, force=True)
        self._running.clear()


def check_reachable(address: str, setting: str = "ray_address", timeout: float = 5.0) -> None:
    """Refuse a Ray address ``host:port`` (or ``ray://host:port``) where nothing listens.

    Ray itself waits for minutes on such an address. Other forms (``"auto"``) are left
    to Ray.

    Parameters
    ----------
    address
        The address.
    setting
        The configuration key that gave it, named in the error.
    timeout
        Seconds to wait for the connection.

    Raises
    ------
    StlsynthError
        When no TCP connection to ``host:port`` opens within ``timeout`` seconds.
    """
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        reason = "no answer" if isinstance(exc, TimeoutError) else exc.strerror or str(exc)
        raise StlsynthError(
            f"{setting} = {address!r}: no Ray cluster can be reached there ({reason})"
        ) from None


def make_executor(
    name: str, workers: int = 1, ray_address: str = "", setting: str = "ray_address"
) -> Executor:
    """``"local"`` -> :class:`LocalExecutor`, ``"ray"`` -> :class:`RayExecutor`.

    Parameters
    ----------
    name
        The executor.
    workers
        Processes of a local pool, or CPUs of a local Ray cluster.
    ray_address, setting
        The Ray cluster, and the configuration key that gave it (named in errors).

    Raises
    ------
    StlsynthError
        From :class:`RayExecutor`.
    ValueError
        For another ``name`` (a configuration's ``solve.executor`` is checked when it is
        loaded, so this is a caller's mistake).
    """
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(ray_address, num_cpus=workers, setting=setting)
    raise ValueError(f"unknown executor {name!r} (known: local, ray)")
