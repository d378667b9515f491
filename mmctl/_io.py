"""Plain values, safe reads and atomic writes, once for the package.

:func:`to_plain` is the one conversion of configuration mappings, sweep files and summaries to
plain Python values (YAML, JSON, hashes); ``strict=True`` is the form every summary is written
in (summary.json, summary.csv, compare.csv).

Every file mmctl reads is checked by :func:`check_regular` (a regular file within a size cap,
so that a FIFO cannot hang a reader and ``/dev/zero`` cannot fill the memory) and read by
:func:`read_bytes`; every file it writes goes through :func:`atomic_open` (or
:func:`write_text`, :func:`write_json` on top of it): a temporary created with
``O_CREAT | O_EXCL | O_NOFOLLOW`` under a fresh name (a symbolic link planted in the output
folder is never followed), renamed over the target, which must not be a symbolic link itself.
A reader finds the old file or the new one, never half a file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np


def to_plain(v: object, *, strict: bool = False) -> object:
    """``v`` as plain Python values: mappings (keys as strings), lists (also of tuples and
    numpy arrays), bool, int, float, str, None.

    Parameters
    ----------
    v
        A value of a configuration, a sweep file or a summary: nested dicts, lists, tuples,
        numpy arrays and scalars, Python scalars.
    strict
        The form of a summary (JSON, CSV): a non-finite number (NaN, +-inf) becomes None
        (JSON null, an empty CSV cell), and a value of any other type is refused. Otherwise
        such values are returned as they are (the YAML writer refuses what it cannot write).

    Returns
    -------
    object
        The converted value.

    Raises
    ------
    TypeError
        With ``strict``, for a value that is not one of the above.
    """
    if isinstance(v, dict):
        return {str(k): to_plain(x, strict=strict) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_plain(x, strict=strict) for x in v]
    if isinstance(v, np.ndarray):
        return to_plain(v.tolist(), strict=strict)
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return None if strict and not math.isfinite(f) else f
    if isinstance(v, np.generic):  # numpy strings, complex numbers
        return v.item()
    if strict and not (v is None or isinstance(v, str)):
        raise TypeError(f"not a summary value: {type(v).__name__}")
    return v


def strict(v: object) -> object:
    """``v`` as plain JSON/CSV values (:func:`to_plain` with ``strict=True``): numpy scalars
    and arrays become Python numbers and lists, a non-finite number becomes None. Every summary
    (summary.json, summary.csv, compare.csv) is written through it.

    Parameters
    ----------
    v
        A summary, a row or one value of it.

    Returns
    -------
    object
        The plain value.

    Raises
    ------
    TypeError
        For a value that is not a number, string, None, list or mapping.
    """
    return to_plain(v, strict=True)


class UnsafeFileError(OSError):
    """A file mmctl was asked to read or write is not a safe one: not a regular file, larger
    than its cap, a symbolic link where a file is written, or unreadable. Callers turn it into
    their own error (:class:`~mmctl.errors.ConfigError` on a key, a trace or storage error).

    Attributes
    ----------
    path
        The file.
    reason
        What it is instead, in a few words (``"a FIFO"``, ``"12,345,678 bytes"``).
    problem
        ``"missing"``, ``"unreadable"`` (the system refused: a permission, an I/O error),
        ``"not regular"``, ``"too large"`` or ``"link"`` (a symbolic link where a file is
        written).
    """

    def __init__(self, path: str | Path, reason: str, problem: str) -> None:
        self.path = str(path)
        self.reason = reason
        self.problem = problem
        super().__init__(f"{path} ({reason})")

    def __str__(self) -> str:
        return f"{self.path} ({self.reason})"


def _kind(mode: int) -> str:
    return ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
            else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
            else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")


def check_regular(path: str | Path, limit: int) -> os.stat_result:
    """The status of ``path`` if it is a regular file of at most ``limit`` bytes (a symbolic
    link is followed: what counts is what a reader would open).

    Parameters
    ----------
    path
        The file to be read (by mmctl or by a library such as h5py).
    limit
        The size cap in bytes.

    Returns
    -------
    os.stat_result
        Its status.

    Raises
    ------
    UnsafeFileError
        When it is missing, unreadable, not a regular file (a FIFO would block a reader, a
        device such as ``/dev/zero`` never ends) or larger than ``limit``.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise UnsafeFileError(path, "no such file", "missing") from None
    except OSError as exc:
        raise UnsafeFileError(path, exc.strerror or str(exc), "unreadable") from None
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFileError(path, _kind(st.st_mode), "not regular")
    if st.st_size > limit:
        raise UnsafeFileError(path, f"{st.st_size:,} bytes, more than {limit:,}", "too large")
    return st


def read_bytes(path: str | Path, limit: int) -> bytes:
    """The content of a regular file of at most ``limit`` bytes, checked before it is read
    (:func:`check_regular`) and again on the open descriptor, which is opened non-blocking:
    a file swapped for a FIFO meanwhile cannot hang the reader, one that grows is cut off.

    Parameters
    ----------
    path
        The file.
    limit
        The size cap in bytes.

    Returns
    -------
    bytes
        Its content.

    Raises
    ------
    UnsafeFileError
        As :func:`check_regular`, or when reading fails.
    """
    check_regular(path, limit)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise UnsafeFileError(path, exc.strerror or str(exc), "unreadable") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UnsafeFileError(path, _kind(st.st_mode), "not regular")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise UnsafeFileError(path, exc.strerror or str(exc), "unreadable") from None
    finally:
        os.close(fd)
    if len(data) > limit:  # it grew meanwhile, or a size the system does not report
        raise UnsafeFileError(path, f"more than {limit:,} bytes", "too large")
    return data


TEMPORARY_MARK = ".tmp-"  # NAME.tmp-PID-HEX: a temporary of atomic_open


def is_temporary(name: str) -> bool:
    """Whether a file name is that of a temporary :func:`atomic_open` writes (left behind only
    when the writer was killed)."""
    return TEMPORARY_MARK in name


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", *, sync: bool = False,
                newline: str | None = None) -> Iterator[IO]:
    """A file object that becomes ``path`` when the block ends without an exception.

    The temporary ``NAME.tmp-PID-HEX`` beside ``path`` is created with
    ``O_CREAT | O_EXCL | O_NOFOLLOW`` (mode 0o644 before the umask): a file or symbolic link
    planted under that name makes the open fail instead of being written through. On success
    it is renamed over ``path`` (a rename replaces a directory entry, it never follows a link);
    on any exception it is removed and the old ``path`` is untouched.

    Parameters
    ----------
    path
        The file to write; its folder exists. A symbolic link there is refused.
    mode
        ``"w"`` (text, UTF-8) or ``"wb"``.
    sync
        Flush the file to the disk before the rename (the commit of a run).
    newline
        As for :func:`open` in text mode.

    Yields
    ------
    IO
        The open temporary file.

    Raises
    ------
    UnsafeFileError
        When ``path`` is a symbolic link.
    OSError
        When the file cannot be written; a failed write leaves no temporary behind.
    """
    path = Path(path)
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode 'w' or 'wb', got {mode!r}")
    if path.is_symlink():
        raise UnsafeFileError(path, "a symbolic link: mmctl does not write through links in its "
                          "output folders; remove it", "link")
    tmp = path.with_name(f"{path.name}{TEMPORARY_MARK}{os.getpid()}-{secrets.token_hex(4)}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | \
        getattr(os, "O_CLOEXEC", 0)
    fd = os.open(tmp, flags, 0o644)
    try:
        if mode == "wb":
            fh = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding="utf-8", newline=newline)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    try:
        with fh:
            yield fh
            fh.flush()
            if sync:
                os.fsync(fh.fileno())
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text(path: Path, text: str, *, sync: bool = False, newline: str | None = None) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_open`): a reader finds the old
    file or the new one.

    Parameters
    ----------
    path
        The file to write (its folder exists; a symbolic link there is refused).
    text
        The whole content (UTF-8).
    sync
        Flush the file to the disk before the rename (the commit of a run).
    newline
        As for :func:`open`: None writes ``\\n`` as the platform's line end, ``""`` writes
        ``text`` as it is (a CSV's ``\\r\\n``).

    Raises
    ------
    UnsafeFileError
        When ``path`` is a symbolic link.
    OSError
        When the file cannot be written; a failed write leaves no temporary behind.
    """
    with atomic_open(path, "w", sync=sync, newline=newline) as fh:
        fh.write(text)


def write_bytes(path: Path, data: bytes, *, sync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_open` in binary mode).

    Parameters
    ----------
    path
        The file to write (its folder exists; a symbolic link there is refused).
    data
        The whole content.
    sync
        Flush the file to the disk before the rename.

    Raises
    ------
    UnsafeFileError
        When ``path`` is a symbolic link.
    OSError
        When the file cannot be written; a failed write leaves no temporary behind.
    """
    with atomic_open(path, "wb", sync=sync) as fh:
        fh.write(data)


def write_json(path: Path, data: dict, sync: bool = False) -> None:
    """Write ``data`` as strict JSON (:func:`strict`: non-finite numbers become null, indented
    by 2, a final newline), atomically (:func:`write_text`).

    Parameters
    ----------
    path
        The file to write.
    data
        A summary (or any mapping of plain and numpy values).
    sync
        Flush the file to the disk before the rename.

    Raises
    ------
    TypeError
        For a value :func:`strict` refuses (nothing is written then).
    OSError
        When the file cannot be written.
    """
    write_text(path, json.dumps(strict(data), indent=2, allow_nan=False) + "\n", sync=sync)
