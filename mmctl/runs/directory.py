"""One run on disk: DIR/config.yaml, DIR/traces.h5, DIR/summary.json, DIR/fig1..4.png (and
fig5.png, levels and flows, for the nonlinear plant)."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from mmctl._version import __version__
from mmctl.config import Config, to_yaml
from mmctl.errors import Interrupted, RunError, StorageError
from mmctl.plots import figure_files
from mmctl.runs.metrics import metric_values
from mmctl.status import FINISHED, assess, status_reasons


@dataclass
class RunOutcome:
    out: Path
    summary: dict


def safe_name(name: str, allowed: str = "A-Za-z0-9_.-", limit: int = 80) -> str:
    """A folder-safe rendering of a name: characters outside ``allowed`` (the body of a regex
    character class) become "_", no leading or trailing dots, at most ``limit`` characters."""
    s = re.sub(f"[^{allowed}]+", "_", name).strip("._") or "run"
    return s[:limit]


def fresh_run_dir(name: str, root: Path = Path("runs")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{safe_name(name)}-{stamp}"
    out = base
    k = 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


RUN_MARKERS = ("config.yaml", "summary.json", "traces.h5", "traces.h5.partial")


def run_is_complete(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a complete run: the one definition (``--resume`` uses it).

    A run ends in one atomic step: its trace is closed (``complete = True``) under the name
    ``traces.h5.partial``, its summary.json is written (status ``ok``, ``degraded`` or
    ``diverged``), and then the trace is renamed to ``traces.h5``: that rename is the commit
    point. So a ``traces.h5`` beside such a summary is a complete run, whatever happened after
    (a kill during the figures leaves a complete run without figures), and a run killed before
    the rename has no ``traces.h5`` and is not complete.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "traces.h5").is_file():
        return False
    try:
        s = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(s, dict) and s.get("status") in FINISHED


@dataclass
class _Target:
    """Where a run is written (``write``) and where it ends up (``final``): the same folder,
    or with --overwrite a staging folder beside the previous run, swapped in at the commit."""

    write: Path
    final: Path
    lock: int
    old_lock: int | None = None  # the lock held on the previous run while it is replaced

    @property
    def replacing(self) -> bool:
        return self.old_lock is not None

    def swap(self) -> None:
        """Put the new run (complete) in place of the previous one, which is then removed."""
        aside = self.final.with_name(f".{self.final.name}.mmctl-old-{os.getpid()}")
        try:
            if not _exchange(self.write, self.final):
                os.rename(self.final, aside)
                os.rename(self.write, self.final)
                self.write = aside
        except OSError as exc:
            raise StorageError(f"cannot replace {self.final} by the new run in {self.write}: "
                               f"{exc.strerror}", exc.errno) from None
        old, self.write = self.write, self.final
        shutil.rmtree(old, ignore_errors=True)  # the previous run, now out of the way
        os.close(self.old_lock)
        self.old_lock = None

    def discard(self) -> None:
        """The new run did not end: remove it, keep the previous run untouched."""
        if self.replacing:
            shutil.rmtree(self.write, ignore_errors=True)
            os.close(self.old_lock)
            self.old_lock = None

    def release(self) -> None:
        os.close(self.lock)
        if self.old_lock is not None:
            os.close(self.old_lock)
            self.old_lock = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _mkdir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # the system (permissions, a full disk), not the input: exit 3
        raise StorageError(f"cannot create the run directory {out}: {exc.strerror}",
                           exc.errno) from None


def _claim(out: Path | None, name: str, overwrite: bool = False) -> _Target:
    """Create the run directory and lock it; an existing non-empty directory is never reused.

    With ``overwrite`` an existing *run* directory (one holding only what mmctl writes, not a
    symbolic link, and not being written by another mmctl process: every run holds an flock on
    its directory) is replaced, but only at the commit point of the new run: the new run is
    written to a staging folder beside it (``.NAME.mmctl-new-PID``), and swapped in once it
    has ended. Any other non-empty directory is refused, so a mistyped ``--out`` cannot wipe
    unrelated files.
    """
    if out is None:
        out = fresh_run_dir(name)
    if overwrite and out.is_symlink():
        raise RunError(f"{out} is a symbolic link: --overwrite only replaces a run directory "
                       "itself (give the real path)")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise RunError(f"{out} already exists and is not empty: mmctl never overwrites a run "
                           "(use --overwrite to replace a previous run, or choose another --out)")
        if not out.is_dir() or not _is_run_dir(out):
            raise RunError(f"{out} is not an mmctl run directory: --overwrite only replaces a "
                           "previous run")
        old = _lock_dir(out)
        if old is None:
            raise RunError(f"{out} is being written by another mmctl process: --overwrite only "
                           "replaces a finished run")
        _remove_stale_staging(out)
        staging = out.with_name(f".{out.name}.mmctl-new-{os.getpid()}")
        try:
            if staging.exists():
                shutil.rmtree(staging)
            _mkdir(staging)
        except BaseException:
            os.close(old)
            raise
        fd = _lock_dir(staging)
        return _Target(staging, out, fd, old)
    _mkdir(out)
    fd = _lock_dir(out)
    if fd is None:
        raise RunError(f"{out} was taken by another run meanwhile; choose another --out")
    return _Target(out, out, fd)


def _remove_stale_staging(out: Path) -> None:
    """Remove what a killed ``--overwrite`` of ``out`` left beside it: staging folders
    (``.NAME.mmctl-new-PID``, ``.NAME.mmctl-old-PID``) that no live process holds locked
    (a run's process holds its folder's flock until it ends, so an unlocked one is stale)."""
    import glob

    for pattern in (f".{glob.escape(out.name)}.mmctl-new-*", f".{glob.escape(out.name)}.mmctl-old-*"):
        for p in out.parent.glob(pattern):
            if p.is_symlink() or not p.is_dir():
                continue
            try:
                fd = _lock_dir(p)
            except OSError:
                continue
            if fd is None:  # a live run's
                continue
            try:
                shutil.rmtree(p, ignore_errors=True)
            finally:
                os.close(fd)


def prepare_out(out: Path | None, name: str, overwrite: bool = False) -> tuple[Path, int]:
    """Create and lock a run directory (see :func:`_claim`); returns it and its lock's
    descriptor. With ``overwrite`` the previous run is cleared at once (the CLI and
    :func:`run` replace it only at the commit of the new run instead)."""
    target = _claim(out, name, overwrite)
    if target.replacing:
        target.swap()
    return target.final, target.lock


def _lock_dir(path: Path) -> int | None:
    """An exclusive flock on the directory itself (no lock file to leave behind), or None
    when another process holds it."""
    import fcntl

    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError:  # a file system without locks (some network mounts): run unlocked
        pass
    return fd


def _is_run_dir(path: Path) -> bool:
    """Only what mmctl writes, and a summary or a trace (a lone config.yaml is the user's)."""
    names = {p.name for p in path.iterdir()}
    allowed = set(RUN_MARKERS) | figure_files()
    allowed |= {"summary.json.tmp"}
    evidence = {"summary.json", "traces.h5", "traces.h5.partial"}
    return bool(names & evidence) and names <= allowed


def provenance(seed: int | None, static: dict | None = None) -> dict:
    """Versions, platform, seed and the commit (of the git checkout, else $MMCTL_GIT_COMMIT).

    ``static``: what :func:`static_provenance` returned (a sweep computes it once for its
    workers: two git processes and nine package look-ups, about 20 ms, per run otherwise)."""
    static = static_provenance() if static is None else static
    return {**static, "packages": dict(static["packages"]), "seed": seed}


def static_provenance() -> dict:
    """Everything of :func:`provenance` but the seed."""
    import platform
    from importlib import metadata

    packages = {}
    for name in ("numpy", "scipy", "piqp", "h5py", "numba", "pydantic", "PyYAML", "matplotlib",
                 "typer"):
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {
        "mmctl_version": __version__,
        "git_commit": _git_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "packages": packages,
    }


def _git_commit() -> str | None:
    import subprocess

    root = Path(__file__).resolve().parents[2]  # mmctl/runs/directory.py -> the checkout
    if not (root / ".git").exists():  # an installed copy: the commit it was built from, if given
        return os.environ.get("MMCTL_GIT_COMMIT") or None  # (the Docker image sets it)
    try:
        res = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5, check=False).stdout.strip()
    return res.stdout.strip() + ("-dirty" if dirty else "")


def run(cfg: Config, out: Path | None = None, plots: bool = True, overwrite: bool = False,
        force: bool = False, *, static: dict | None = None) -> RunOutcome:
    """Simulate ``cfg`` and write the run directory.

    The trace is written to ``traces.h5.partial`` and renamed to ``traces.h5`` only when the
    run has ended (finished or diverged); an exception or an interrupt leaves the partial file
    marked ``complete = False`` with its status, and a summary.json that says what happened.
    ``force``: run even when the estimated trace exceeds the free disk or MAX_TRACE_BYTES.
    The figures are drawn in this process, after the commit point.
    ``static``: the provenance's static part (:func:`static_provenance`), when the caller
    has it (a sweep's worker).
    """
    check_trace_size(cfg, out, force)
    wall0 = time.perf_counter()
    import mmctl.build  # noqa: F401  (scipy, piqp: loaded before their threads are set)
    from mmctl.trace import TraceWriter  # noqa: F401  (h5py: counted in import_time)

    import_time = time.perf_counter() - wall0
    with blas_threads():
        return _run(cfg, out, plots, overwrite, wall0, import_time, static)


def check_trace_size(cfg: Config, out: Path | None, force: bool = False) -> int:
    """The estimated trace size (:meth:`Config.trace_bytes`); a :class:`ConfigError` naming
    the keys that set it when it exceeds MAX_TRACE_BYTES or the free space of the output
    folder's filesystem (``force`` skips both)."""
    from mmctl.config import MAX_TRACE_BYTES, TRACE_KEYS
    from mmctl.errors import ConfigError

    size = cfg.trace_bytes()
    if force:
        return size
    where = Path(out) if out is not None else Path("runs")
    where = where.absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    for limit, what in ((MAX_TRACE_BYTES, f"the cap of {MAX_TRACE_BYTES / 1e9:g} GB"),
                        (free, f"the free disk at {where} ({free / 1e9:.3g} GB)")):
        if size > limit:
            raise ConfigError(TRACE_KEYS, f"a trace within {what}, or --force",
                              f"an estimated trace of {size / 1e9:.3g} GB")
    return size


def blas_threads():
    """One BLAS/OpenMP thread for the libraries loaded so far (numpy, scipy, piqp), as sweep
    workers have: the controller's matrices are small, and a second BLAS thread only competes
    with the process (measured 9-26 ms against 1.6-3.6 ms per sample on an n = 3 system under
    load). ``MMCTL_BLAS_THREADS`` sets another count."""
    from threadpoolctl import threadpool_limits

    try:
        k = int(os.environ.get("MMCTL_BLAS_THREADS", "1"))
    except ValueError:
        k = 1
    return threadpool_limits(limits=max(k, 1))


def _run(cfg: Config, out: Path | None, plots: bool, overwrite: bool, wall0: float,
         import_time: float, static: dict | None = None) -> RunOutcome:
    from mmctl.build import build

    # everything that can fail on the configuration happens before the folder is touched, so
    # that a design error neither leaves a half run nor costs a previous one (--overwrite)
    exp = build(cfg)
    t_design = time.perf_counter()
    controller = exp.controller()
    design_time = time.perf_counter() - t_design
    prov = provenance(cfg.cfg.seed, static)
    config_yaml = to_yaml(cfg.raw)
    target = _claim(out, cfg.name, overwrite)
    try:
        return _write_run(cfg, exp, controller, target, config_yaml, prov, plots, wall0,
                          import_time, design_time)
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
    commit: closing
    the trace, writing summary.json and the rename are never cut in the middle). Outside the
    main thread signals cannot be caught and nothing changes."""

    def __init__(self) -> None:
        self.mode = "defer"  # while the run is set up; the figures switch to immediate
        self.caught: str | None = None
        self._previous: dict = {}

    def __enter__(self) -> _Signals:
        import signal

        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        except ValueError:  # not the main thread
            pass
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, h in self._previous.items():
            signal.signal(sig, h)

    def _handler(self, signum, frame) -> None:
        import signal

        name = signal.Signals(signum).name
        self.caught = self.caught or name
        if self.mode == "immediate":
            raise Interrupted(name)


def _write_run(cfg: Config, exp, controller, target: _Target, config_yaml: str, prov: dict,
               plots: bool, wall0: float, import_time: float, design_time: float) -> RunOutcome:
    with _Signals() as signals:
        return _write_run_signals(cfg, exp, controller, target, config_yaml, prov, plots, wall0,
                                  import_time, design_time, signals)


NOT_DRAWN = ("figures not drawn: the run stopped before they were finished; redraw them with "
             "mmctl plot")
SYSTEM_ERRNOS = {errno.ENOSPC, errno.EIO, errno.EACCES, errno.EPERM, errno.EROFS,
                 getattr(errno, "EDQUOT", errno.ENOSPC)}


def _write_run_signals(cfg: Config, exp, controller, target: _Target, config_yaml: str,
                       prov: dict, plots: bool, wall0: float, import_time: float,
                       design_time: float, signals: _Signals) -> RunOutcome:
    from mmctl.trace import TraceWriter, config_attrs, config_plant_attrs, config_signals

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
            out / "traces.h5", n=cfg.n, m=cfg.m, N=cfg.N, Np=exp.mpc.Np, config_yaml=config_yaml,
            attrs={**config_attrs(cfg), "provenance": json.dumps(prov)},
            plant=config_plant_attrs(cfg), signals=config_signals(cfg),
        )
        if signals.caught:  # a signal while the run was set up: stop before simulating
            raise Interrupted(signals.caught)
        with graceful_stop() as stop:
            result = exp.run(writer, controller, stop=stop)
        # the commit: close the trace (complete, still .partial), write summary.json, rename
        # the trace to traces.h5 (the commit point: run_is_complete); signals wait until after
        signals.mode = "defer"
        t_write = time.perf_counter()
        writer.close(complete=True, status=result.status, rename=False)
        write_time = time.perf_counter() - t_write
        summary = build_summary(cfg, exp, result, prov=prov, import_time=import_time,
                                design_time=design_time, write_time=write_time)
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
            sig = exc.signal if isinstance(exc, Interrupted) else "SIGINT"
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
    from mmctl.plots import save_figures  # matplotlib: loaded only when figures are drawn
    from mmctl.trace import read_trace

    save_figures(read_trace(out / "traces.h5", lazy=True), out)


def _as_interrupt(exc: BaseException, writer) -> BaseException:
    """A KeyboardInterrupt as the Interrupted("SIGINT") it is, with the trace it left."""
    if isinstance(exc, KeyboardInterrupt):
        exc = Interrupted("SIGINT")
    if isinstance(exc, Interrupted) and writer is not None:
        exc.kept = writer.partial
    return exc


def _mark_failed(cfg: Config, out: Path, writer, exc: BaseException, prov: dict) -> None:
    """An interrupted run is incomplete (a sweep's --resume reruns it), any other exception is a
    failure of this configuration: the partial trace and summary.json say which and why.
    Nothing here raises (the disk may be full: the first error is the one reported)."""
    interrupted = isinstance(exc, (KeyboardInterrupt, Interrupted))
    status = "interrupted" if interrupted else "failed"
    error = (exc.signal if isinstance(exc, Interrupted) else "SIGINT") if interrupted else \
        (str(exc) or type(exc).__name__)
    if writer is not None:
        with contextlib.suppress(Exception):
            writer.close(complete=False, status=f"{status}: {error}")
    summary = {"name": cfg.name, "status": status, "error": error,
               "warnings": [{"code": "interrupted" if interrupted else "run_failed",
                             "message": f"the run stopped before its end: {error}"}],
               "provenance": prov, "mmctl_version": __version__}
    with contextlib.suppress(OSError, TypeError, ValueError):
        write_json(out / "summary.json", summary)


def build_summary(cfg: Config, exp, result, *, prov: dict, import_time: float = 0.0,
                  design_time: float = 0.0, write_time: float = 0.0) -> dict:
    """The summary of a finished (or diverged) run, as summary.json holds it: its status and
    warnings (:func:`assess`), the metrics of the closed loop, the timings, the provenance.
    No I/O: ``mmctl.simulate`` returns it, :func:`run` writes it."""
    from mmctl.core.simulate import sliding_loss_threshold

    threshold = sliding_loss_threshold(exp.ism, exp.sim.step)
    status, warnings = assess(result, sliding_threshold=threshold,
                              regulation=exp.sim.regulation, bound=exp.bound)
    return {
        "name": cfg.name,
        "status": status,
        "status_reasons": status_reasons(status, warnings),
        "mmctl_version": __version__,
        "controller": cfg.cfg.controller.kind,
        "plant": "nonlinear" if cfg.tank is not None else "linear",
        **metric_values(result),
        "sliding_loss_threshold": threshold,
        "status_counts": result.status_counts,
        "samples": result.samples,
        "failed_samples": result.status_counts.get("failed", 0),
        "fallback_samples": result.status_counts.get("fallback", 0),
        "retried_samples": result.status_counts.get("retried", 0),
        "fine_steps": result.fine_steps,
        "diverged_at": result.diverged_at,
        "warnings": warnings,
        "import_time": import_time,
        "design_time": design_time,
        "controller_time": result.controller_time,
        "fine_time": result.fine_time,
        "time_per_sample": result.controller_time / max(result.samples, 1),
        "time_per_fine_step": result.fine_time / max(result.fine_steps, 1),
        "write_time": write_time,
        "kernel": result.extra.get("kernel"),
        "jit_time": result.extra.get("jit_time"),
        "uncertainty": uncertainty_summary(cfg, result),
        "provenance": prov,
    }


def uncertainty_summary(cfg: Config, result) -> dict:
    """summary.json's ``uncertainty``: the seed the random elements were drawn from, the
    bound of Assumption A2 and how the applied phi met it (over every fine step), and what
    was realised of each element (the switching signal, the mismatch norms)."""
    c = cfg.cfg
    d = c.disturbance
    out: dict = {
        "seed": c.seed,
        "random_elements": cfg.random_elements(),
        "gamma": d.gamma if d is not None else 0.0,
        "delta": d.delta if d is not None else 0.0,
        "max_norm_phi": result.max_norm_phi,
        "a2_margin": result.a2_margin,
        "a2_holds": bool(result.a2_margin <= 0.0),
        "state_dependent": cfg.state_dependent,
        "unmatched": bool(cfg.unmatched),
    }
    if cfg.noise is not None:
        nz = cfg.noise
        out["noise"] = {"kind": nz.kind, "std": nz.std, "amplitude": nz.amplitude,
                        "bandwidth": nz.bandwidth, "dwell": nz.dwell,
                        "clip_to_delta": nz.clip_to_delta,
                        "clipped_steps": result.clipped_steps}
    if cfg.switching_random:
        out["switching"] = {"times": cfg.switch_times.tolist(),
                            "models": (cfg.switch_models + 1).tolist()}
    if cfg.A_true is not None:
        out["mismatch"] = {"source": "plant.mismatch" if c.plant.mismatch is not None
                           else "plant.true_A",
                           "relative": c.plant.mismatch.relative if c.plant.mismatch else None,
                           "realised_relative": cfg.mismatch_relative.tolist()}
    return out


@contextlib.contextmanager
def graceful_stop():
    """SIGINT and SIGTERM set a flag that the simulation polls between samples.

    Yields the poll function (returns "SIGINT"/"SIGTERM" once a signal arrived). Outside the
    main thread (e.g. in a Dask worker thread) signals cannot be caught: the poll then always
    returns None and the default behaviour stays.
    """
    import signal

    caught: list[str] = []

    def handler(signum, frame):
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


def write_json(path: Path, data: dict, sync: bool = False) -> None:
    """Strict JSON (non-finite numbers become null), written to a temporary name and renamed
    (``sync``: flushed to the disk before the rename). A failed write leaves no temporary."""
    tmp = path.with_name(path.name + ".tmp")
    text = json.dumps(strict(data), indent=2, allow_nan=False) + "\n"
    try:
        with tmp.open("w", encoding="utf-8") as fh:
            fh.write(text)
            if sync:
                fh.flush()
                os.fsync(fh.fileno())
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def strict(v: object) -> object:
    """``v`` as plain JSON/CSV values: numpy scalars and arrays become Python numbers and
    lists, and a non-finite number (NaN, +-inf) becomes None (JSON null, an empty CSV cell).
    Every summary (summary.json, summary.csv, compare.csv) is written through it."""
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, dict):
        return {str(k): strict(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [strict(x) for x in v]
    if isinstance(v, np.ndarray):
        return strict(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    raise TypeError(f"not a summary value: {type(v).__name__}")
