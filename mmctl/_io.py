"""Plain values and atomic files, once for the package.

:func:`to_plain` is the one conversion of configuration mappings, sweep files and summaries to
plain Python values (YAML, JSON, hashes); ``strict=True`` is the form every summary is written
in (summary.json, summary.csv, compare.csv). :func:`write_text` and :func:`write_json` write a
file under a temporary name and rename it, so that a reader never sees half a file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path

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


def write_text(path: Path, text: str, *, sync: bool = False, newline: str | None = None) -> None:
    """Write ``text`` to ``path`` atomically: to ``path`` + ``.tmp``, then renamed over it, so
    a reader finds the old file or the new one.

    Parameters
    ----------
    path
        The file to write (its folder exists).
    text
        The whole content (UTF-8).
    sync
        Flush the file to the disk before the rename (the commit of a run).
    newline
        As for :func:`open`: None writes ``\\n`` as the platform's line end, ``""`` writes
        ``text`` as it is (a CSV's ``\\r\\n``).

    Raises
    ------
    OSError
        When the file cannot be written; a failed write leaves no temporary behind.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("w", newline=newline, encoding="utf-8") as fh:
            fh.write(text)
            if sync:
                fh.flush()
                os.fsync(fh.fileno())
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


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
