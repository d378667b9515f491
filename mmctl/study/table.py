"""summary.csv: a sweep's table of runs (one row per run: id, name, folder, swept values,
status, metrics, warnings), its strict CSV writer (atomic) and its reader.
"""

from __future__ import annotations

import csv
import errno
import io
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mmctl._io import strict, write_text
from mmctl.errors import ConfigError, RunError, one_line
from mmctl.runs.metrics import RUN_METRICS
from mmctl.status import has_results, status_reasons
from mmctl.study.grammar import format_value
from mmctl.study.resume import read_sweep_yaml
from mmctl.study.spec import RunSpec, SweepSpec
from mmctl.study.stats import merge_rows

SAMPLE_STATUSES = ("solved", "softened", "retried", "fallback", "failed")  # controller.STATUSES
METRICS = (
    *(m.name for m in RUN_METRICS),
    "samples", *SAMPLE_STATUSES, "fine_steps", "wall_time", "time_per_sample",
    "time_per_fine_step",
)
TIMING = ("wall_time", "time_per_sample", "time_per_fine_step")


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
        ``run_id``, ``name``, ``dir``, the swept values (as :func:`format_value` writes them),
        ``status`` (``ok``, ``degraded``, ``diverged at t = ...``, ``failed: ...``, ``not run``
        or the run's config error), :data:`METRICS`, ``warnings`` and ``why``; the metrics
        are empty for a run without results.
    """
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
        cell goes through :func:`mmctl.runs.directory.strict` (a non-finite number or None is
        an empty cell). No rows: nothing is written.

    Raises
    ------
    OSError
        When the table cannot be written. On a full disk an existing table is rewritten in
        place instead (in the blocks it holds; ``--resume`` rebuilds it from the run folders
        should that be cut short).
    """
    if not rows:
        return
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(strict(r) for r in rows)
    try:
        write_text(path, buf.getvalue(), newline="")
    except OSError as exc:
        if exc.errno != errno.ENOSPC or not path.is_file():
            raise
        with path.open("w", newline="", encoding="utf-8") as fh:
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
        One mapping column -> cell text per run, in the table's order.

    Raises
    ------
    ConfigError
        On ``SWEEP_DIR`` without summary.csv, or naming the file when it is not a well-formed
        table (a short row, bytes that are not UTF-8, no header).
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


def _cells(sweep_dir: Path) -> Iterator[list[str]]:
    """summary.csv's header, then its rows (lists of cells; blank lines skipped), read one at
    a time, each checked (:func:`load_rows` says what raises)."""
    path = Path(sweep_dir) / "summary.csv"
    if not path.is_file():
        raise ConfigError("SWEEP_DIR", "a sweep folder with summary.csv", str(sweep_dir))

    def read() -> Iterator[list[str]]:
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                yield from csv.reader(fh)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise ConfigError(str(path), "a readable UTF-8 summary.csv", one_line(exc)) from None

    lines = read()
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
