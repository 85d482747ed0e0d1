"""Executors: pool workers die with their parent, however it ends (SIGKILL included).

Each test runs a parent script (or ``stlsynth solve``) in a subprocess, SIGKILLs it while its
workers are busy or still starting, and checks through ``/proc`` that no child of it
(workers, resource tracker) lives on.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.parallel import LocalExecutor, RayExecutor, check_reachable, make_executor

pytestmark = pytest.mark.skipif(
    not Path(f"/proc/{os.getpid()}/task").is_dir(), reason="reads processes from Linux /proc"
)

# Written by every child: its pid and its parent-death signal (0: none armed).
_REPORT = """
import ctypes, os
from pathlib import Path


def report(folder, name):
    sig = ctypes.c_int(-1)
    ctypes.CDLL(None).prctl(2, ctypes.byref(sig), 0, 0, 0)  # PR_GET_PDEATHSIG
    tmp = Path(folder, name + ".tmp")
    tmp.write_text(f"{os.getpid()} {sig.value}")
    tmp.rename(Path(folder, name + ".pid"))
"""

_POOL = """
import sys, time
from stlsynth.parallel import LocalExecutor


def task(folder, i, busy):
    report(folder, str(i))
    if busy:
        sum(range(10**13))  # one C call that never releases the GIL
    time.sleep(600)


if __name__ == "__main__":
    folder, busy = sys.argv[1], sys.argv[2] == "busy"
    with LocalExecutor(2) as ex:
        list(ex.map_unordered(task, [(folder, i, busy and i == 0) for i in range(4)]))
"""

_THREAD = """
import multiprocessing, sys, threading, time
from pathlib import Path
from stlsynth.parallel import die_with_parent


def child(folder):
    die_with_parent()
    report(folder, "child")
    time.sleep(600)


def start(folder):
    multiprocessing.get_context("spawn").Process(target=child, args=(folder,)).start()
    while not Path(folder, "child.pid").exists():  # this thread outlives the set-up
        time.sleep(0.05)


if __name__ == "__main__":
    folder = sys.argv[1]
    t = threading.Thread(target=start, args=(folder,))
    t.start()
    t.join()
    Path(folder, "thread-ended").write_text("")
    time.sleep(600)
"""

_TRAIN = """
import sys, time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from stlsynth.models import RNNController
from stlsynth.parallel import LocalExecutor
from stlsynth.stl import Box, parse
from stlsynth.systems import DoubleIntegrator
from stlsynth.options import ControllerOptions
from stlsynth.training import fit_controller


@dataclass(frozen=True)
class ReachBox:
    system: DoubleIntegrator = field(default_factory=lambda: DoubleIntegrator(2, bound=0.5))
    horizon: int = 5
    gamma: float = 0.01

    def spec(self, params):
        return parse("F[0,5] goal", predicates={"goal": Box((3.0, 3.0), (4.0, 4.0))})

    def control_cost(self, u, eps=0.0):
        return torch.sqrt((u * u).sum(-1) + eps).sum(-1)


def train(folder, i):
    report(folder, str(i))
    x0 = np.random.default_rng(i).uniform(-1, 1, (4, 4))
    opts = ControllerOptions(epochs=10**6, batch_size=4, hidden=4)
    path = Path(folder, f"ckpt-{i}.safetensors")
    sc = ReachBox()
    model = RNNController.for_system(sc.system, opts, 3)
    fit_controller(model, sc, x0, np.zeros((4, 1, 3)), opts, checkpoint=path, config_hash="h")


if __name__ == "__main__":
    folder = sys.argv[1]
    with LocalExecutor(2) as pool:  # as the train stage runs controllers in workers
        list(pool.map_unordered(train, [(folder, 0), (folder, 1)]))
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _children(pid: int) -> set[int]:
    """The pids of the children of every thread of ``pid``."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out.update(int(c) for c in (task / "children").read_text().split())
        except OSError:  # a thread that just ended
            pass
    return out


def _wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def _reports(folder: Path, names: list[str]) -> dict[str, tuple[int, int]]:
    """``name -> (pid, parent-death signal)`` written by each child."""
    out = {}
    for name in names:
        pid, sig = (folder / f"{name}.pid").read_text().split()
        out[name] = int(pid), int(sig)
    return out


@contextlib.contextmanager
def _parent(tmp_path: Path, body: str, *args: str) -> Iterator[tuple[subprocess.Popen, set]]:
    """Run ``body`` as a parent script; yield it and a set for the pids it starts, all of
    which are killed on the way out (so that a failing test leaves no orphan behind)."""
    script = tmp_path / "parent.py"
    script.write_text(_REPORT + textwrap.dedent(body))
    env = {**os.environ, "OMP_WAIT_POLICY": "passive", "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path), *args], env=env)
    pids: set[int] = set()
    try:
        yield parent, pids
    finally:
        parent.kill()
        parent.wait()
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _kill_and_expect_orphans_gone(parent: subprocess.Popen, pids: set[int]) -> None:
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    _wait_for(lambda: not any(_alive(p) for p in pids), 10.0, f"the end of {sorted(pids)}")


def _resource_tracker(pids: set[int]) -> int:
    for pid in pids:
        if b"resource_tracker" in Path(f"/proc/{pid}/cmdline").read_bytes():
            return pid
    raise AssertionError(f"no resource tracker among the children {sorted(pids)}")


@pytest.mark.parametrize("mode", ["sleep", "busy"])
def test_pool_workers_and_resource_tracker_die_when_the_parent_is_sigkilled(tmp_path, mode):
    """Both mechanisms: the kernel's signal stops even a worker stuck in C with the GIL held
    (where no watchdog thread can run); a sleeping one the watchdog stops as well."""
    with _parent(tmp_path, _POOL, mode) as (parent, pids):
        _wait_for(lambda: len(list(tmp_path.glob("*.pid"))) == 2, 180, "two busy workers")
        workers = _reports(tmp_path, [p.stem for p in tmp_path.glob("*.pid")])
        pids |= _children(parent.pid)
        assert {pid for pid, _ in workers.values()} <= pids
        assert all(sig == signal.SIGKILL for _, sig in workers.values()), workers
        _resource_tracker(pids)
        _kill_and_expect_orphans_gone(parent, pids)


def test_worker_started_by_a_thread_outlives_the_thread_and_dies_with_the_process(tmp_path):
    """The parent-death signal follows the thread that started a process, so it is not armed
    there: the worker survives that thread's end, and the watchdog ends it with the parent."""
    with _parent(tmp_path, _THREAD) as (parent, pids):
        _wait_for(lambda: (tmp_path / "thread-ended").exists(), 180, "the starting thread")
        (pid, sig) = _reports(tmp_path, ["child"])["child"]
        pids |= _children(parent.pid) | {pid}
        assert sig == 0  # not armed: the watchdog alone must end it
        time.sleep(1.0)
        assert _alive(pid), "the worker died with the thread that started it"
        _kill_and_expect_orphans_gone(parent, pids)


def test_training_workers_stop_writing_checkpoints_when_the_parent_is_sigkilled(tmp_path):
    """The train stage's pool (a LocalExecutor, ``initializer=init_worker``): after the
    kill, no worker lives on and no checkpoint changes any more."""
    with _parent(tmp_path, _TRAIN) as (parent, pids):
        ckpts = [tmp_path / "ckpt-0.safetensors", tmp_path / "ckpt-1.safetensors"]
        _wait_for(lambda: all(p.exists() for p in ckpts), 180, "two checkpoints")
        pids |= _children(parent.pid)
        _kill_and_expect_orphans_gone(parent, pids)
        before = [p.read_bytes() for p in ckpts]
        time.sleep(1.5)
        assert [p.read_bytes() for p in ckpts] == before


_MARK = "STLSYNTH_TEST_KILLED_RUN"  # in the environment of a run's every process


def _marked(mark: str) -> set[int]:
    """The living processes whose environment holds ``_MARK=mark`` (every process a run
    starts inherits it: pool workers and the resource tracker)."""
    needle = f"{_MARK}={mark}\0".encode()
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / "environ").read_bytes() and _alive(int(entry.name)):
                found.add(int(entry.name))
        except OSError:  # ended, or not ours to read
            pass
    return found


@contextlib.contextmanager
def _solving(tmp_path: Path, mark: str) -> Iterator[subprocess.Popen]:
    """``stlsynth solve`` of a few instances on two workers, in a session of its own; on the
    way out its process group and every process of the run are killed (so that a failing
    test leaves no orphan behind)."""
    env = {**os.environ, "OMP_WAIT_POLICY": "passive", "OMP_NUM_THREADS": "1", _MARK: mark}
    command = [sys.executable, "-m", "stlsynth", "solve", "--config", "quick"]
    command += ["--out", str(tmp_path / mark), "--set", "solve.n=6", "--workers", "2"]
    solve = subprocess.Popen(
        command,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield solve
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(solve.pid, signal.SIGKILL)
        solve.wait()
        for pid in _marked(mark):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _described(pid: int) -> str:
    """``pid: command line`` (its first 80 characters)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return f"{pid}: (ended)"
    return f"{pid}: {cmdline.decode(errors='replace')[:80]}"


def _kill_solve(tmp_path: Path, delay: float, after_first_child: bool) -> list[str]:
    """SIGKILL a solve (itself alone, not its group) ``delay`` seconds after it started, or
    after its first child appeared; the processes of the run that live on 15 s later."""
    mark = f"{'child' if after_first_child else 'start'}-{delay}-{time.monotonic_ns()}"
    with _solving(tmp_path, mark) as solve:

        def started() -> bool:
            return bool(_marked(mark) - {solve.pid}) or solve.poll() is not None

        if after_first_child:
            _wait_for(started, 120, "the solve's first child")
        time.sleep(delay)
        solve.send_signal(signal.SIGKILL)
        solve.wait(timeout=10)
        deadline = time.monotonic() + 15
        while _marked(mark) and time.monotonic() < deadline:
            time.sleep(0.1)
        return [_described(pid) for pid in sorted(_marked(mark))]


@pytest.mark.parametrize("delay", [0.0, 0.7])
def test_a_solve_killed_while_its_workers_start_leaves_no_process_behind(tmp_path, delay):
    """Killed as its pool's first processes start (the resource tracker, a worker still
    importing), before any worker could arm its parent check: the workers compare the
    parent that the pool recorded, notice it gone, and exit; the tracker then ends."""
    assert _kill_solve(tmp_path, delay, after_first_child=True) == []


@pytest.mark.slow
def test_a_solve_killed_at_any_instant_of_its_first_seconds_leaves_no_process_behind(tmp_path):
    left = {t / 2: _kill_solve(tmp_path, t / 2, after_first_child=False) for t in range(1, 21)}
    assert {t: pids for t, pids in left.items() if pids} == {}


def test_a_process_whose_recorded_parent_is_gone_exits_at_once():
    """``die_with_parent(parent)`` given another pid than its parent's (as when the parent
    recorded before starting it ended while it started): it exits at once."""
    code = f"from stlsynth.parallel import die_with_parent; die_with_parent({os.getppid()})"
    done = subprocess.run([sys.executable, "-c", code + "; print('alive')"], capture_output=True)
    assert (done.returncode, done.stdout) == (1, b"")


@pytest.mark.parametrize(
    ("bad", "error"), [(0, ValueError), (-1, ValueError), (1.5, TypeError), ("2", TypeError)]
)
def test_local_executor_refuses_a_worker_count_below_one(bad, error):
    with pytest.raises(error, match="workers must be an integer >= 1") as err:
        LocalExecutor(bad)
    assert not isinstance(err.value, ConfigError)


def test_make_executor_refuses_an_unknown_name_with_a_value_error():
    with pytest.raises(ValueError) as err:
        make_executor("slurm")
    assert str(err.value) == "unknown executor 'slurm' (known: local, ray)"
    assert not isinstance(err.value, ConfigError)
    assert isinstance(make_executor("local", 1), LocalExecutor)


def test_ray_executor_without_ray_says_so_in_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(StlsynthError) as err:
        RayExecutor()
    message = str(err.value)
    assert message.startswith("the Ray executor needs Ray, which is not installed")
    assert "\n" not in message and not isinstance(err.value, ConfigError)


def test_map_unordered_calls_while_waiting_while_no_task_finishes():
    calls = []
    with LocalExecutor(2) as pool:
        tasks = [(1.5,), (1.5,)]
        done = list(
            pool.map_unordered(time.sleep, tasks, while_waiting=lambda: calls.append(1), every=0.1)
        )
    assert sorted(i for i, _ in done) == [0, 1]
    assert len(calls) >= 5  # 1.5 s of waiting, looked at every 0.1 s


def test_an_error_in_a_task_leaves_the_pool_without_waiting_for_the_running_ones():
    """And stops their workers: an interrupted run ends then, not when they finish (it
    would wait for them at exit, its run folder's lock already released)."""
    pool = LocalExecutor(2)
    start = None
    with pytest.raises(ValueError, match="sleep length must be non-negative"):
        with pool:
            try:
                # Task 0 sleeps long; task 1 fails at once.
                for _ in pool.map_unordered(time.sleep, [(10,), (-1,)]):
                    pass
            finally:
                start = time.monotonic()
    assert time.monotonic() - start < 5  # closed without waiting for task 0
    while multiprocessing.active_children() and time.monotonic() - start < 5:
        time.sleep(0.1)
    assert not multiprocessing.active_children()  # task 0's worker stopped, not asleep


_INIT = """
import os, torch
torch.set_num_threads(2)
from stlsynth.parallel import init_worker
init_worker()
print(torch.get_num_threads(), os.environ["OMP_WAIT_POLICY"])
"""


def test_a_worker_is_set_up_by_the_public_initializer():
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run(
        [sys.executable, "-c", _INIT], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.split() == ["1", "passive"]


def test_one_worker_runs_each_task_here_only_when_its_result_is_asked_for():
    ran = []

    def task(i):
        ran.append(i)
        return i * i

    with LocalExecutor(1) as pool:
        results = pool.map_unordered(task, [(1,), (2,), (3,)])
        assert next(results) == (0, 1) and ran == [1]
        assert list(results) == [(1, 4), (2, 9)] and ran == [1, 2, 3]
    with pytest.raises(ZeroDivisionError):
        list(LocalExecutor(1).map_unordered(lambda x: 1 / x, [(0,)]))


def _closed_port():
    """A local TCP port where nothing listens."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize("form", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}"])
def test_an_address_where_nothing_listens_is_refused_in_one_line_naming_the_key(form):
    address = form.format(port=_closed_port())
    with pytest.raises(StlsynthError) as err:
        check_reachable(address, "train.ray_address", timeout=2.0)
    message = str(err.value)
    assert message.startswith(f"train.ray_address = {address!r}: no Ray cluster can be reached")
    assert "\n" not in message


def test_an_address_where_something_listens_passes_and_other_forms_are_left_to_ray():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        check_reachable(f"127.0.0.1:{server.getsockname()[1]}")
    check_reachable("auto")  # Ray's own lookup of a running cluster


def test_a_ray_task_error_is_raised_as_the_task_raised_it():
    ray = pytest.importorskip("ray")

    def fails(what):
        if what == "bad":
            raise StlsynthError("the input is bad")
        raise OSError(2, "No such file", what)

    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True)
    try:
        with RayExecutor() as pool:
            for what, kind in (("bad", StlsynthError), ("f.txt", FileNotFoundError)):
                with pytest.raises(kind) as err:
                    list(pool.map_unordered(fails, [(what,)]))
                assert "\n" not in str(err.value) and "Traceback" not in str(err.value)
        assert str(err.value) == "[Errno 2] No such file: 'f.txt'"
    finally:
        ray.shutdown()
