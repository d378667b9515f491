"""Running a sweep: one run directory per run, summary.csv, resume, local or Dask executors.

Safety:

* a run is *complete* only when its ``summary.json`` says ``ok``, ``degraded`` or
  ``diverged`` and its ``traces.h5`` (the
  name a trace gets by atomic rename once finished) exists; ``--resume`` never touches those;
* while a run is being written its worker holds an exclusive ``flock`` on
  ``DIR/.locks/<run>.lock``; before an incomplete run is cleared for a rerun, that lock is
  taken, so an orphaned worker of a killed sweep is never raced;
* ``summary.csv`` and ``sweep.yaml`` are written to a temporary name and renamed.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mmctl.errors import ConfigError, MmctlError, RunError
from mmctl.runs.metrics import RUN_METRICS
from mmctl.status import FINISHED, has_results, status_reasons
from mmctl.study.grammar import format_value
from mmctl.study.spec import RunSpec, SweepChangedError, SweepSpec, grow

SAMPLE_STATUSES = ("solved", "softened", "retried", "fallback", "failed")  # controller.STATUSES
METRICS = (
    *(m.name for m in RUN_METRICS),
    "samples", *SAMPLE_STATUSES, "fine_steps", "wall_time", "time_per_sample",
    "time_per_fine_step",
)
TIMING = ("wall_time", "time_per_sample", "time_per_fine_step")
FLUSH_EVERY = 1.0  # seconds: summary.csv is rewritten at most this often while runs finish


# ------------------------------------------------------------------------------ worker side
@contextlib.contextmanager
def run_lock(path: Path, blocking: bool = True) -> Iterator[bool]:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def run_one(base: dict, overrides: dict[str, Any], out: str, lock: str, plots: bool) -> dict:
    """Run one configuration into ``out`` (executed in a worker process). Never raises.

    Under the run's lock: a run found complete (an orphaned worker finished it) is returned as
    it is; a folder this worker did not create is never written into.
    """
    from mmctl.config import set_path, validate
    from mmctl.errors import Interrupted
    from mmctl.runs.directory import run

    t0 = time.perf_counter()
    out_p = Path(out)
    with run_lock(Path(lock)):
        state, summary = run_state(out_p)
        if state == "complete":
            return summary
        if state != "missing":
            return {"status": "failed", "error": f"{out} exists already (another worker?)"}
        try:
            raw = json.loads(json.dumps(base))
            for k, v in overrides.items():
                set_path(raw, k, v)
            outcome = run(validate(raw), out_p, plots=plots, static=worker_provenance())
            return outcome.summary
        except (KeyboardInterrupt, Interrupted):
            # rundir.run marked the run interrupted: incomplete, so --resume reruns it
            return {"status": "interrupted", "error": "interrupted"}
        except Exception as exc:
            return _failed(out, one_line(exc), t0)


_PROVENANCE: list[dict] = []  # the static provenance of this worker process (see below)


def worker_provenance() -> dict:
    """The static provenance (:func:`mmctl.runs.directory.static_provenance`: versions, platform, git
    commit) of this worker process, computed at its first run, or inherited from the sweep
    process that preloaded it before forking: the code a worker runs is what it loaded then
    (a commit made during a sweep is not), and a run no longer starts two git processes."""
    if not _PROVENANCE:
        from mmctl.runs.directory import static_provenance

        _PROVENANCE.append(static_provenance())
    return _PROVENANCE[0]


def one_line(exc: BaseException) -> str:
    """``Type: message`` on one line (an exception's message may hold newlines)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _failed(out: str, message: str, t0: float | None = None) -> dict:
    """Record a failed run in its folder (the caller holds the run's lock). A failure to write
    the record (a full disk) is noted in the returned summary, never raised."""
    summary: dict = {"status": "failed", "error": message}
    if t0 is not None:
        summary["wall_time"] = time.perf_counter() - t0
    from mmctl.runs.directory import write_json

    p = Path(out)
    try:
        p.mkdir(parents=True, exist_ok=True)
        write_json(p / "summary.json", summary)
    except OSError as exc:
        with contextlib.suppress(OSError):
            (p / "summary.json.tmp").unlink()
        summary["error"] = f"{message} (not recorded in {p.name}/summary.json: {one_line(exc)})"
    return summary


PRELOAD_ROWS = 1000  # n N Np above which preload designs no controller (it would take long)
PRELOAD_STEPS = 10_000  # fine steps preload simulates (enough to load the kernel)


def preload(base: dict) -> None:
    """Load into this process what every run needs, before the local pool forks its workers:
    the numerical stack (numpy, scipy, piqp, h5py), the fine-step kernel (numba's compiled
    code, loaded from its cache or compiled), the static provenance (:func:`worker_provenance`;
    this process's own runs are not affected). Each forked worker then starts with all of it
    instead of paying it itself (about 0.4 s a worker warm, more from a cold disk:
    benchmarks/bench_ensemble.py --where).

    The kernel is loaded by simulating ``base`` in memory for one sample (at most
    :data:`PRELOAD_STEPS` fine steps; nothing is written); not when its design is large (n N Np
    above :data:`PRELOAD_ROWS`: each worker then loads the kernel at its first run). Never
    raises: a base that cannot run is left to the runs to report.
    """
    import copy

    with contextlib.suppress(Exception):
        from mmctl.build import build
        from mmctl.config import validate
        from mmctl.core.simulate import MemoryRecorder
        from mmctl.runs.directory import blas_threads, static_provenance
        from mmctl.trace import TraceWriter  # noqa: F401  (h5py)

        _PROVENANCE[:] = [static_provenance()]  # for the workers forked next (this sweep's)
        cfg = validate(base)
        if cfg.n * cfg.N * cfg.cfg.mpc.Np > PRELOAD_ROWS:
            return
        sim = cfg.cfg.simulation
        steps = min(round(sim.duration / sim.step), round(cfg.cfg.mpc.Ts / sim.step), PRELOAD_STEPS)
        raw = copy.deepcopy(cfg.raw)
        raw["simulation"]["duration"] = steps * sim.step
        with blas_threads():
            exp = build(validate(raw))
            exp.run(MemoryRecorder(), exp.controller())


# ------------------------------------------------------------------------------ executors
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
        import ctypes
        import signal

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


def _worker_main(conn, parent: int, log_dir: str | None = None) -> None:
    """A pool worker: runs one task at a time, received on ``conn``, and sends its result back.

    SIGINT and SIGTERM never raise here: outside a run they are only noted (the sweep
    process decides what stops), inside one ``rundir.graceful_stop`` turns them into a stop
    between chunks. The sweep process relays its signal to the busy workers until they
    return, so a signal that arrives before a run polls its flag is not lost.
    """
    import signal

    def note(signum, frame):
        _SIGNALLED.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, note)
    signal.signal(signal.SIGTERM, note)
    _worker_init(parent)
    _redirect_stderr(log_dir)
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
        fd = os.open(Path(log_dir) / f"worker-{os.getpid()}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND,
                     0o644)
    except OSError:
        fd = os.open(os.devnull, os.O_WRONLY)
    sys.stderr.flush()
    os.dup2(fd, 2)
    os.close(fd)


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: tuple | None = None  # (tag, fn, args) while busy


class LocalExecutor(Executor):
    """A pool of ``workers`` forked processes (spawned off Linux), each dying with the sweep
    process, each running one run at a time.

    Its own small pool rather than ``concurrent.futures``: a worker that dies (kill -9, a
    segfault) fails only the run it held, is replaced, and the queued runs go on; nothing waits
    on a queue lock a dead process may hold, so the sweep always ends.
    """

    RELAY_EVERY = 0.5  # seconds between the signals relayed to busy workers after a stop

    def __init__(self, workers: int, log_dir: Path | None = None) -> None:
        import multiprocessing as mp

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
        proc = self._ctx.Process(target=_worker_main, args=(child_conn, os.getpid(), self._log_dir),
                                 daemon=True)
        proc.start()
        child_conn.close()
        return _Worker(proc, parent_conn)

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None:
        self._queue.append((tag, fn, args))

    def stop(self, signame: str) -> None:  # may run in a signal handler: only flags
        self._stopping = signame
        self._relayed = 0.0

    def _relay(self) -> None:
        import signal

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


def _exit_text(code: int | None) -> str:
    import signal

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


# ------------------------------------------------------------------------------ sweep side
@dataclass
class SweepResult:
    out: Path
    rows: list[dict]
    ran: int
    skipped: int
    damaged: list[tuple[str, str]] = field(default_factory=list)  # (run name, why), rerun

    @property
    def all_ok(self) -> bool:
        return all(r["status"] == "ok" for r in self.rows)


def run_state(run_dir: Path) -> tuple[str, dict | None]:
    """(``complete`` (finished ok or degraded, or diverged), ``failed``, ``incomplete`` or
    ``missing``, the summary.json read to decide it). A quick look: :func:`verify_run` is the
    check of a run that ``--resume`` would skip."""
    if not run_dir.exists():
        return "missing", None
    from mmctl.runs.directory import run_is_complete  # the one definition of the commit point

    s = read_summary(run_dir)
    if s is not None and run_is_complete(run_dir):
        return "complete", s
    if s is not None and s.get("status") == "failed":
        return "failed", s
    return "incomplete", s


def read_summary(run_dir: Path) -> dict | None:
    """The run's summary.json, or None when it is missing, unreadable or not a mapping."""
    try:
        s = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) else None


# what every summary.json of a finished (or diverged) run holds, and their JSON types
REQUIRED = {"status": str, "samples": int, "status_counts": dict, "fine_steps": int,
            "warnings": list, **{m.name: (int, float, type(None)) for m in RUN_METRICS}}
TRACE_READ_ROWS = 65536  # rows per read when a trace is checked (memory stays bounded)


def verify_run(run_dir: Path, expected_overrides: dict[str, Any],
               run_id: str | None = None) -> tuple[bool, str]:
    """Whether a run folder holds the complete result of this run of the sweep: (ok, why not).

    * summary.json parses, is a mapping, its status is ``ok``, ``degraded`` or ``diverged``
      and it holds the required fields (:data:`REQUIRED`) with their types;
    * traces.h5 opens, its root attribute ``complete`` is true and every dataset reads;
    * the resolved config in the trace (attribute ``config``) equals the run's config.yaml;
    * that config is this run of the sweep: each override has the sweep's value and (with
      ``run_id``) its hash is the run's id (the hash of base + overrides, resolved).
    """
    import math

    summary = read_summary(run_dir)
    if summary is None:
        return False, "summary.json is missing, unreadable or not a mapping"
    if summary.get("status") not in FINISHED:
        return False, f"summary.json status is {summary.get('status')!r}"
    for key, types in REQUIRED.items():
        v = summary.get(key)
        if key not in summary or isinstance(v, bool) or not isinstance(v, types):
            return False, f"summary.json lacks a valid {key!r}"
        if isinstance(v, float) and not math.isfinite(v):
            return False, f"summary.json has a non-finite {key!r}"
    trace = run_dir / "traces.h5"
    if not trace.is_file():
        return False, "no traces.h5"
    try:
        trace_config = _check_trace(trace)
    except Exception as exc:  # h5py raises OSError, KeyError, RuntimeError, ValueError, ...
        return False, f"traces.h5 does not read ({one_line(exc)[:120]})"
    if isinstance(trace_config, str) and trace_config.startswith("!"):
        return False, trace_config[1:]
    try:
        on_disk = yaml.safe_load((run_dir / "config.yaml").read_text(encoding="utf-8"))
        in_trace = yaml.safe_load(trace_config)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        return False, f"config.yaml or the trace's config does not read ({one_line(exc)[:120]})"
    if not isinstance(on_disk, dict) or on_disk != in_trace:
        return False, "the trace's config differs from config.yaml"
    for key, value in expected_overrides.items():
        found, got = _get_path(on_disk, key)
        if not found or not _same(got, value):
            return False, f"config.yaml has {key} = {format_value(got) if found else 'nothing'}, " \
                f"the sweep {format_value(value)}"
    if run_id is not None:
        from mmctl.study.spec import config_hash

        if config_hash(on_disk) != run_id:
            return False, "config.yaml is not this run's resolved config (another config hash)"
    return True, ""


def _check_trace(path: Path) -> str:
    """Open a trace, check ``complete``, read every dataset in slices; its config (or
    ``"!why"``)."""
    import h5py

    with h5py.File(path, "r") as f:
        if not bool(f.attrs.get("complete", False)):
            return "!traces.h5 is not marked complete"
        config = f.attrs.get("config")
        if isinstance(config, bytes):
            config = config.decode("utf-8")
        if not isinstance(config, str):
            return "!traces.h5 holds no config"
        datasets: list = []
        f.visititems(lambda name, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
        for ds in datasets:
            if ds.shape == ():
                ds[()]
                continue
            for i in range(0, ds.shape[0], TRACE_READ_ROWS):
                ds[i:i + TRACE_READ_ROWS]
        return config


def _get_path(data: Any, key: str) -> tuple[bool, Any]:
    node = data
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdecimal() and int(part) < len(node):
            node = node[int(part)]
        else:
            return False, None
    return True, node


def _same(a: Any, b: Any) -> bool:
    """Equal as resolved values (1 == 1.0, lists and mappings element by element)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or (isinstance(a, bool) and isinstance(b, bool) and a == b)
    return a == b


def row_for(spec: SweepSpec, r: RunSpec, summary: dict | None) -> dict:
    row: dict[str, Any] = {"run_id": r.run_id, "name": r.name, "dir": r.dirname}
    for k in spec.keys:
        row[k] = format_value(r.overrides[k]) if k in r.overrides else ""
    if r.error:
        row["status"] = r.error
    elif summary is None or summary.get("status") == "interrupted":
        row["status"] = "not run"
    elif summary.get("status") in ("ok", "degraded"):
        row["status"] = summary["status"]
    elif summary.get("status") == "diverged":
        t = summary.get("diverged_at")
        row["status"] = f"diverged at t = {t:g}" if isinstance(t, (int, float)) else \
            f"diverged at t = {t}"
    else:
        row["status"] = f"failed: {summary.get('error', 'unknown error')}"
    s = summary or {}
    counts = s.get("status_counts", {})
    done = has_results(row["status"])
    for m in METRICS:
        v = counts.get(m) if m in SAMPLE_STATUSES else s.get(m)
        row[m] = "" if v is None or not done else v
    row["warnings"] = " ".join(w.get("code", "") for w in s.get("warnings") or []) if done else ""
    row["why"] = ",".join(why_not_ok(summary)) if done else ""
    return row


def why_not_ok(summary: dict | None) -> list[str]:
    """The warning codes that made a run not ``ok`` (summary.csv's and compare's ``why``):
    summary.json's ``status_reasons``, or for a summary written before it existed the same
    rule (:func:`mmctl.runs.directory.status_reasons`) applied to its warnings."""

    s = summary or {}
    reasons = s.get("status_reasons")
    if isinstance(reasons, list):
        return [str(r) for r in reasons]
    warnings = s.get("warnings")
    return status_reasons(str(s.get("status", "")), warnings if isinstance(warnings, list) else [])


def write_csv(path: Path, rows: list[dict]) -> None:
    """Strict CSV: every cell through :func:`mmctl.runs.directory.strict` (a non-finite number or None
    is an empty cell)."""
    from mmctl.runs.directory import strict

    if not rows:
        return
    import errno
    import io

    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(strict(r) for r in rows)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            fh.write(buf.getvalue())
        tmp.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if exc.errno != errno.ENOSPC or not path.is_file():
            raise
        # a full disk: rewrite in place, in the blocks the old table holds (the table is
        # rebuilt from the run folders by --resume should this be cut short)
        with path.open("w", newline="", encoding="utf-8") as fh:
            fh.write(buf.getvalue())


def write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


class Reporter:
    """Progress with ETA on a terminal (rich); plain lines otherwise."""

    def __init__(self, total: int, stream=None) -> None:
        self.total = total
        self.done = 0
        self.stream = stream or sys.stderr
        self._t0 = time.perf_counter()
        self._progress = None
        if total and hasattr(self.stream, "isatty") and self.stream.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._progress = Progress(
                TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TextColumn("ETA"), TimeRemainingColumn(), console=Console(file=self.stream),
            )
            self._task = self._progress.add_task("runs", total=total)
            self._progress.start()

    def update(self, r: RunSpec, row: dict) -> None:
        self.done += 1
        if self._progress is not None:
            self._progress.advance(self._task)
            if row["status"] != "ok":
                self._progress.console.print(f"[red]{r.name}: {row['status']}[/red]")
            return
        elapsed = time.perf_counter() - self._t0
        eta = elapsed / self.done * (self.total - self.done)
        why = "" if row["status"] in ("ok", "not run") else f": {row['status'][:300]}"
        print(f"[{self.done}/{self.total}] {row['status'].split(':')[0]} {r.name}{why} "
              f"(elapsed {elapsed:.1f} s, eta {eta:.1f} s)", file=self.stream, flush=True)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()


def run_sweep(spec: SweepSpec, out: Path, config_path: str, *, workers: int = 1,
              executor: str = "local", scheduler: str | None = None, resume: bool = False,
              fail_fast: bool = False, retry_failed: bool = False, plots: bool = True,
              stream=None) -> SweepResult:
    """Run (or, with ``resume``, complete) a sweep in ``out``.

    The executor is started before any file of the sweep is written: a failed start (no dask,
    an unreachable scheduler) leaves ``out`` as it was. SIGINT/SIGTERM stop it between
    chunks (:class:`mmctl.errors.Interrupted` is raised once summary.csv says what is on disk).
    """
    out = Path(out)
    sweep_file = out / "sweep.yaml"
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} exists and is not a folder: choose another --out")
    if sweep_file.exists() or sweep_file.is_symlink():
        if not resume:
            raise RunError(f"{out} already holds a sweep: add --resume to complete it, or choose "
                           "another --out")
        old = read_sweep_yaml(sweep_file)
        if old.get("fingerprint") == spec.fingerprint:
            # the same sweep: its runs keep the folders sweep.yaml lists (a grown sweep's
            # are not all those build_sweep names)
            with contextlib.suppress(SweepChangedError):
                spec = grow(spec, old)
        else:
            try:  # a sweep that only grows (more seeds, more values) keeps its runs
                spec = grow(spec, old)
            except SweepChangedError as exc:
                raise RunError(f"the sweep definition changed since {out} was started (fingerprint "
                               f"{old.get('fingerprint')} there, {spec.fingerprint} now: {exc}): "
                               "--resume only completes the same sweep or grows it (adds runs, "
                               "keeps every run's resolved config); choose another --out") from None
    elif out.exists() and any(p.name not in (".locks", ".logs") for p in out.iterdir()):
        raise RunError(f"{out} exists, is not empty and holds no sweep.yaml: choose another --out")
    created = [p for p in (out, out / ".locks") if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    try:
        with run_lock(out / ".locks" / "sweep.lock", blocking=False) as got:
            if not got:
                raise RunError(f"another mmctl sweep is running in {out}")
            plan = [_needs_run(r, out, retry_failed) for r in spec.runs]
            ex = _start_executor(workers, executor, scheduler, out, spec.base) \
                if any(p[0] for p in plan) else None
            created = []  # the sweep's folder is in use from here on
            try:
                write_text(sweep_file, spec.to_yaml(config_path))
                return _execute(spec, out, ex, plan, fail_fast=fail_fast, plots=plots,
                                stream=stream)
            finally:
                if ex is not None:
                    ex.shutdown(cancel=True)
    finally:
        if created:  # the start failed: leave no trace of it
            with contextlib.suppress(OSError):
                (out / ".locks" / "sweep.lock").unlink()
            for p in reversed(created):
                with contextlib.suppress(OSError):
                    p.rmdir()


def _start_executor(workers: int, executor: str, scheduler: str | None, out: Path,
                    base: dict | None = None) -> Executor:
    """Started only when something is to run: a resume of a finished sweep needs no cluster.
    The local pool's workers are forked from this process after :func:`preload` (Linux)."""
    if executor == "dask":
        return DaskExecutor(workers, scheduler)
    if base is not None and sys.platform.startswith("linux"):
        preload(base)
    try:
        return LocalExecutor(workers, out / ".logs")
    except OSError as exc:
        raise RunError(f"cannot start the worker processes: {one_line(exc)}") from None


def read_sweep_yaml(path: Path) -> dict:
    """A sweep folder's sweep.yaml as a mapping; anything else is one error naming the file."""
    from mmctl.config import parse_yaml

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RunError(f"{path} is not a readable sweep file ({one_line(exc)}): restore it or "
                       "choose another --out") from None
    try:
        doc = parse_yaml(text, str(path), str(path), mapping=False)
    except MmctlError as exc:
        raise RunError(f"{path} is corrupt ({exc}): restore it or choose another --out") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("fingerprint"), str):
        raise RunError(f"{path} is corrupt (expected a mapping with a fingerprint, got "
                       f"{type(doc).__name__}): restore it or choose another --out")
    return doc


def _needs_run(r: RunSpec, out: Path, retry_failed: bool) -> tuple[bool, str, dict | None]:
    """(whether run ``r`` must (re)run, why it is damaged ("" when it is not), the summary of
    a run that is kept). Every run that would be skipped is verified."""
    if r.error:
        return False, "", None
    d = out / r.dirname
    if not d.exists():
        return True, "", None
    state, summary = run_state(d)
    if state == "complete":
        ok, why = verify_run(d, r.overrides, r.run_id)
        return (False, "", summary) if ok else (True, why, None)
    if state == "failed" and not retry_failed:
        return False, "", summary
    if state == "incomplete" and (d / "summary.json").exists() and summary is None:
        return True, "summary.json is unreadable or not a mapping", None
    return True, "", None


def _disk_row(spec: SweepSpec, r: RunSpec, out: Path) -> dict:
    """A run's row from what its folder holds now."""
    if r.error:
        return row_for(spec, r, None)
    state, summary = run_state(out / r.dirname)
    return row_for(spec, r, summary if state in ("complete", "failed") else None)


def _execute(spec: SweepSpec, out: Path, ex: Executor | None, plan: list[tuple], *,
             fail_fast: bool, plots: bool, stream) -> SweepResult:
    import signal
    import threading

    from mmctl.errors import Interrupted

    rows: dict[int, dict] = {}
    todo: list[RunSpec] = []
    damaged: list[tuple[str, str]] = []
    for r, (needed, why, summary) in zip(spec.runs, plan, strict=True):
        rows[r.index] = row_for(spec, r, summary)
        if needed:
            todo.append(r)
            if why:
                damaged.append((r.name, why))
    skipped = len(spec.runs) - len(todo)
    unwritten: list[str] = []
    flushed = [0.0]  # when summary.csv was last written (time.monotonic)

    def flush(soon: bool = False) -> None:
        """Write summary.csv; ``soon``: only when the last write is FLUSH_EVERY old (a sweep
        of many short runs would spend its time rewriting the table, O(runs^2))."""
        if soon and time.monotonic() - flushed[0] < FLUSH_EVERY:
            return
        try:
            write_csv(out / "summary.csv", [rows[i] for i in sorted(rows)])
        except OSError as exc:  # a full disk: the rows stay in memory, the next flush retries
            unwritten[:] = [one_line(exc)]
            with contextlib.suppress(OSError):
                (out / "summary.csv.tmp").unlink()
        else:
            unwritten.clear()
        flushed[0] = time.monotonic()

    def result(ran: int) -> SweepResult:
        if unwritten:
            raise OSError(f"summary.csv could not be written ({unwritten[0]}); the runs are on "
                          "disk: --resume writes it")
        return SweepResult(out, [rows[i] for i in sorted(rows)], ran, skipped, damaged)

    for r in list(todo):
        # clear what a killed sweep left half-written (or what failed verification), after
        # taking the run's lock (an orphaned worker may still be finishing it: then its result
        # is kept, not rerun)
        d = out / r.dirname
        if d.exists() or d.is_symlink():
            with run_lock(out / ".locks" / f"{r.dirname}.lock"):
                state, summary = run_state(d)
                if state == "complete" and verify_run(d, r.overrides, r.run_id)[0]:
                    rows[r.index] = row_for(spec, r, summary)
                    todo.remove(r)
                    skipped += 1
                    damaged[:] = [x for x in damaged if x[0] != r.name]
                elif d.is_symlink() or not d.is_dir():
                    d.unlink()
                else:
                    shutil.rmtree(d)
    flush()
    if not todo or ex is None:
        return result(0)
    reporter = Reporter(len(todo), stream)
    stopped: list[str] = []
    previous: dict = {}

    def on_signal(signum, frame):
        name = signal.Signals(signum).name
        if not stopped:
            stopped.append(name)
            ex.stop(name)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    ran = 0
    by_index = {r.index: r for r in todo}
    try:
        for r in todo:
            ex.submit(r.index, run_one, spec.base, r.overrides, str(out / r.dirname),
                      str(out / ".locks" / f"{r.dirname}.lock"), plots)
        for idx, summary in ex.as_completed():
            r = by_index[idx]
            if summary.pop("worker_died", False):
                summary = _record_dead_worker(out, r, summary)
            rows[idx] = row_for(spec, r, summary)
            ran += summary.get("status") != "interrupted"
            flush(soon=True)
            reporter.update(r, rows[idx])
            if fail_fast and rows[idx]["status"] != "ok" and not stopped:
                stopped.append("")
                ex.stop("SIGINT")
        flush()
    finally:
        reporter.close()
        for sig, h in previous.items():
            signal.signal(sig, h)
    if stopped:
        # summary.csv from what is on disk (a failure the disk could not record stays)
        for r in todo:
            row = _disk_row(spec, r, out)
            if row["status"] != "not run" or not rows[r.index]["status"].startswith("failed"):
                rows[r.index] = row
        flush()
        if stopped[0]:
            raise Interrupted(stopped[0])
    return result(ran)


def _record_dead_worker(out: Path, r: RunSpec, summary: dict) -> dict:
    """A worker died holding run ``r``: its lock is free again. A run it completed is kept;
    otherwise the failure is written into the run's folder, so that the disk says it too."""
    d = out / r.dirname
    with run_lock(out / ".locks" / f"{r.dirname}.lock"):
        state, on_disk = run_state(d)
        if state == "complete" and verify_run(d, r.overrides, r.run_id)[0]:
            return on_disk
        return _failed(str(d), summary["error"])


def load_rows(sweep_dir: Path) -> list[dict]:
    """summary.csv of a sweep folder; a file that is not a well-formed table (a short row,
    bytes that are not UTF-8, no header) is one error naming it."""
    path = Path(sweep_dir) / "summary.csv"
    if not path.is_file():
        raise ConfigError("SWEEP_DIR", "a sweep folder with summary.csv", str(sweep_dir))
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            body = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(str(path), "a readable UTF-8 summary.csv", one_line(exc)) from None
    if not header or len(set(header)) != len(header) or not {"name", "status"} <= set(header):
        raise ConfigError(str(path), "a summary.csv with a header naming its columns (name, "
                          "status, ...)", ",".join(header or [])[:60])
    out = []
    for line, cells in enumerate(body, start=2):
        if not cells:
            continue
        if len(cells) != len(header):
            raise ConfigError(str(path), f"{len(header)} cells in every row", f"{len(cells)} in line {line}")
        out.append(dict(zip(header, cells, strict=True)))
    return out


def load_sweeps(sweep_dirs: list[Path]) -> tuple[list[dict], bool]:
    """The summary.csv rows of several sweep folders merged
    (:func:`mmctl.study.stats.merge_rows`: a column ``sweep`` names each run's folder, by
    its name, or by the path given when two names are the same; ``dir`` is the run folder's
    absolute path), and whether the folders were swept over the same base config (their
    sweep.yaml ``base``: a grown ensemble split across folders is one ensemble).

    Raises
    ------
    ConfigError
        On ``SWEEP_DIR`` for a folder given twice, or one without a readable summary.csv.
    """
    from mmctl.study.stats import merge_rows

    dirs = [Path(d) for d in sweep_dirs]
    seen: set[Path] = set()
    for d in dirs:
        if d.resolve() in seen:
            raise ConfigError("SWEEP_DIR", "distinct sweep folders", str(d))
        seen.add(d.resolve())
    names = [d.resolve().name for d in dirs]
    labels = [n if names.count(n) == 1 else str(d) for n, d in zip(names, dirs, strict=True)]
    tables = []
    bases = []
    for label, d in zip(labels, dirs, strict=True):
        rows = [{**r, "dir": str(d.absolute() / r.get("dir", ""))} for r in load_rows(d)]
        tables.append((label, rows))
        try:
            bases.append(read_sweep_yaml(d / "sweep.yaml").get("base"))
        except RunError:
            bases.append(None)
    same = bases[0] is not None and all(b == bases[0] for b in bases)
    return merge_rows(tables), same
