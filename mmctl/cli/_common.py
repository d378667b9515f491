"""What every command of the CLI shares: the typer app, the one-line error handling and exit
codes, the options several commands take, and the console-script entry point.

Nothing heavy is imported here (``mmctl --help`` stays light: tests/project/test_startup.py): the
command modules import the configuration layer (pydantic, yaml), the numerics (scipy, piqp),
the traces (h5py) and the figures (matplotlib) inside the commands that need them.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from mmctl._entry import sigterm_raises
from mmctl._version import __version__
from mmctl.errors import (
    ConfigError,
    Interrupted,
    MmctlError,
    quiet_h5py_unraisable,
    signal_exit,
    signal_name,
)

os.environ.setdefault("MPLBACKEND", "Agg")  # the CLI only saves figures, never shows them

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Robust multi-model predictive control via integral sliding modes: runs, figures, "
    "derived values.",
)

SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config key: KEY=VALUE (dotted key, YAML value). "
                 "Repeatable."),
]
ConfigArg = Annotated[Path, typer.Argument(help="YAML configuration file.")]
ByOpt = Annotated[str | None, typer.Option("--by", help="Group an ensemble by these swept keys "
                  "(comma-separated; default: every swept key but seed).")]
FORMATS = {"png", "pdf", "svg"}  # the figure formats of --format

F = TypeVar("F", bound=Callable[..., Any])


def clean_errors(fn: F) -> F:
    """One line and an exit code for every error: 2 for the input (``mmctl: config error:
    ...``, ``trace error``, ``run error``, ...: the category says what failed), 3 for the system
    (disk full, I/O, permissions), 130/143 and a line (:func:`stopped_line`) for SIGINT/SIGTERM
    where the command does not handle them itself (SIGTERM raises inside a command:
    :func:`mmctl._entry.sigterm_raises`).

    While the command runs, standard output and standard error are guarded
    (:class:`GuardedStream`): a reader that went away (``mmctl sweep ... | head -1``) or a full
    device (``2>/dev/full``) stops only the printing, never the work, and the exit code is the
    work's (a sweep with a failed run still exits 1).

    Parameters
    ----------
    fn : callable
        A command.

    Returns
    -------
    callable
        The command, with its errors turned into a line on stderr and an exit code.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _PHASE.clear()
        with guarded_output():
            try:
                with sigterm_raises():
                    return fn(*args, **kwargs)
            except BrokenPipeError:  # a write outside the guarded streams (a library's own)
                _quiet_pipe()
            except MmctlError as exc:
                _fail(f"mmctl: {exc.category}: {exc}", 2)
            except (KeyboardInterrupt, Interrupted) as exc:  # not handled by the command itself
                _fail(stopped_line(exc), signal_exit(exc))
            except OSError as exc:  # the system, not the input: disk full, permissions, ...
                if _unsafe(exc):  # a link planted where mmctl writes, a FIFO where it reads
                    _fail(f"mmctl: unsafe file: {exc}", 2)
                _fail(f"mmctl: system error: {exc}", 3)

    return wrapper  # type: ignore[return-value]


#: the phase of a run before anything is written, for :func:`phase`
STARTING = ("while starting (imports, reading and checking the configuration): nothing was "
            "written")
_PHASE: list[str] = []  # what the command is doing now (phase), for stopped_line


def phase(text: str) -> None:
    """Say what the command is doing now, and what it has kept: the line of a SIGINT or SIGTERM
    that ends it there (:func:`stopped_line`). ``text`` follows "stopped by SIGTERM"."""
    _PHASE[:] = [text]


def stopped_line(exc: BaseException) -> str:
    """``mmctl: stopped by SIGTERM`` and what the command was doing (:func:`phase`)."""
    note = getattr(exc, "note", "") or (_PHASE[0] if _PHASE else "")
    return f"mmctl: stopped by {signal_name(exc)}" + (f" {note}" if note else "")


class GuardedStream:
    """A standard stream whose reader may go away: a write or a flush that fails (EPIPE: the
    reader of a pipe closed it; ENOSPC: ``/dev/full``; EIO: a closed terminal) points the file
    descriptor at ``/dev/null`` and drops this and every later write, so that the command goes
    on and Python's flush at exit stays quiet. Everything else is the wrapped stream's.

    Parameters
    ----------
    stream : text stream
        ``sys.stdout`` or ``sys.stderr``.
    """

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.lost: str | None = None  # why the output is dropped (the first failure)

    def write(self, text: str) -> int:
        if not isinstance(text, str):  # a text stream (click tells text from binary this way)
            raise TypeError(f"write() argument must be str, not {type(text).__name__}")
        if self.lost is None:
            try:
                self._stream.write(text)
            except OSError as exc:
                self._lose(exc)
        return len(text)

    def flush(self) -> None:
        if self.lost is None:
            try:
                self._stream.flush()
            except OSError as exc:
                self._lose(exc)

    def _lose(self, exc: OSError) -> None:
        self.lost = exc.strerror or type(exc).__name__
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        with contextlib.suppress(OSError, ValueError):
            self._stream.flush()  # what was buffered goes to /dev/null now

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextlib.contextmanager
def guarded_output():
    """``sys.stdout`` and ``sys.stderr`` as :class:`GuardedStream` for the ``with`` block (the
    previous streams come back at its end; nested blocks keep the outer guard)."""
    saved = sys.stdout, sys.stderr
    if not isinstance(sys.stdout, GuardedStream):
        sys.stdout = GuardedStream(sys.stdout)
    if not isinstance(sys.stderr, GuardedStream):
        sys.stderr = GuardedStream(sys.stderr)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved


def _unsafe(exc: OSError) -> bool:
    """Whether ``exc`` is :class:`mmctl._io.UnsafeFileError` but "unreadable" (the system's
    refusal): a file of the input, not the system (mmctl._io loads numpy: not imported here)."""
    io = sys.modules.get("mmctl._io")
    return io is not None and isinstance(exc, io.UnsafeFileError) and exc.problem != "unreadable"


def _fail(line: str, code: int) -> None:
    try:
        typer.echo(line, err=True)
    except OSError:
        pass
    trace = sys.modules.get("mmctl.trace")  # never imported here: it loads h5py
    if trace is not None and getattr(trace, "UNCLEAN", None):
        # an HDF5 file the library could not close after a write error: HDF5 would crash at
        # exit (a segfault), so leave now, with what has been said and written
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)
    raise typer.Exit(code) from None


def _quiet_pipe() -> None:
    """stdout's reader went away: stop quietly (exit 0), and keep Python from complaining
    when it flushes stdout at exit."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    raise typer.Exit(0) from None


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mmctl {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """mmctl: experiment runner for the ISM + min-max multi-model MPC."""


def csv_list(text: str | None, key: str, allowed: set[str] | None = None) -> list[str]:
    """The items of a comma-separated option value.

    Parameters
    ----------
    text : str or None
        The option's value (None or empty: no items).
    key : str
        The option, named in the error.
    allowed : set of str, optional
        The values an item may take.

    Returns
    -------
    list of str
        The stripped, non-empty items, in order.

    Raises
    ------
    ConfigError
        On an item outside ``allowed``.
    """
    if not text:
        return []
    items = [t.strip() for t in text.split(",") if t.strip()]
    if allowed is not None:
        for t in items:
            if t not in allowed:
                raise ConfigError(key, f"a comma-separated list of {', '.join(sorted(allowed))}", t)
    return items


def refuse_with(option: str, expected: str, others: dict[str, object]) -> None:
    """Refuse the first of ``others`` that is given together with ``option``.

    Parameters
    ----------
    option : str
        The option that excludes the others (named in the error).
    expected : str
        What ``option`` expects instead, for the message.
    others : dict
        Option name -> its value (given when truthy).

    Raises
    ------
    ConfigError
        Naming ``option`` and the first other option given.
    """
    given = [name for name, value in others.items() if value]
    if given:
        raise ConfigError(option, expected, given[0])


def require_out_for_several(paths: Sequence[Path], out: Path | None, what: str) -> None:
    """Several sweep folders have no folder of their own to write ``what`` into: ``--out``.

    Raises
    ------
    ConfigError
        On ``--out`` when there are several ``paths`` and no ``out``.
    """
    if len(paths) > 1 and out is None:
        raise ConfigError("--out", f"an output folder for the {what} of several sweep folders",
                          None)


def numeric_warnings_once() -> None:
    """numpy's and scipy's RuntimeWarnings (``overflow encountered in dot``, ``invalid value``)
    as one line on stderr, the first one only: an overflowing phi or a mismatch of 1e300 makes
    dozens of them, each with a file name and a line of numpy's source. What became
    non-finite is said by the run's status (``phi_not_finite``, ``diverged``) and the findings
    of ``validate``; other warnings are shown as Python shows them."""
    import warnings

    previous = warnings.showwarning
    shown: list[str] = []

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        if not issubclass(category, RuntimeWarning):
            previous(message, category, filename, lineno, file, line)
            return
        if not shown:
            shown.append(str(message))
            with contextlib.suppress(OSError, ValueError):
                typer.echo(f"warning: numerics: {' '.join(str(message).split())} (a value beyond "
                           "the floating-point range: the status and findings say what is not "
                           "finite; later such reports are not shown)", err=True)

    warnings.showwarning = show


def main() -> None:
    """The command-line interface (the console script enters through :mod:`mmctl._entry`,
    which catches SIGTERM first)."""
    quiet_h5py_unraisable()  # h5py's errors while collecting a full disk's objects
    numeric_warnings_once()
    try:
        app()
    except KeyboardInterrupt as exc:  # outside a command (typer's own parsing)
        with contextlib.suppress(OSError):
            typer.echo(stopped_line(exc), err=True)
        sys.exit(signal_exit(exc))
    except BrokenPipeError:
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
