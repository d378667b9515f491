"""One run, from a configuration to its results: :func:`execute` (build, design, simulate
into a recorder, summarise: the one path ``mmctl.simulate``, ``mmctl run`` and a sweep's
workers take) and :func:`run` (that, written to a run directory with its commit point,
signals handled, figures drawn)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mmctl._io import strict, write_json
from mmctl.config import Config, to_yaml
from mmctl.errors import Interrupted, RunError, StorageError, signal_name
from mmctl.plots import FIGURES, save_figures
from mmctl.runs.directory import (
    Target,
    check_trace_size,
    claim,
    read_summary,
    remove_stale_partials,
)
from mmctl.runs.provenance import provenance
from mmctl.runs.summary import RunRecord, build_summary, stopped_summary

if TYPE_CHECKING:  # pragma: no cover
    from collections.abc import Callable

    from mmctl.build import Experiment
    from mmctl.core.simulate import Controller, Recorder, SimulationResult


@dataclass
class RunOutcome:
    """What :func:`run` wrote: the run directory and its summary (plain values)."""

    out: Path
    summary: dict


@dataclass
class Execution:
    """One closed loop of a configuration.

    Attributes
    ----------
    cfg
        The configuration.
    exp
        The experiment built from it (:func:`mmctl.build.build`).
    controller
        Its designed controller.
    design_time
        Seconds the design took.
    result
        The simulation's result (None until :func:`execute` simulated).
    record
        The run's status, warnings, metrics and summary (None until :func:`execute`).
    """

    cfg: Config
    exp: Experiment
    controller: Controller
    design_time: float
    result: SimulationResult | None = None
    record: RunRecord | None = None


def design(cfg: Config) -> Execution:
    """Build the experiment of ``cfg`` and design its controller: everything of a run that can
    fail on the configuration, before anything is simulated or written.

    Parameters
    ----------
    cfg
        A validated configuration.

    Returns
    -------
    Execution
        The experiment and its controller, with the design's time; not yet simulated.

    Raises
    ------
    MmctlError
        A :class:`~mmctl.errors.ConfigError` or :class:`~mmctl.errors.DesignError` of the
        configuration.
    """
    # scipy, piqp: loaded at the first run (run() counts it as its import_time)
    from mmctl.build import build

    exp = build(cfg)
    t0 = time.perf_counter()
    controller = exp.controller()
    return Execution(cfg, exp, controller, time.perf_counter() - t0)


def execute(cfg: Config, recorder: Recorder, *, stop: Callable[[], str | None] | None = None,
            prov: dict | None = None, import_time: float = 0.0,
            designed: Execution | None = None) -> Execution:
    """Run ``cfg`` once: build, design, simulate into ``recorder``, summarise.

    The one path of a run: :func:`mmctl.simulate` (into memory), :func:`run` (into the trace
    file; a sweep's workers run it) and a sweep's preload all take it.

    Parameters
    ----------
    cfg
        A validated configuration.
    recorder
        Where the closed loop's signals go (a :class:`~mmctl.trace.TraceWriter`, a
        :class:`~mmctl.core.simulate.MemoryRecorder`).
    stop
        Polled between samples; a signal's name stops the simulation
        (:class:`~mmctl.errors.Interrupted`). See :func:`graceful_stop`.
    prov
        The provenance the summary records (:func:`~mmctl.runs.provenance.provenance`); None
        computes it.
    import_time
        The summary's ``import_time`` (s): loading the numerical stack, when the caller timed
        it.
    designed
        What :func:`design` returned for ``cfg``, for a caller that designs before it opens
        the recorder (:func:`run`: a configuration that cannot be designed never touches its
        run directory); None builds and designs here.

    Returns
    -------
    Execution
        With its ``result`` and ``record`` (status, warnings, metrics, summary). The summary's
        ``write_time`` is 0 and it has no ``wall_time``: the caller knows those.

    Raises
    ------
    Interrupted
        When ``stop`` returned a signal's name.
    MmctlError
        A configuration that cannot be built or designed.
    """
    ex = design(cfg) if designed is None else designed
    if ex.cfg is not cfg:
        raise ValueError("execute: `designed` was designed for another configuration")
    ex.result = ex.exp.run(recorder, ex.controller, stop=stop)
    summary = build_summary(cfg, ex.exp, ex.result,
                            prov=provenance(cfg.cfg.seed) if prov is None else prov,
                            import_time=import_time, design_time=ex.design_time)
    ex.record = RunRecord.from_summary(summary)
    return ex


def run(cfg: Config, out: Path | None = None, plots: bool = True, overwrite: bool = False,
        force: bool = False, *, static: dict | None = None) -> RunOutcome:
    """Simulate ``cfg`` and write the run directory.

    The trace is written to ``traces.h5.partial`` and renamed to ``traces.h5`` only when the
    run has ended (finished or diverged); an exception or an interrupt leaves the partial file
    marked ``complete = False`` with its status, and a summary.json that says what happened.
    The figures are drawn in this process, after the commit point.

    Parameters
    ----------
    cfg
        A validated configuration.
    out
        The run directory (``--out``); None: a new folder under runs/.
    plots
        Draw the figures.
    overwrite
        Replace a previous run in ``out``, at the commit of the new one (``--overwrite``).
    force
        Run even when the estimated trace exceeds the free disk or MAX_TRACE_BYTES.
    static
        The provenance's static part (:func:`~mmctl.runs.provenance.static_provenance`),
        when the caller has it (a sweep's worker).

    Returns
    -------
    RunOutcome
        The run directory and its summary.

    Raises
    ------
    ConfigError
        A bad configuration, or a trace too large (without ``force``).
    RunError
        When ``out`` is taken.
    StorageError
        When the disk refuses (the run directory, the trace, the figures).
    Interrupted
        On SIGINT/SIGTERM; it says what the run left (``complete``, ``kept``).
    """
    check_trace_size(cfg, out, force)
    wall0 = time.perf_counter()
    import mmctl.build  # noqa: F401  (scipy, piqp: loaded before their threads are set)
    from mmctl.trace import TraceWriter  # noqa: F401  (h5py: counted in import_time)

    import_time = time.perf_counter() - wall0
    with blas_threads():
        return _run(cfg, out, plots, overwrite, wall0, import_time, static)


def blas_threads():
    """One BLAS/OpenMP thread for the libraries of a run (numpy, scipy, piqp), as sweep
    workers have: the controller's matrices are small, and a second BLAS thread only competes
    with the process (measured 9-26 ms against 1.6-3.6 ms per sample on an n = 3 system under
    load). ``MMCTL_BLAS_THREADS`` sets another count.

    Returns
    -------
    threadpoolctl.threadpool_limits
        The limit, a context manager (the previous counts come back at its exit).
    """
    from threadpoolctl import threadpool_limits

    import mmctl.build  # noqa: F401  (scipy, piqp: loaded first, so that their pools are limited)

    try:
        k = int(os.environ.get("MMCTL_BLAS_THREADS", "1"))
    except ValueError:
        k = 1
    return threadpool_limits(limits=max(k, 1))


def _run(cfg: Config, out: Path | None, plots: bool, overwrite: bool, wall0: float,
         import_time: float, static: dict | None = None) -> RunOutcome:
    # everything that can fail on the configuration happens before the folder is touched, so
    # that a design error neither leaves a half run nor costs a previous one (--overwrite)
    designed = design(cfg)
    prov = provenance(cfg.cfg.seed, static)
    config_yaml = to_yaml(cfg.raw)
    target = claim(out, cfg.name, overwrite)
    try:
        return _write_run(designed, target, config_yaml, prov, plots, wall0, import_time)
    except BaseException as exc:
        if target.replacing:  # the new run did not end: the previous one stays as it was
            target.discard()
            kept = f"the previous run in {target.final} is kept, the new one discarded"
            if isinstance(exc, Interrupted):
                exc.kept, exc.note = None, kept
            elif isinstance(exc, StorageError):
                raise StorageError(f"{exc}; {kept}", exc.errno) from None
        raise
    finally:
        target.release()


class _Signals:
    """SIGINT and SIGTERM during one run, outside the simulation's own polling
    (:func:`graceful_stop`): ``immediate`` raises :class:`Interrupted` at once (the figures,
    a second signal during the simulation), ``defer`` only notes the signal (the set-up, and the
    commit: closing the trace, writing summary.json and the rename are never cut in the middle).
    Outside the main thread signals cannot be caught and nothing changes."""

    def __init__(self) -> None:
        self.mode = "defer"  # while the run is set up; the figures switch to immediate
        self.caught: str | None = None
        self._previous: dict = {}

    def __enter__(self) -> _Signals:
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        except ValueError:  # not the main thread
            pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, h in self._previous.items():
            signal.signal(sig, h)

    def _handler(self, signum, _frame) -> None:
        name = signal.Signals(signum).name
        self.caught = self.caught or name
        if self.mode == "immediate":
            raise Interrupted(name)


def _write_run(designed: Execution, target: Target, config_yaml: str, prov: dict, plots: bool,
               wall0: float, import_time: float) -> RunOutcome:
    with _Signals() as signals:
        return _write_run_signals(designed, target, config_yaml, prov, plots, wall0, import_time,
                                  signals)


NOT_DRAWN = ("figures not drawn: the run stopped before they were finished; redraw them with "
             "mmctl plot")
SYSTEM_ERRNOS = {errno.ENOSPC, errno.EIO, errno.EACCES, errno.EPERM, errno.EROFS,
                 getattr(errno, "EDQUOT", errno.ENOSPC)}


def _write_run_signals(designed: Execution, target: Target, config_yaml: str, prov: dict,
                       plots: bool, wall0: float, import_time: float,
                       signals: _Signals) -> RunOutcome:
    from mmctl.trace import TraceWriter, config_attrs, config_plant_attrs, config_signals  # h5py

    cfg = designed.cfg
    out = target.write
    writer = None
    try:
        try:  # exclusive creation: two runs racing for one folder cannot both get it
            with (out / "config.yaml").open("x", encoding="utf-8") as fh:
                fh.write(config_yaml)
        except FileExistsError:
            raise RunError(f"{out} was taken by another run meanwhile; choose another --out") from None
        except OSError as exc:
            raise StorageError(f"cannot write {out / 'config.yaml'}: {exc.strerror}",
                               exc.errno) from None
        writer = TraceWriter(
            out / "traces.h5", n=cfg.n, m=cfg.m, N=cfg.N, Np=designed.exp.mpc.Np,
            config_yaml=config_yaml,
            attrs={**config_attrs(cfg), "provenance": json.dumps(prov)},
            plant=config_plant_attrs(cfg), signals=config_signals(cfg),
            plant_kind=cfg.plant_spec.kind,
        )
        if signals.caught:  # a signal while the run was set up: stop before simulating
            raise Interrupted(signals.caught)
        with graceful_stop() as stop:
            ex = execute(cfg, writer, stop=stop, prov=prov, import_time=import_time,
                         designed=designed)
        # the commit: close the trace (complete, still .partial), write summary.json, rename
        # the trace to traces.h5 (the commit point: run_is_complete); signals wait until after
        signals.mode = "defer"
        t_write = time.perf_counter()
        writer.close(complete=True, status=ex.result.status, rename=False)
        summary = ex.record.summary
        summary["write_time"] = time.perf_counter() - t_write
        summary["wall_time"] = time.perf_counter() - wall0
        first = dict(summary)
        if plots:  # what a kill during the figures leaves: a complete run that says so
            first["plot_error"] = NOT_DRAWN
            first["warnings"] = [*summary["warnings"], {"code": "no_figures", "message": NOT_DRAWN}]
        write_json(out / "summary.json", first, sync=True)
    except BaseException as exc:
        _mark_failed(cfg, out, writer, exc, prov)
        stop = _as_interrupt(exc, writer)
        if stop is exc:
            raise
        raise stop from None
    writer.commit()  # the commit point
    if target.replacing:
        target.swap()
    out = target.final
    warnings = summary["warnings"]
    if signals.caught:  # a signal during the commit: the run is complete, no figures
        exc = Interrupted(signals.caught)
        summary["plot_error"] = f"interrupted by {signals.caught} before the figures were drawn"
        warnings.append({"code": "no_figures", "message": summary["plot_error"]})
        write_json(out / "summary.json", summary)
        exc.complete, exc.kept = True, out / "traces.h5"
        raise exc
    if plots:
        signals.mode = "immediate"
        t_plot = time.perf_counter()
        try:
            _draw_figures(out)
        except (KeyboardInterrupt, Interrupted) as exc:  # the run itself is complete
            sig = signal_name(exc)
            summary["plot_error"] = f"interrupted by {sig} while drawing the figures"
            warnings.append({"code": "no_figures", "message": f"no figures ({summary['plot_error']}"
                             "); redraw them with mmctl plot"})
            summary["wall_time"] = time.perf_counter() - wall0
            signals.mode = "defer"
            write_json(out / "summary.json", summary)
            stop = Interrupted(sig)
            stop.complete, stop.kept = True, out / "traces.h5"
            raise stop from None
        except Exception as exc:  # the results are safe; say why there are no figures
            signals.mode = "defer"
            summary["plot_error"] = f"{type(exc).__name__}: {exc}"
            warnings.append({"code": "no_figures", "message": f"no figures ({summary['plot_error']}"
                             "); redraw them with mmctl plot"})
            if isinstance(exc, OSError) and exc.errno in SYSTEM_ERRNOS:  # a full disk, ...
                summary["wall_time"] = time.perf_counter() - wall0
                with contextlib.suppress(OSError):
                    write_json(out / "summary.json", summary)
                raise StorageError(f"cannot write the figures in {out}: {exc.strerror}; the run "
                                   "itself is complete (traces.h5, summary.json)",
                                   exc.errno) from None
        summary["plot_time"] = time.perf_counter() - t_plot
    signals.mode = "defer"
    summary["wall_time"] = time.perf_counter() - wall0
    write_json(out / "summary.json", summary)
    return RunOutcome(out, strict(summary))


def _draw_figures(out: Path) -> None:
    """The run's figures into ``out``, from its committed trace."""
    from mmctl.trace import read_trace  # h5py

    save_figures(read_trace(out / "traces.h5", lazy=True), out)


def figures_incomplete(run_dir: Path, summary: dict) -> bool:
    """Whether a complete run that drew (or was drawing) its figures lacks some: its
    summary.json has a ``plot_error`` (a run writes one before it draws and clears it once its
    figures are saved: a kill in between leaves it), or some of its PNG figures are there but
    not every one that applies to its trace. A run made with ``--no-plots`` has neither.

    Parameters
    ----------
    run_dir
        A complete run's folder.
    summary
        Its summary.json.

    Returns
    -------
    bool
        True when :func:`complete_figures` has something to do.
    """
    if summary.get("plot_error"):
        return True

    present = {name for name in FIGURES if (run_dir / f"{name}.png").is_file()}
    if not present or present == set(FIGURES):
        return False
    from mmctl.trace import read_trace  # h5py

    try:
        trace = read_trace(run_dir / "traces.h5", lazy=True)
    except Exception:  # an unreadable trace: --resume's verification says so, not this
        return False
    return any(spec.applies(trace) for name, spec in FIGURES.items() if name not in present)


def complete_figures(run_dir: Path, summary: dict) -> dict:
    """Draw every figure of a complete run again (a kill may have left one half written) and
    clear its ``plot_error`` and ``no_figures`` warning in summary.json; stale figure folders of
    dead processes go (:func:`~mmctl.runs.directory.remove_stale_partials`). What ``sweep
    --resume`` does for a complete run whose figures are incomplete (:func:`figures_incomplete`).

    Parameters
    ----------
    run_dir
        A complete run's folder (the caller holds the run's lock, or the run is finished).
    summary
        Its summary.json as the caller read it (:func:`~mmctl.runs.directory.read_summary`).

    Returns
    -------
    dict
        The run's summary as written now: without ``plot_error`` when the figures were drawn,
        with the new error otherwise (never raised: the run itself stays complete).
    """
    summary = dict(summary)
    remove_stale_partials(run_dir)
    try:
        _draw_figures(run_dir)
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
        summary["plot_error"] = error
        summary["warnings"] = [*_without_no_figures(summary),
                               {"code": "no_figures", "message": f"no figures ({error}); redraw "
                                "them with mmctl plot"}]
    else:
        summary.pop("plot_error", None)
        summary["warnings"] = _without_no_figures(summary)
    with contextlib.suppress(OSError):
        write_json(run_dir / "summary.json", summary)
    return summary


def figures_drawn(run_dir: Path) -> bool:
    """After ``mmctl plot RUN`` drew every figure of a run into its folder: clear the run's
    ``plot_error`` and ``no_figures`` warning (summary.json). Whether it had one."""
    summary, _ = read_summary(run_dir)  # a small regular file, or nothing to clear
    if summary is None or "plot_error" not in summary:
        return False
    summary.pop("plot_error")
    summary["warnings"] = _without_no_figures(summary)
    write_json(run_dir / "summary.json", summary)
    return True


def _without_no_figures(summary: dict) -> list:
    return [w for w in summary.get("warnings") or []
            if not (isinstance(w, dict) and w.get("code") == "no_figures")]


def _as_interrupt(exc: BaseException, writer) -> BaseException:
    """A KeyboardInterrupt as the Interrupted("SIGINT") (or "SIGTERM") it is, with the trace it left."""
    if isinstance(exc, KeyboardInterrupt):  # SIGINT, or SIGTERM (errors.Terminated)
        exc = Interrupted(signal_name(exc))
    if isinstance(exc, Interrupted) and writer is not None:
        exc.kept = writer.partial
    return exc


def _mark_failed(cfg: Config, out: Path, writer, exc: BaseException, prov: dict) -> None:
    """An interrupted run is incomplete (a sweep's --resume reruns it), any other exception is a
    failure of this configuration: the partial trace and summary.json say which and why
    (:func:`~mmctl.runs.summary.stopped_summary`). Nothing here raises (the disk may be full:
    the first error is the one reported)."""
    summary = stopped_summary(cfg, exc, prov)
    if writer is not None:
        with contextlib.suppress(Exception):
            writer.close(complete=False, status=f"{summary['status']}: {summary['error']}")
    with contextlib.suppress(OSError, TypeError, ValueError):
        write_json(out / "summary.json", summary)


@contextlib.contextmanager
def graceful_stop():
    """SIGINT and SIGTERM set a flag that the simulation polls between samples.

    Yields the poll function (returns "SIGINT"/"SIGTERM" once a signal arrived). Outside the
    main thread (e.g. in a Dask worker thread) signals cannot be caught: the poll then always
    returns None and the default behaviour stays.
    """
    caught: list[str] = []

    def handler(signum, _frame):
        caught.append(signal.Signals(signum).name)
        for sig, h in previous.items():  # a second Ctrl-C acts at once, as usual
            signal.signal(sig, h)

    previous = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield lambda: caught[0] if caught else None
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
