"""Running a sweep: one run directory per run, summary.csv, resume, local or Dask executors
(:mod:`mmctl.study.executors`, :mod:`mmctl.study.resume`, :mod:`mmctl.study.table`).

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
import errno
import fcntl
import json
import os
import shutil
import signal
import stat
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mmctl._io import UnsafeFileError, write_json, write_text
from mmctl.config import set_path, validate
from mmctl.errors import Interrupted, RunError, one_line
from mmctl.runs.directory import check_out_name
from mmctl.runs.pipeline import blas_threads, complete_figures, execute, figures_incomplete, run
from mmctl.runs.provenance import provenance, static_provenance
from mmctl.status import FINISHED
from mmctl.study.executors import (
    WORKER_TIMEOUT,
    DaskExecutor,
    Executor,
    LocalExecutor,
    check_workers,
)
from mmctl.study.resume import needs_run, resumed_spec, run_state, verify_run
from mmctl.study.spec import RunSpec, SweepSpec
from mmctl.study.table import row_for, write_csv

FLUSH_EVERY = 1.0  # seconds: summary.csv is rewritten at most this often while runs finish


# ------------------------------------------------------------------------------ worker side
@contextlib.contextmanager
def run_lock(path: Path, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``path`` (created with its folder) for the ``with`` block.

    Parameters
    ----------
    path
        The lock file (``DIR/.locks/<run>.lock`` or ``DIR/.locks/sweep.lock``).
    blocking
        Wait for the lock; otherwise give up at once when another process holds it.

    Yields
    ------
    bool
        Whether the lock is held (always True when ``blocking``).

    Raises
    ------
    RunError
        When ``path`` or its folder is a symbolic link (never followed: a dangling one would
        create its target) or ``path`` is not a regular file.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.parent.is_symlink():
        raise RunError(f"{path.parent} is a symbolic link: mmctl does not follow links in its "
                       "sweep folders; remove it")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) |
                     getattr(os, "O_NONBLOCK", 0), 0o644)
    except OSError as exc:
        if exc.errno != errno.ELOOP:
            raise
        raise RunError(f"{path} is a symbolic link: mmctl does not follow links in its sweep "
                       "folders; remove it") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise RunError(f"{path} is not a regular file: remove it")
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
            # runs.pipeline.run marked the run interrupted: incomplete, so --resume reruns it
            return {"status": "interrupted", "error": "interrupted"}
        except Exception as exc:
            return _failed(out, one_line(exc), t0)


def redraw_one(out: str, lock: str) -> dict:
    """Complete the figures of a complete run (``--resume``; executed in a worker): every
    figure drawn again and ``plot_error`` cleared (:func:`mmctl.runs.pipeline.complete_figures`).
    Never raises: a failure is the run's new ``plot_error``; the run itself stays complete."""

    out_p = Path(out)
    with run_lock(Path(lock)):
        state, summary = run_state(out_p)
        if state != "complete":  # changed since the sweep looked: its row says what it is now
            return summary or {"status": "interrupted", "error": "gone"}
        try:
            return complete_figures(out_p, summary)
        except Exception as exc:
            return {**summary, "plot_error": one_line(exc)}


_PROVENANCE: list[dict] = []  # the static provenance of this worker process (see below)


def worker_provenance() -> dict:
    """The static provenance (:func:`mmctl.runs.provenance.static_provenance`: versions, platform, git
    commit) of this worker process, computed at its first run, or inherited from the sweep
    process that preloaded it before forking: the code a worker runs is what it loaded then
    (a commit made during a sweep is not), and a run no longer starts two git processes."""
    if not _PROVENANCE:
        _PROVENANCE.append(static_provenance())
    return _PROVENANCE[0]


def _failed(out: str, message: str, t0: float | None = None) -> dict:
    """Record a failed run in its folder (the caller holds the run's lock). A failure to write
    the record (a full disk) is noted in the returned summary, never raised."""
    summary: dict = {"status": "failed", "error": message}
    if t0 is not None:
        summary["wall_time"] = time.perf_counter() - t0
    p = Path(out)
    try:
        p.mkdir(parents=True, exist_ok=True)
        write_json(p / "summary.json", summary)
    except OSError as exc:  # write_json leaves no temporary behind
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
        from mmctl.core.simulate import MemoryRecorder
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
            execute(validate(raw), MemoryRecorder(), prov=provenance(cfg.cfg.seed, _PROVENANCE[0]))

# ------------------------------------------------------------------------------ sweep side
@dataclass
class SweepResult:
    """What :func:`run_sweep` did: the folder, summary.csv's rows (in run order), how many runs
    ran now and how many were kept, and the damaged runs found and rerun (name, why)."""

    out: Path
    rows: list[dict]
    ran: int
    skipped: int
    damaged: list[tuple[str, str]] = field(default_factory=list)  # (run name, why), rerun
    redrawn: int = 0  # complete runs whose missing figures --resume drew

    @property
    def all_ok(self) -> bool:
        return all(r["status"] == "ok" for r in self.rows)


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
        """One run finished: a line (or the progress bar advanced). A stream that fails (its
        reader went away, a full device) ends the progress, never the sweep."""
        self.done += 1
        if self.stream is None:
            return
        try:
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
        except OSError:
            self.stream = None

    def close(self) -> None:
        if self._progress is not None:
            with contextlib.suppress(OSError):
                self._progress.stop()


def run_sweep(spec: SweepSpec, out: Path, config_path: str, *, workers: int = 1,
              executor: str = "local", scheduler: str | None = None, resume: bool = False,
              fail_fast: bool = False, retry_failed: bool = False, plots: bool = True,
              stream=None, worker_timeout: float = WORKER_TIMEOUT) -> SweepResult:
    """Run (or, with ``resume``, complete) a sweep in ``out``.

    The executor is started before any file of the sweep is written: a failed start (no dask,
    an unreachable scheduler) leaves ``out`` as it was. SIGINT/SIGTERM stop it between
    chunks (:class:`mmctl.errors.Interrupted` is raised once summary.csv says what is on disk).

    Parameters
    ----------
    spec
        The sweep (:func:`mmctl.study.spec.build_sweep`).
    out
        The sweep folder: new, empty, or (with ``resume``) one holding this sweep.
    config_path
        The base config's path, recorded in sweep.yaml.
    workers
        Worker processes (local) or Dask workers of a local cluster.
    executor
        ``local`` (:class:`~mmctl.study.executors.LocalExecutor`) or ``dask``.
    scheduler
        The address of a running Dask scheduler (``dask`` only).
    resume
        Complete the sweep in ``out``: verified complete runs are kept
        (:func:`mmctl.study.resume.needs_run`), a grown sweep keeps the recorded runs.
    fail_fast
        Stop at the first run that is not ``ok``.
    retry_failed
        With ``resume``, rerun the runs recorded as failed.
    plots
        Draw each run's figures.
    stream
        Where progress goes (standard error by default).
    worker_timeout
        Seconds without a heartbeat after which a local worker is killed and its run failed
        ("worker timed out"; :data:`~mmctl.study.executors.WORKER_TIMEOUT` by default).

    Returns
    -------
    SweepResult
        The rows of summary.csv and the counts.

    Raises
    ------
    ConfigError
        On ``workers`` beyond :func:`~mmctl.study.executors.check_workers`'s cap.
    RunError
        When ``out`` cannot hold this sweep, or the executor does not start.
    Interrupted
        After SIGINT or SIGTERM, once summary.csv is written.
    OSError
        When summary.csv could not be written (the runs are on disk).
    """
    check_workers(workers, "workers", scheduler if executor == "dask" else None)
    out = Path(out)
    check_out_name(out)  # a name too long is the input's fault (exit 2), not the system's
    sweep_file = out / "sweep.yaml"
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} exists and is not a folder: choose another --out")
    if sweep_file.exists() or sweep_file.is_symlink():
        if not resume:
            raise RunError(f"{out} already holds a sweep: add --resume to complete it, or choose "
                           "another --out")
        spec = resumed_spec(spec, out)
    elif out.exists() and any(p.name not in (".locks", ".logs") for p in out.iterdir()):
        raise RunError(f"{out} exists, is not empty and holds no sweep.yaml: choose another --out")
    created = [p for p in (out, out / ".locks") if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    try:
        with run_lock(out / ".locks" / "sweep.lock", blocking=False) as got:
            if not got:
                raise RunError(f"another mmctl sweep is running in {out}")
            plan = [needs_run(r, out, retry_failed) for r in spec.runs]
            redraw = [r for r, (needed, _, summary) in zip(spec.runs, plan, strict=True)
                      if plots and not needed and _lacks_figures(out / r.dirname, summary)]
            ex = _start_executor(workers, executor, scheduler, out, spec.base, worker_timeout) \
                if any(p[0] for p in plan) or redraw else None
            created = []  # the sweep's folder is in use from here on
            try:
                write_text(sweep_file, spec.to_yaml(config_path))
                return _execute(spec, out, ex, plan, fail_fast=fail_fast, plots=plots,
                                stream=stream, redraw=redraw)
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
                    base: dict | None = None, timeout: float = WORKER_TIMEOUT) -> Executor:
    """Started only when something is to run: a resume of a finished sweep needs no cluster.
    The local pool's workers are forked from this process after :func:`preload` (Linux)."""
    if executor == "dask":
        return DaskExecutor(workers, scheduler)
    if base is not None and sys.platform.startswith("linux"):
        preload(base)
    try:
        return LocalExecutor(workers, out / ".logs", timeout)
    except OSError as exc:
        raise RunError(f"cannot start the worker processes: {one_line(exc)}") from None


def _disk_row(spec: SweepSpec, r: RunSpec, out: Path) -> dict:
    """A run's row from what its folder holds now."""
    if r.error:
        return row_for(spec, r, None)
    state, summary = run_state(out / r.dirname)
    return row_for(spec, r, summary if state in ("complete", "failed") else None)


def _lacks_figures(run_dir: Path, summary: dict | None) -> bool:
    """A run ``--resume`` keeps, complete, whose figures are incomplete
    (:func:`mmctl.runs.pipeline.figures_incomplete`)."""

    return summary is not None and summary.get("status") in FINISHED and \
        figures_incomplete(run_dir, summary)


def _execute(spec: SweepSpec, out: Path, ex: Executor | None, plan: list[tuple], *,
             fail_fast: bool, plots: bool, stream, redraw: list[RunSpec] = ()) -> SweepResult:
    """Clear the runs of ``plan`` to rerun, run them on ``ex`` and keep summary.csv up to date
    (at most every :data:`FLUSH_EVERY` seconds, and once at the end); complete the figures of
    the kept runs of ``redraw`` (:func:`redraw_one`)."""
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
        except UnsafeFileError as exc:  # a link planted at summary.csv: stop (the first flush
            if exc.problem == "link":   # comes before any run)
                raise
            unwritten[:] = [one_line(exc)]
        except OSError as exc:  # a full disk: the rows stay in memory, the next flush retries
            unwritten[:] = [one_line(exc)]
        else:
            unwritten.clear()
        flushed[0] = time.monotonic()

    def result(ran: int, redrawn: int = 0) -> SweepResult:
        if unwritten:
            raise OSError(f"summary.csv could not be written ({unwritten[0]}); the runs are on "
                          "disk: --resume writes it")
        return SweepResult(out, [rows[i] for i in sorted(rows)], ran, skipped, damaged, redrawn)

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
    if not (todo or redraw) or ex is None:
        return result(0)
    reporter = Reporter(len(todo) + len(redraw), stream)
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
    ran = redrawn = 0
    by_index = {r.index: r for r in [*todo, *redraw]}
    redrawing = {r.index for r in redraw}
    try:
        for r in todo:
            ex.submit(r.index, run_one, spec.base, r.overrides, str(out / r.dirname),
                      str(out / ".locks" / f"{r.dirname}.lock"), plots)
        for r in redraw:
            ex.submit(r.index, redraw_one, str(out / r.dirname),
                      str(out / ".locks" / f"{r.dirname}.lock"))
        for idx, summary in ex.as_completed():
            r = by_index[idx]
            if summary.pop("worker_died", False):
                summary = _record_dead_worker(out, r, summary) if idx not in redrawing else \
                    (run_state(out / r.dirname)[1] or summary)
            rows[idx] = row_for(spec, r, summary)
            if idx in redrawing:
                redrawn += not summary.get("plot_error")
            else:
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
        for r in [*todo, *redraw]:
            row = _disk_row(spec, r, out)
            if row["status"] != "not run" or not rows[r.index]["status"].startswith("failed"):
                rows[r.index] = row
        flush()
        if stopped[0]:
            raise Interrupted(stopped[0])
    return result(ran, redrawn)


def _record_dead_worker(out: Path, r: RunSpec, summary: dict) -> dict:
    """A worker died holding run ``r``: its lock is free again. A run it completed is kept;
    otherwise the failure is written into the run's folder, so that the disk says it too."""
    d = out / r.dirname
    with run_lock(out / ".locks" / f"{r.dirname}.lock"):
        state, on_disk = run_state(d)
        if state == "complete" and verify_run(d, r.overrides, r.run_id)[0]:
            return on_disk
        return _failed(str(d), summary["error"])
