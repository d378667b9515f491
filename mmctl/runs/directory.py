"""The run directory: DIR/config.yaml, DIR/traces.h5, DIR/summary.json, DIR/fig1..4.png (and
fig5.png, levels and flows, for the nonlinear plant).

How a folder is named (:func:`fresh_run_dir`, :func:`safe_name`), claimed and locked for one
run (:func:`claim`), replaced by ``--overwrite`` only at the commit of the new run
(:class:`Target`: swap, discard), what a killed ``--overwrite`` left beside it, whether a folder
holds a complete run (:func:`run_is_complete`), and whether its trace fits
(:func:`check_trace_size`).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import glob
import json
import os
import re
import shutil
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from mmctl._io import UnsafeFileError, is_temporary, read_bytes
from mmctl.config import MAX_TRACE_BYTES, TRACE_KEYS, Config
from mmctl.errors import ConfigError, RunError, StorageError
from mmctl.plots import figure_files
from mmctl.status import FINISHED


def safe_name(name: str, allowed: str = "A-Za-z0-9_.-", limit: int = 80) -> str:
    """A folder-safe rendering of a name.

    Parameters
    ----------
    name
        Any name (a run's, a sweep run's).
    allowed
        The body of a regex character class: the characters kept; the others become "_".
    limit
        The longest result.

    Returns
    -------
    str
        The name without leading or trailing dots, at most ``limit`` characters ("run" when
        nothing is left).
    """
    s = re.sub(f"[^{allowed}]+", "_", name).strip("._") or "run"
    return s[:limit]


def fresh_run_dir(name: str, root: Path = Path("runs")) -> Path:
    """A new folder name for a run: ``root/NAME-YYYYmmdd-HHMMSS`` (``-2``, ``-3``, ... when
    taken).

    Parameters
    ----------
    name
        The run's name (:func:`safe_name` renders it).
    root
        The folder the runs go to.

    Returns
    -------
    Path
        A path that does not exist yet (nothing is created).
    """
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{safe_name(name)}-{stamp}"
    out = base
    k = 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


RUN_MARKERS = ("config.yaml", "summary.json", "traces.h5", "traces.h5.partial")
MAX_SUMMARY_BYTES = 2**20  # a summary.json larger than this is not read (one is ~3 KB)


def read_summary(run_dir: str | Path) -> tuple[dict | None, str]:
    """A run's summary.json, read only when it is a regular file of at most
    :data:`MAX_SUMMARY_BYTES` (a FIFO would block the reader, ``/dev/zero`` never ends).

    Parameters
    ----------
    run_dir
        The run's folder.

    Returns
    -------
    tuple of (dict or None, str)
        The mapping and ``""``, or None and why not in a few words (``no summary.json``,
        ``summary.json is a FIFO``, ``summary.json does not parse``, ...).
    """
    try:
        data = read_bytes(Path(run_dir) / "summary.json", MAX_SUMMARY_BYTES)
    except UnsafeFileError as exc:
        return None, "no summary.json" if exc.problem == "missing" else \
            f"summary.json is {exc.reason}"
    try:
        s = json.loads(data)
    except (ValueError, RecursionError):  # not UTF-8, not JSON, nested too deeply
        return None, "summary.json does not parse"
    if not isinstance(s, dict):
        return None, "summary.json is not a mapping"
    return s, ""


def run_is_complete(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a complete run: the one definition (``--resume`` uses it).

    A run ends in one atomic step: its trace is closed (``complete = True``) under the name
    ``traces.h5.partial``, its summary.json is written (status ``ok``, ``degraded`` or
    ``diverged``), and then the trace is renamed to ``traces.h5``: that rename is the commit
    point. So a ``traces.h5`` beside such a summary is a complete run, whatever happened after
    (a kill during the figures leaves a complete run without figures), and a run killed before
    the rename has no ``traces.h5`` and is not complete.

    Parameters
    ----------
    run_dir
        The folder of one run.

    Returns
    -------
    bool
        True for a complete run.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "traces.h5").is_file():
        return False
    s, _ = read_summary(run_dir)
    return s is not None and s.get("status") in FINISHED


@dataclass
class Target:
    """Where a run is written (``write``) and where it ends up (``final``): the same folder,
    or with --overwrite a staging folder beside the previous run, swapped in at the commit.
    :func:`claim` makes it; the caller calls :meth:`release` at the end, whatever happened."""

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
        """Drop the locks (the folder stays)."""
        os.close(self.lock)
        if self.old_lock is not None:
            os.close(self.old_lock)
            self.old_lock = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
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


NAME_MAX = 255  # bytes per path component (Linux, macOS)


def check_out_name(out: Path) -> None:
    """Refuse an ``--out`` with a component longer than the filesystem takes (a
    :class:`RunError`, exit 2: the input, not the system)."""
    longest = max((len(os.fsencode(p)) for p in Path(out).parts), default=0)
    if longest > NAME_MAX:
        raise RunError(f"--out: expected folder names of at most {NAME_MAX} bytes each (the "
                       f"filesystem's limit), got one of {longest} bytes")


def _mkdir(out: Path) -> None:
    """Create ``out``; a name the filesystem refuses as too long, or a symbolic link that
    points nowhere, is the input's fault (a :class:`RunError`, exit 2), anything else the
    system's (a :class:`StorageError`, exit 3)."""
    if out.is_symlink() and not out.exists():
        raise RunError(f"--out: {out} is a symbolic link to {os.readlink(out)}, which does not "
                       "exist: remove the link or choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # the system (permissions, a full disk), not the input: exit 3
        if exc.errno == errno.ENAMETOOLONG:
            check_out_name(out)
        raise StorageError(f"cannot create the run directory {out}: {exc.strerror}",
                           exc.errno) from None


def claim(out: Path | None, name: str, overwrite: bool = False) -> Target:
    """Create the run directory and lock it; an existing non-empty directory is never reused.

    With ``overwrite`` an existing *run* directory (one holding only what mmctl writes, not a
    symbolic link, and not being written by another mmctl process: every run holds an flock on
    its directory) is replaced, but only at the commit point of the new run: the new run is
    written to a staging folder beside it (``.NAME.mmctl-new-PID``), and swapped in once it
    has ended. Any other non-empty directory is refused, so a mistyped ``--out`` cannot wipe
    unrelated files.

    Parameters
    ----------
    out
        The folder (``--out``), or None for a new one under runs/ (:func:`fresh_run_dir`).
    name
        The run's name (for a new folder).
    overwrite
        Replace a previous run in ``out`` (``--overwrite``).

    Returns
    -------
    Target
        Where to write and where the run ends up, locked.

    Raises
    ------
    RunError
        When ``out`` is taken: not empty (without ``overwrite``), not a run directory, being
        written by another process, or taken meanwhile.
    StorageError
        When the folder cannot be created.
    """
    if out is not None:
        check_out_name(out)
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
        return Target(staging, out, fd, old)
    _mkdir(out)
    fd = _lock_dir(out)
    if fd is None:
        raise RunError(f"{out} was taken by another run meanwhile; choose another --out")
    return Target(out, out, fd)


def _remove_stale_staging(out: Path) -> None:
    """Remove what a killed ``--overwrite`` of ``out`` left beside it: staging folders
    (``.NAME.mmctl-new-PID``, ``.NAME.mmctl-old-PID``) that no live process holds locked
    (a run's process holds its folder's flock until it ends, so an unlocked one is stale)."""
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


def _lock_dir(path: Path) -> int | None:
    """An exclusive flock on the directory itself (no lock file to leave behind), or None
    when another process holds it."""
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
    """Only what mmctl writes, and a summary or a trace (a lone config.yaml is the user's);
    what mmctl wrote includes the temporaries of a killed writer (:func:`mmctl._io.is_temporary`)
    and the figure folders of a killed run (:data:`PARTIAL_FIGURES`)."""
    names = {p.name for p in path.iterdir()
             if not is_temporary(p.name) and not _partial_figures(p)}
    allowed = set(RUN_MARKERS) | figure_files()
    evidence = {"summary.json", "traces.h5", "traces.h5.partial"}
    return bool(names & evidence) and names <= allowed


#: the folder a run's figures were drawn into before they were moved in place (mmctl up to
#: 0.x drew them in a helper process): ``RUN/.figures.partial-PID``; a SIGKILL left it behind
PARTIAL_FIGURES = re.compile(r"\.figures\.partial-(\d+)")


def _partial_figures(p: Path) -> int | None:
    """The PID of a figure folder a killed run left (:data:`PARTIAL_FIGURES`: a real folder,
    not a symbolic link), or None."""
    m = PARTIAL_FIGURES.fullmatch(p.name)
    if m is None or p.is_symlink() or not p.is_dir():
        return None
    return int(m.group(1))


def remove_stale_partials(run_dir: Path) -> list[Path]:
    """Remove the figure folders (:data:`PARTIAL_FIGURES`) of processes that are gone (a live
    PID's folder is its own, still being drawn).

    Parameters
    ----------
    run_dir
        A run's folder.

    Returns
    -------
    list of Path
        The folders removed.
    """
    removed = []
    for p in sorted(run_dir.iterdir()) if run_dir.is_dir() else []:
        pid = _partial_figures(p)
        if pid is None or _alive(pid):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except PermissionError:  # another user's live process
        return True
    except (ProcessLookupError, OverflowError, ValueError):  # gone (or no PID at all)
        return False
    return True


def check_trace_size(cfg: Config, out: Path | None, force: bool = False) -> int:
    """The estimated trace size (:meth:`Config.trace_bytes`); a :class:`ConfigError` naming
    the keys that set it when it exceeds MAX_TRACE_BYTES or the free space of the output
    folder's filesystem (``force`` skips both).

    Parameters
    ----------
    cfg
        The configuration to run.
    out
        Its run folder (None: under runs/); the free space is that of the nearest existing
        folder above it.
    force
        Skip both checks (``--force``).

    Returns
    -------
    int
        The estimated trace size in bytes.

    Raises
    ------
    ConfigError
        When the trace would exceed the cap or the whole filesystem (the configuration asks
        for too much).
    StorageError
        When it would fit the filesystem but not its free space (the disk is full: the
        system's state, exit 3), or the filesystem holds no files at all (``/proc``).
    """
    size = cfg.trace_bytes()
    if out is not None:
        check_out_name(out)
    if force:
        return size
    where = Path(out) if out is not None else Path("runs")
    where = where.absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    usage = shutil.disk_usage(where)
    free = usage.free
    if size > MAX_TRACE_BYTES:
        raise ConfigError(TRACE_KEYS, f"a trace within the cap of {MAX_TRACE_BYTES / 1e9:g} GB, "
                          "or --force", f"an estimated trace of {size / 1e9:.3g} GB")
    if size <= free:
        return size
    if usage.total == 0:
        raise StorageError(f"--out: the filesystem at {where} holds no files (0 bytes in all: "
                           "a pseudo filesystem such as /proc?): choose another --out",
                           errno.ENOSPC)
    if size > usage.total:
        raise ConfigError(TRACE_KEYS, f"a trace within the whole filesystem at {where} "
                          f"({usage.total / 1e9:.3g} GB), or --force",
                          f"an estimated trace of {size / 1e9:.3g} GB")
    raise StorageError(f"No space left for the run at {where}: {free / 1e9:.3g} GB free, the "
                       f"estimated trace is {size / 1e9:.3g} GB (free some space, choose "
                       "another --out, or --force)", errno.ENOSPC)


def available_memory() -> int | None:
    """The memory this machine can still give (bytes): Linux's ``MemAvailable``, else the
    free physical pages; None when neither is known."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_trace_memory(cfg: Config, force: bool = False) -> int:
    """:func:`check_trace_size` for a run kept in memory (:func:`mmctl.simulate`): the
    estimated trace (:meth:`Config.trace_bytes`, what the in-memory recorder holds) within
    MAX_TRACE_BYTES and the memory available now (:func:`available_memory`); ``force``
    skips both.

    Raises
    ------
    ConfigError
        Naming the keys that set the trace's size, with the estimate and the limit.
    """
    size = cfg.trace_bytes()
    if force:
        return size
    free = available_memory()
    limits = [(MAX_TRACE_BYTES, f"the cap of {MAX_TRACE_BYTES / 1e9:g} GB")]
    if free is not None:
        limits.append((free, f"the available memory ({free / 1e9:.3g} GB)"))
    for limit, what in limits:
        if size > limit:
            raise ConfigError(TRACE_KEYS, f"a trace in memory within {what} (a larger "
                              "simulation.record_every records fewer steps; mmctl.run writes "
                              "it to disk instead), or force=True",
                              f"an estimated trace of {size / 1e9:.3g} GB")
    return size
