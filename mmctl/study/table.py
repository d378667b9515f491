"""summary.csv: a sweep's table of runs (one row per run: id, name, folder, swept values,
status, metrics, warnings), its strict CSV writer (atomic) and its reader.

Cells a spreadsheet would take for a formula (text starting with ``=``, ``+``, ``-``, ``@``,
a tab or a carriage return: OWASP's "CSV injection") are written with a leading ``'``, as is
text that starts with ``'`` itself; a number (``-0.5``, ``1e-05``, ``+3``) is written as it is.
:func:`load_rows` removes that one leading ``'``: every table mmctl writes (summary.csv,
compare.csv, stats.csv) reads back as it was written (:func:`escape_cell`).

A swept key whose name is one of summary.csv's own columns (``name``, ``dir``, ``status``, a
metric, ...) is written under the column ``swept:KEY`` (:func:`mmctl.study.stats.swept_column`).
"""

from __future__ import annotations

import csv
import errno
import io
import os
import re
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mmctl._io import UnsafeFileError, check_regular, strict, write_text
from mmctl.errors import ConfigError, RunError, one_line
from mmctl.runs.metrics import RUN_METRICS
from mmctl.status import has_results, status_reasons
from mmctl.study.grammar import MAX_RUNS, format_value
from mmctl.study.resume import read_sweep_yaml
from mmctl.study.spec import RunSpec, SweepSpec
from mmctl.study.stats import FIXED, SWEEP_KEY, merge_rows, swept_column

SAMPLE_STATUSES = ("solved", "softened", "retried", "fallback", "failed")  # controller.STATUSES
METRICS = (
    *(m.name for m in RUN_METRICS),
    "samples", *SAMPLE_STATUSES, "fine_steps", "wall_time", "time_per_sample",
    "time_per_fine_step",
)
TIMING = ("wall_time", "time_per_sample", "time_per_fine_step")
# summary.csv's own columns: a swept key of one of these names is written as swept:KEY
OWN_COLUMNS = frozenset((*FIXED, SWEEP_KEY, "status", *METRICS, "warnings", "why"))
# summary.csv (and compare.csv) larger than this is refused before it is read: 1 MB and 4 KB
# per run of the largest sweep (grammar.MAX_RUNS runs; a row of the paper's sweep is ~0.6 KB)
MAX_TABLE_BYTES = 2**20 + MAX_RUNS * 4096

QUOTE = "'"  # the prefix of an escaped cell
FORMULA_START = ("=", "+", "-", "@", "\t", "\r", QUOTE)  # the cells escaped (unless numbers)
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def escape_cell(v: object) -> object:
    """A cell as written to a CSV table: text starting with ``=``, ``+``, ``-``, ``@``, a tab,
    a carriage return or ``'`` gets a leading ``'`` (a spreadsheet shows it as text instead of
    evaluating a formula), unless it is a number (``-0.5``, ``+3``, ``-1e-05``: kept as it is,
    so that it stays a number). Anything else (numbers, None) is returned as it is.

    Parameters
    ----------
    v
        A cell (after :func:`mmctl._io.strict`).

    Returns
    -------
    object
        The cell to write; :func:`unescape_cell` undoes it.
    """
    if isinstance(v, str) and v.startswith(FORMULA_START) and not _NUMBER.fullmatch(v):
        return QUOTE + v
    return v


def unescape_cell(text: str) -> str:
    """A cell as read from a table mmctl wrote: without the leading ``'`` of
    :func:`escape_cell`."""
    return text[1:] if text.startswith(QUOTE) else text


def row_for(spec: SweepSpec, r: RunSpec, summary: dict | None) -> dict:
    """A run's row of summary.csv.

    Parameters
    ----------
    spec
        The sweep (its swept keys are columns).
    r
        The run.
    summary
        Its summary.json, or None when it has not run.

    Returns
    -------
    dict
        ``run_id``, ``name``, ``dir``, the swept values (as :func:`format_value` writes them,
        under the key's name, or ``swept:KEY`` for a key named as a column of the table),
        ``status`` (``ok``, ``degraded``, ``diverged at t = ...``, ``failed: ...``, ``not run``
        or the run's config error), :data:`METRICS`, ``warnings`` and ``why``; the metrics
        are empty for a run without results.
    """
    row: dict[str, Any] = {"run_id": r.run_id, "name": r.name, "dir": r.dirname}
    for k in spec.keys:
        row[swept_column(k, OWN_COLUMNS | row.keys())] = \
            format_value(r.overrides[k]) if k in r.overrides else ""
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
    rule (:func:`mmctl.status.status_reasons`) applied to its warnings."""

    s = summary or {}
    reasons = s.get("status_reasons")
    if isinstance(reasons, list):
        return [str(r) for r in reasons]
    warnings = s.get("warnings")
    return status_reasons(str(s.get("status", "")), warnings if isinstance(warnings, list) else [])


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` as a strict CSV table, atomically (:func:`write_text`).

    Parameters
    ----------
    path
        The table (summary.csv, compare.csv, stats.csv).
    rows
        Mappings column -> value with the same columns, in the order of the first row; every
        cell goes through :func:`mmctl._io.strict` (a non-finite number or None is an empty
        cell) and :func:`escape_cell` (as does the header). No rows: nothing is written.

    Raises
    ------
    OSError
        When the table cannot be written. On a full disk an existing table is rewritten in
        place instead (in the blocks it holds; ``--resume`` rebuilds it from the run folders
        should that be cut short).
    """
    if not rows:
        return
    cols = list(rows[0])
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow([escape_cell(c) for c in cols])
    for r in rows:
        cells = strict(r)
        w.writerow([escape_cell(cells.get(c)) for c in cols])
    try:
        write_text(path, buf.getvalue(), newline="")
    except OSError as exc:
        if exc.errno != errno.ENOSPC or path.is_symlink() or not path.is_file():
            raise
        fd = os.open(path, os.O_WRONLY | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            fh.write(buf.getvalue())


def load_rows(sweep_dir: Path) -> list[dict]:
    """The rows of a sweep folder's summary.csv.

    Parameters
    ----------
    sweep_dir
        The sweep folder.

    Returns
    -------
    list of dict
        One mapping column -> cell text per run, in the table's order (cells unescaped:
        :func:`unescape_cell`).

    Raises
    ------
    ConfigError
        On ``SWEEP_DIR`` without summary.csv, or naming the file when it is not a regular file
        of at most :data:`MAX_TABLE_BYTES` (a FIFO, a device, a huge file) or not a
        well-formed table (a short row, bytes that are not UTF-8, no header).
    """
    cells = _cells(sweep_dir)
    header = next(cells)
    return [dict(zip(header, row, strict=True)) for row in cells]


def load_columns(sweep_dir: Path, choose: Callable[[list[str]], list[str]]
                 ) -> tuple[list[str], list[tuple[str, ...]]]:
    """Some columns of a sweep folder's summary.csv, read row by row: only the cells of the
    columns ``choose`` picks from the header are kept (as tuples), so memory grows with
    those, not with the whole table (100,000 runs: docs/performance.md).

    Parameters
    ----------
    sweep_dir
        The sweep folder.
    choose
        The header -> the columns to keep (it may raise, e.g. on an unknown column).

    Returns
    -------
    columns : list of str
        What ``choose`` returned.
    rows : list of tuple of str
        Each row's cells of those columns, in the table's order.

    Raises
    ------
    ConfigError
        As :func:`load_rows`.
    """
    cells = _cells(sweep_dir)
    header = next(cells)
    columns = choose(list(header))
    at = [header.index(c) for c in columns]
    return columns, [tuple(row[i] for i in at) for row in cells]


def table_cells(path: Path, key: str, expected: str, got: str | None) -> Iterator[list[str]]:
    """The rows (lists of cells, unescaped: :func:`unescape_cell`) of a CSV table mmctl wrote,
    read one at a time once the file is checked: a regular file of at most
    :data:`MAX_TABLE_BYTES`, opened non-blocking and checked again on the descriptor (a FIFO
    swapped in cannot hang the reader).

    Raises
    ------
    ConfigError
        On ``key`` (``expected``, ``got``) when the file is missing; naming the file when it is
        not such a file, not UTF-8 or not CSV.
    """
    try:
        check_regular(path, MAX_TABLE_BYTES)
    except UnsafeFileError as exc:
        if exc.problem == "missing":
            raise ConfigError(key, expected, got) from None
        raise ConfigError(str(path), f"a regular {path.name} of at most "
                          f"{MAX_TABLE_BYTES // 2**20} MB", exc.reason) from None

    def read() -> Iterator[list[str]]:
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
            with os.fdopen(fd, newline="", encoding="utf-8") as fh:
                if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                    raise ConfigError(str(path), f"a regular {path.name}", "not a regular file")
                for cells in csv.reader(fh):
                    yield [unescape_cell(c) for c in cells]
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise ConfigError(str(path), f"a readable UTF-8 {path.name}",
                              one_line(exc)) from None

    return read()


def _cells(sweep_dir: Path) -> Iterator[list[str]]:
    """summary.csv's header, then its rows (lists of cells; blank lines skipped), read one at
    a time, each checked (:func:`load_rows` says what raises)."""
    path = Path(sweep_dir) / "summary.csv"
    lines = table_cells(path, "SWEEP_DIR", "a sweep folder with summary.csv", str(sweep_dir))
    header = next(lines, None)
    if not header or len(set(header)) != len(header) or not {"name", "status"} <= set(header):
        raise ConfigError(str(path), "a summary.csv with a header naming its columns (name, "
                          "status, ...)", ",".join(header or [])[:60])

    def rows() -> Iterator[list[str]]:
        yield header
        for line, cells in enumerate(lines, start=2):
            if not cells:
                continue
            if len(cells) != len(header):
                raise ConfigError(str(path), f"{len(header)} cells in every row",
                                  f"{len(cells)} in line {line}")
            yield cells

    return rows()


def read_table(path: Path, key: str, expected: str,
               got: str | None) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of a CSV table mmctl wrote, read whole (:func:`table_cells`)."""
    lines = table_cells(path, key, expected, got)
    return next(lines, []), list(lines)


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
