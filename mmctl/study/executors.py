"""Executors of a sweep's runs: the local pool of worker processes and Dask.

An :class:`Executor` takes callables (each a run: :func:`mmctl.study.sweep.run_one`) and
yields ``(tag, summary)`` as they finish; ``stop`` starts nothing more and asks the running
tasks to stop between chunks. The local pool's workers die with the sweep process, note the
signals they receive outside a run, and a worker that dies fails only the run it held.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmctl.errors import ConfigError, RunError, one_line

WORKERS_PER_CPU = 2  # worker processes a sweep may start per CPU it may use (check_workers)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity; the machine's count elsewhere)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def check_workers(workers: Any, key: str = "--workers", scheduler: str | None = None) -> int:
    """``workers`` when it is a worker count a sweep may start: an integer from 1 to
    :data:`WORKERS_PER_CPU` times :func:`usable_cpus` (each worker is a process holding the
    numerical stack, about 100 MB, and more workers than CPUs only share them). With a Dask
    ``scheduler`` the count is the cluster's, not bounded here.

    Raises
    ------
    ConfigError
        On ``key`` for anything else, naming the cap and the CPU count.
    """
    cpus = usable_cpus()
    cap = WORKERS_PER_CPU * cpus
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(key, f"a worker count, an integer in 1..{cap}", workers)
    if scheduler is None and workers > cap:
        raise ConfigError(key, f"at most {cap} workers ({WORKERS_PER_CPU} per CPU, {cpus} CPUs "
                          "usable: each worker is a process of about 100 MB, and more than "
                          "the CPUs only share them)", workers)
    return workers


def _drain(futures: dict, as_completed: Callable, what: str) -> Iterator[tuple[Any, dict]]:
    """Yield (tag, summary) as futures finish; an exception becomes a failed summary, a
    cancelled future (after a stop) a run that did not run."""
    from concurrent.futures import CancelledError

    for fut in as_completed(list(futures)):
        tag = futures.pop(fut)
        try:
            yield tag, fut.result()
        except CancelledError:
            yield tag, {"status": "interrupted", "error": "cancelled"}
        except Exception as exc:
            yield tag, {"status": "failed", "error": f"{what}: {one_line(exc)}"}


class Executor:
    """Submit callables; iterate over (tag, result) as they complete."""

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None: ...
    def as_completed(self) -> Iterator[tuple[Any, dict]]: ...
    def stop(self, signame: str) -> None:
        """Start nothing more; ask the running tasks to stop between chunks."""
    def shutdown(self, cancel: bool) -> None: ...


_SIGNALLED: list[str] = []  # signals a worker received outside a run's graceful_stop


def _worker_init(parent: int) -> None:
    """Make a pool worker die with the sweep process (so a killed sweep leaves no orphans) and
    give it one BLAS/OpenMP thread: the pool already has one process per core, and nested
    threads only make the workers compete (measured: 1.73x -> 1.83x on 2 workers). The pools
    already loaded are limited by every run itself (rundir.blas_threads); the environment
    covers the libraries this worker loads later."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"  # for the libraries this worker loads later (scipy, piqp, ...)
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures are only saved, never shown
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


HEARTBEAT_EVERY = 1.0  # seconds between a worker's heartbeats
WORKER_TIMEOUT = 120.0  # seconds without a heartbeat after which a busy worker is killed


def _heartbeat(beat) -> None:
    """Write the time (CLOCK_MONOTONIC, the same in every process) into ``beat`` every
    :data:`HEARTBEAT_EVERY` seconds, from a daemon thread: it stops when the process is stopped
    (SIGSTOP), or hangs in code that holds the interpreter (a C call that never returns)."""
    def loop() -> None:
        pause = threading.Event()
        while True:
            beat.value = time.monotonic()
            pause.wait(HEARTBEAT_EVERY)

    threading.Thread(target=loop, name="mmctl-heartbeat", daemon=True).start()


def _worker_main(conn, parent: int, log_dir: str | None = None, beat=None) -> None:
    """A pool worker: runs one task at a time, received on ``conn``, and sends its result back;
    a thread beats into ``beat`` (:func:`_heartbeat`) while the process lives and runs.

    SIGINT and SIGTERM never raise here: outside a run they are only noted (the sweep
    process decides what stops), inside one ``rundir.graceful_stop`` turns them into a stop
    between chunks. The sweep process relays its signal to the busy workers until they
    return, so a signal that arrives before a run polls its flag is not lost.
    """
    def note(signum, frame):
        _SIGNALLED.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, note)
    signal.signal(signal.SIGTERM, note)
    _worker_init(parent)
    _redirect_stderr(log_dir)
    if beat is not None:
        _heartbeat(beat)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            os._exit(0)
        if msg is None:
            os._exit(0)
        tag, fn, args = msg
        try:
            result = fn(*args)
        except BaseException as exc:  # run_one never raises; anything else is one line
            result = {"status": "failed", "error": one_line(exc)}
        try:
            conn.send((tag, result))
        except (OSError, ValueError):
            os._exit(1)


def _redirect_stderr(log_dir: str | None) -> None:
    """A worker writes its stderr (library noise: HDF5 errors on a full disk, warnings) to
    ``DIR/.logs/worker-<pid>.log``: the sweep prints one line per failed run, not that."""
    if log_dir is None:
        return
    try:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        if Path(log_dir).is_symlink():  # a planted link: log nowhere rather than elsewhere
            raise OSError(f"{log_dir} is a symbolic link")
        # O_NOFOLLOW: the name is guessable, a symbolic link planted there is not written through
        fd = os.open(Path(log_dir) / f"worker-{os.getpid()}.log",
                     os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except OSError:
        fd = os.open(os.devnull, os.O_WRONLY)
    sys.stderr.flush()
    os.dup2(fd, 2)
    os.close(fd)


@dataclass
class _Worker:
    proc: Any
    conn: Any
    beat: Any = None  # the worker's last heartbeat (a shared double: time.monotonic())
    task: tuple | None = None  # (tag, fn, args) while busy


class LocalExecutor(Executor):
    """A pool of ``workers`` forked processes (spawned off Linux), each dying with the sweep
    process, each running one run at a time.

    Its own small pool rather than ``concurrent.futures``: a worker that dies (kill -9, a
    segfault) fails only the run it held, is replaced, and the queued runs go on; nothing waits
    on a queue lock a dead process may hold, so the sweep always ends. A busy worker whose
    heartbeat (:func:`_heartbeat`) is ``timeout`` seconds old (stopped by SIGSTOP, or hung) is
    killed: its run fails as "worker timed out", and the queued runs go on.

    Parameters
    ----------
    workers : int
        The pool's size.
    log_dir : Path, optional
        Where each worker writes its stderr (``worker-<pid>.log``).
    timeout : float
        Seconds without a heartbeat after which a busy worker is killed
        (:data:`WORKER_TIMEOUT` by default; ``sweep --worker-timeout``).
    """

    RELAY_EVERY = 0.5  # seconds between the signals relayed to busy workers after a stop

    def __init__(self, workers: int, log_dir: Path | None = None,
                 timeout: float = WORKER_TIMEOUT) -> None:
        self._timeout = timeout
        self._log_dir = None if log_dir is None else str(log_dir)
        self._ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        self._size = workers
        self._idle: list[_Worker] = []
        self._busy: list[_Worker] = []
        self._queue: list[tuple] = []
        self._stopping: str | None = None
        self._relayed = 0.0
        self._idle.append(self._start())  # fails here (before any sweep file) if it cannot

    def _start(self) -> _Worker:
        parent_conn, child_conn = self._ctx.Pipe()
        beat = self._ctx.RawValue("d", time.monotonic())
        proc = self._ctx.Process(target=_worker_main,
                                 args=(child_conn, os.getpid(), self._log_dir, beat), daemon=True)
        proc.start()
        child_conn.close()
        return _Worker(proc, parent_conn, beat)

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None:
        self._queue.append((tag, fn, args))

    def stop(self, signame: str) -> None:  # may run in a signal handler: only flags
        self._stopping = signame
        self._relayed = 0.0

    def _relay(self) -> None:
        sig = signal.SIGTERM if self._stopping == "SIGTERM" else signal.SIGINT
        for w in self._busy:
            with contextlib.suppress(OSError):
                os.kill(w.proc.pid, sig)
        self._relayed = time.monotonic()

    def _dispatch(self) -> None:
        while self._queue and not self._stopping and len(self._busy) < self._size:
            w = self._idle.pop() if self._idle else self._start()
            task = self._queue[0]
            try:
                w.conn.send(task)
            except (OSError, ValueError):  # died while idle: replace it, keep the task
                self._discard(w)
                continue
            self._queue.pop(0)
            w.task = task
            self._busy.append(w)

    def _discard(self, w: _Worker) -> None:
        with contextlib.suppress(OSError):
            w.conn.close()
        w.proc.join(timeout=5)

    def as_completed(self) -> Iterator[tuple[Any, dict]]:
        from multiprocessing.connection import wait

        while True:
            if self._stopping:
                self._queue.clear()
            self._dispatch()
            if not self._busy:
                return
            if self._stopping and time.monotonic() - self._relayed >= self.RELAY_EVERY:
                self._relay()
            waitables = [w.conn for w in self._busy] + [w.proc.sentinel for w in self._busy]
            ready = set(wait(waitables, timeout=self.RELAY_EVERY))
            for w in list(self._busy):
                if w.conn not in ready and w.proc.sentinel not in ready:
                    silent = time.monotonic() - w.beat.value
                    if silent > self._timeout:
                        yield self._timed_out(w, silent)
                    continue
                result = None
                try:
                    if w.conn.poll():
                        result = w.conn.recv()
                except (EOFError, OSError):
                    result = None
                self._busy.remove(w)
                tag = w.task[0]
                w.task = None
                if result is not None:
                    self._idle.append(w)
                    yield result
                    continue
                w.proc.join(timeout=5)
                self._discard(w)
                yield tag, {"status": "failed", "error": f"worker died ({_exit_text(w.proc.exitcode)})",
                            "worker_died": True}

    def _timed_out(self, w: _Worker, silent: float) -> tuple[Any, dict]:
        """Kill a busy worker whose heartbeat stopped; its run's failed summary."""
        why = _process_state(w.proc.pid)
        with contextlib.suppress(OSError):
            os.kill(w.proc.pid, signal.SIGKILL)  # a stopped process dies of SIGKILL too
        w.proc.join(timeout=5)
        self._busy.remove(w)
        self._discard(w)
        tag = w.task[0]
        w.task = None
        return tag, {"status": "failed", "worker_died": True,
                     "error": f"worker timed out: no heartbeat for {silent:.0f} s (--worker-timeout "
                              f"{self._timeout:g}; {why}); killed"}

    def shutdown(self, cancel: bool) -> None:
        for w in self._idle + self._busy:
            with contextlib.suppress(OSError, ValueError):
                w.conn.send(None)
        for w in self._idle + self._busy:
            w.proc.join(timeout=10)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=5)
            with contextlib.suppress(OSError):
                w.conn.close()
        self._idle, self._busy = [], []


def _process_state(pid: int) -> str:
    """Why a process may have stopped beating, from its state in /proc (Linux)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "it hung"
    return {"T": "it was stopped (SIGSTOP)", "t": "it was stopped by a debugger",
            "D": "it waited on the disk", "Z": "it had died"}.get(state, "it hung")


def _exit_text(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def dask_timeout() -> str:
    """How long to wait for a Dask scheduler (``MMCTL_DASK_TIMEOUT``, seconds; default 20)."""
    try:
        return f"{max(float(os.environ.get('MMCTL_DASK_TIMEOUT', '20')), 0.1)}s"
    except ValueError:
        return "20s"


class DaskExecutor(Executor):
    """Dask distributed: an existing scheduler (``address``) or a local cluster we start."""

    def __init__(self, workers: int, address: str | None) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise RunError("--executor dask needs dask.distributed: pip install 'mmctl[dask]'") from None
        self._cluster = None
        if address:
            try:
                self._client = Client(address, timeout=dask_timeout())
            except (OSError, ValueError, TypeError) as exc:
                raise RunError(f"cannot reach the Dask scheduler at {address}: {one_line(exc)}") from None
        else:
            try:
                self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address=None)
                self._client = Client(self._cluster)
            except Exception as exc:
                if self._cluster is not None:
                    with contextlib.suppress(Exception):
                        self._cluster.close()
                raise RunError(f"cannot start a local Dask cluster: {one_line(exc)}") from None
        self._futures: dict = {}

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None:
        fut = self._client.submit(fn, *args, pure=False)
        self._futures[fut] = tag

    def stop(self, signame: str) -> None:
        # a Dask task cannot be signalled: cancel what has not finished (--resume reruns it)
        if self._futures:
            self._client.cancel(list(self._futures))

    def as_completed(self) -> Iterator[tuple[Any, dict]]:
        from dask.distributed import as_completed

        return _drain(self._futures, as_completed, "task failed")

    def shutdown(self, cancel: bool) -> None:
        if cancel and self._futures:
            self._client.cancel(list(self._futures))
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()
