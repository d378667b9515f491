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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from mmctl.errors import ConfigError, RunError
from mmctl.metrics import RUN_METRICS
from mmctl.sweepspec import RunSpec, SweepSpec, format_value

METRICS = (
    *(m.name for m in RUN_METRICS),
    "samples", "solved", "softened", "fallback", "failed", "fine_steps", "wall_time", "time_per_sample",
    "time_per_fine_step",
)
TIMING = ("wall_time", "time_per_sample", "time_per_fine_step")
FINISHED = ("ok", "degraded", "diverged")  # summary statuses of a run with results


def has_results(row_status: str) -> bool:
    """Whether a summary.csv status (``ok``, ``degraded``, ``diverged at t = ...``, ...) is that
    of a run that produced metrics."""
    return row_status in ("ok", "degraded") or row_status.startswith("diverged")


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
    from mmctl.rundir import run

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
            outcome = run(validate(raw), out_p, plots=plots)
            return outcome.summary
        except (KeyboardInterrupt, Interrupted):
            # rundir.run marked the run interrupted: incomplete, so --resume reruns it
            return {"status": "interrupted", "error": "interrupted"}
        except Exception as exc:
            return _failed(out, f"{type(exc).__name__}: {exc}", t0)


def _failed(out: str, message: str, t0: float) -> dict:
    summary = {"status": "failed", "error": message, "wall_time": time.perf_counter() - t0}
    from mmctl.rundir import write_json

    p = Path(out)  # run_one holds the run's lock and found no folder: it is ours to write
    p.mkdir(parents=True, exist_ok=True)
    write_json(p / "summary.json", summary)
    return summary


# ------------------------------------------------------------------------------ executors
def _drain(futures: dict, as_completed: Callable, what: str) -> Iterator[tuple[Any, dict]]:
    """Yield (tag, summary) as futures finish; an exception becomes a failed summary."""
    for fut in as_completed(list(futures)):
        tag = futures.pop(fut)
        try:
            yield tag, fut.result()
        except Exception as exc:
            yield tag, {"status": "failed", "error": f"{what}: {type(exc).__name__}: {exc}"}


class Executor:
    """Submit callables; iterate over (tag, result) as they complete."""

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None: ...
    def as_completed(self) -> Iterator[tuple[Any, dict]]: ...
    def shutdown(self, cancel: bool) -> None: ...


_LIMITS = None  # keeps the thread-pool limits of a worker alive


def _worker_init(parent: int) -> None:
    """Make a pool worker die with the sweep process (so a killed sweep leaves no orphans) and
    give it one BLAS/OpenMP thread: the pool already has one process per core, and nested
    threads only make the workers compete (measured: 1.73x -> 1.83x on 2 workers)."""
    global _LIMITS
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"  # for the libraries this worker loads later (scipy, piqp, ...)
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures are only saved, never shown
    from threadpoolctl import threadpool_limits

    _LIMITS = threadpool_limits(limits=1)  # for those already loaded (numpy, via fork)
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


class LocalExecutor(Executor):
    """A process pool (spawned workers, each dying with the sweep process)."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        method = "fork" if sys.platform.startswith("linux") else "spawn"
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method),
                                         initializer=_worker_init, initargs=(os.getpid(),))
        self._futures: dict = {}

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None:
        self._futures[self._pool.submit(fn, *args)] = tag

    def as_completed(self) -> Iterator[tuple[Any, dict]]:
        from concurrent.futures import as_completed

        return _drain(self._futures, as_completed, "worker died")

    def shutdown(self, cancel: bool) -> None:
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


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
                self._client = Client(address, timeout="20s")
            except OSError as exc:
                raise RunError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        else:
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", dashboard_address=None)
            self._client = Client(self._cluster)
        self._futures: dict = {}

    def submit(self, tag: Any, fn: Callable, *args: Any) -> None:
        fut = self._client.submit(fn, *args, pure=False)
        self._futures[fut] = tag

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

    @property
    def all_ok(self) -> bool:
        return all(r["status"] == "ok" for r in self.rows)


def run_state(run_dir: Path) -> tuple[str, dict | None]:
    """(``complete`` (finished ok or degraded, or diverged), ``failed``, ``incomplete`` or
    ``missing``, the summary.json read to decide it)."""
    if not run_dir.exists():
        return "missing", None
    from mmctl.rundir import run_is_complete  # the one definition of the commit point

    s = read_summary(run_dir)
    if s is not None and run_is_complete(run_dir):
        return "complete", s
    if s is not None and s.get("status") == "failed":
        return "failed", s
    return "incomplete", s


def read_summary(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None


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
        row["status"] = f"diverged at t = {summary.get('diverged_at')}"
    else:
        row["status"] = f"failed: {summary.get('error', 'unknown error')}"
    s = summary or {}
    counts = s.get("status_counts", {})
    done = has_results(row["status"])
    for m in METRICS:
        v = counts.get(m) if m in ("solved", "softened", "fallback", "failed") else s.get(m)
        row[m] = "" if v is None or not done else v
    row["warnings"] = " ".join(w.get("code", "") for w in s.get("warnings") or []) if done else ""
    return row


def write_csv(path: Path, rows: list[dict]) -> None:
    """Strict CSV: every cell through :func:`mmctl.rundir.strict` (a non-finite number or None
    is an empty cell)."""
    from mmctl.rundir import strict

    if not rows:
        return
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(strict(r) for r in rows)
    tmp.replace(path)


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
        print(f"[{self.done}/{self.total}] {row['status'].split(':')[0]} {r.name} "
              f"(elapsed {elapsed:.1f} s, eta {eta:.1f} s)", file=self.stream, flush=True)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()


def run_sweep(spec: SweepSpec, out: Path, config_path: str, *, workers: int = 1,
              executor: str = "local", scheduler: str | None = None, resume: bool = False,
              fail_fast: bool = False, retry_failed: bool = False, plots: bool = True,
              stream=None) -> SweepResult:
    out = Path(out)
    sweep_file = out / "sweep.yaml"
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} exists and is not a folder: choose another --out")
    if sweep_file.exists():
        if not resume:
            raise RunError(f"{out} already holds a sweep: add --resume to complete it, or choose "
                           "another --out")
        old = yaml.safe_load(sweep_file.read_text()) or {}
        if old.get("fingerprint") != spec.fingerprint:
            raise RunError(f"the sweep definition changed since {out} was started (fingerprint "
                           f"{old.get('fingerprint')} there, {spec.fingerprint} now): --resume "
                           "only completes the same sweep; choose another --out")
    elif out.exists() and any(p.name != ".locks" for p in out.iterdir()):
        raise RunError(f"{out} exists, is not empty and holds no sweep.yaml: choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out / ".locks" / "sweep.lock", blocking=False) as got:
        if not got:
            raise RunError(f"another mmctl sweep is running in {out}")
        write_text(sweep_file, spec.to_yaml(config_path))
        return _execute(spec, out, workers=workers, executor=executor, scheduler=scheduler,
                        fail_fast=fail_fast, retry_failed=retry_failed, plots=plots,
                        stream=stream)


def _execute(spec: SweepSpec, out: Path, *, workers: int, executor: str, scheduler: str | None,
             fail_fast: bool, retry_failed: bool, plots: bool, stream) -> SweepResult:
    rows: dict[int, dict] = {}
    todo: list[RunSpec] = []
    for r in spec.runs:
        d = out / r.dirname
        state, summary = run_state(d)
        if r.error:
            rows[r.index] = row_for(spec, r, None)
        elif state == "complete" or (state == "failed" and not retry_failed):
            rows[r.index] = row_for(spec, r, summary)
        else:
            rows[r.index] = row_for(spec, r, None)
            todo.append(r)
    skipped = len(spec.runs) - len(todo)

    def flush() -> None:
        write_csv(out / "summary.csv", [rows[i] for i in sorted(rows)])

    flush()
    if not todo:
        return SweepResult(out, [rows[i] for i in sorted(rows)], 0, skipped)
    for r in list(todo):
        # clear what a killed sweep left half-written, after taking the run's lock (an orphaned
        # worker may still be finishing it: then its result is kept, not rerun)
        d = out / r.dirname
        if d.exists():
            with run_lock(out / ".locks" / f"{r.dirname}.lock"):
                state, summary = run_state(d)
                if state == "complete":
                    rows[r.index] = row_for(spec, r, summary)
                    todo.remove(r)
                    skipped += 1
                else:
                    shutil.rmtree(d)
    if not todo:
        flush()
        return SweepResult(out, [rows[i] for i in sorted(rows)], 0, skipped)
    ex: Executor = DaskExecutor(workers, scheduler) if executor == "dask" else LocalExecutor(workers)
    reporter = Reporter(len(todo), stream)
    interrupted = False
    ran = 0
    try:
        by_index = {r.index: r for r in todo}
        for r in todo:
            ex.submit(r.index, run_one, spec.base, r.overrides, str(out / r.dirname),
                      str(out / ".locks" / f"{r.dirname}.lock"), plots)
        for idx, summary in ex.as_completed():
            r = by_index[idx]
            rows[idx] = row_for(spec, r, summary)
            ran += 1
            flush()
            reporter.update(r, rows[idx])
            if fail_fast and rows[idx]["status"] != "ok":
                interrupted = True
                break
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        reporter.close()
        ex.shutdown(cancel=interrupted)
        flush()
    return SweepResult(out, [rows[i] for i in sorted(rows)], ran, skipped)


def load_rows(sweep_dir: Path) -> list[dict]:
    path = Path(sweep_dir) / "summary.csv"
    if not path.is_file():
        raise ConfigError("SWEEP_DIR", "a sweep folder with summary.csv", str(sweep_dir))
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
