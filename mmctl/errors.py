"""Exception hierarchy: one root, specific subclasses whose messages say what to do."""

from __future__ import annotations

import os
import sys


class MmctlError(Exception):
    """Root of every error mmctl raises on purpose (exit code 2 in the CLI).

    ``category`` is what the CLI's one line says failed (``mmctl: <category>: ...``).
    """

    category = "error"


class ConfigError(MmctlError):
    """A configuration value is missing, malformed or inconsistent.

    Parameters
    ----------
    key
        Dotted path of the offending key, e.g. ``mpc.Np``.
    expected
        What a valid value looks like.
    got
        A short rendering of the value that was given.
    """

    category = "config error"

    def __init__(self, key: str, expected: str, got: object | None = None) -> None:
        self.key = key
        self.expected = expected
        self.got = got
        msg = f"{key}: expected {expected}"
        if got is not None:
            msg += f", got {_short(got)}"
        super().__init__(msg)


class DesignError(MmctlError):
    """The controller cannot be designed for this plant (e.g. no stabilising Riccati solution)."""

    category = "design error"


class ExpressionError(MmctlError):
    """A disturbance expression is not in the safe expression language."""


class RunError(MmctlError):
    """A run cannot be started or written (e.g. the run directory exists)."""

    category = "run error"


class TraceError(MmctlError):
    """A trace file cannot be read: missing, unreadable, truncated or not an mmctl trace."""

    category = "trace error"


class StorageError(OSError):
    """Writing a run failed for a reason of the system, not of the input: the disk is full, an
    I/O error, a permission. Exit code 3 in the CLI; the message says what was being written
    and what was kept. ``errno`` is the system's error number when there is one."""

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(errno, message)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _from_h5py(unraisable) -> bool:
    """Whether an unraisable exception was raised by h5py: its object is h5py's (by module or
    name, as Cython's ``'h5py._objects.ObjectID.__dealloc__'``) or a frame of its traceback is
    in the h5py package."""
    obj = getattr(unraisable, "object", None)
    module = str(getattr(obj, "__module__", "") or "")
    if module == "h5py" or module.startswith("h5py."):
        return True
    if any("h5py." in text for text in (repr(obj), str(getattr(unraisable, "err_msg", "") or ""))):
        return True
    tb = unraisable.exc_traceback
    while tb is not None:
        if f"{os.sep}h5py{os.sep}" in tb.tb_frame.f_code.co_filename:
            return True
        tb = tb.tb_next
    return False


def quiet_h5py_unraisable() -> None:
    """Drop the "Exception ignored in ..." reports of h5py objects (install once).

    After a write error (a full disk) h5py raises again for every object it fails to release
    while they are collected, hundreds of lines on stderr; the failure itself is reported once
    (a :class:`StorageError`) and the partial trace marked. An unraisable exception whose
    object, message or traceback is h5py's is dropped; every other one goes to the hook that
    was installed before. Installed by the CLI at start and by the trace writer on its first
    error; calling it again does nothing. It needs no h5py (the CLI starts without it).
    """
    previous = sys.unraisablehook
    if getattr(previous, "_mmctl_h5py", False):
        return

    def hook(unraisable) -> None:
        if not _from_h5py(unraisable):
            previous(unraisable)

    hook._mmctl_h5py = True
    sys.unraisablehook = hook


class Interrupted(Exception):  # noqa: N818 - it is the event, not an error
    """A run was asked to stop (SIGINT/SIGTERM); raised between two samples, or at once while
    the figures are drawn.

    Not an :class:`MmctlError`: it is no fault of the input, and it maps to exit codes
    130/143, not 2. ``str(exc)`` is the signal's name. :func:`mmctl.runs.pipeline.run` fills in what
    was kept: ``complete`` (True when the run itself had ended: a trace ``traces.h5`` and a
    summary.json; only the figures are missing) and ``kept`` (the trace file kept, or None).
    """

    def __init__(self, signal: str = "SIGINT") -> None:
        super().__init__(signal)
        self.signal = signal
        self.complete = False
        self.kept = None
        self.note = ""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as SIGINT raises :class:`KeyboardInterrupt`
    (the console script installs it first thing: :mod:`mmctl._entry`): every place that
    survives a Ctrl-C survives a SIGTERM the same way (``except Exception`` does not swallow
    it), and the command ends with exit code 143 and a line saying what was interrupted.
    ``signal`` is ``"SIGTERM"`` (:func:`signal_name`)."""

    signal = "SIGTERM"


def signal_name(exc: BaseException) -> str:
    """The signal that ``exc`` stands for: ``SIGTERM`` (:class:`Terminated`, an
    :class:`Interrupted` of SIGTERM) or ``SIGINT`` (KeyboardInterrupt, Interrupted)."""
    return getattr(exc, "signal", None) or "SIGINT"


def signal_exit(exc: BaseException) -> int:
    """The exit code of a command stopped by ``exc``: 143 for SIGTERM, 130 for SIGINT."""
    return 143 if signal_name(exc) == "SIGTERM" else 130


def one_line(exc: BaseException) -> str:
    """An exception as ``Type: message`` on one line (its message may hold newlines).

    Parameters
    ----------
    exc
        Any exception.

    Returns
    -------
    str
        ``Type: message`` with every run of whitespace one space; ``Type`` alone when the
        message is empty.
    """
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class MissingExtra(MmctlError, ImportError):  # noqa: N818 - named by the extra it asks for
    """An optional dependency is not installed; the message names the extra that brings it.

    Parameters
    ----------
    what
        What needed it, e.g. ``Trace.to_xarray``.
    module
        The missing module, e.g. ``xarray``.
    extra
        The extra of mmctl that installs it.
    """

    def __init__(self, what: str, module: str, extra: str = "analysis") -> None:
        self.what = what
        self.module = module
        self.extra = extra
        super().__init__(f"{what} needs {module}, which is not installed: "
                         f'pip install "mmctl[{extra}]"')
