"""summary.csv against the disk: ``mmctl summarize`` and ``--stats`` report a run as its
folder holds it now, not as the table said when it was written.

A row with results (``ok``, ``degraded``, ``diverged``) is kept only while its folder still
holds a summary.json of a finished run (:func:`mmctl.study.resume.summary_problem`) of the
same status and a traces.h5 that is a regular file; otherwise its status becomes
``stale: <why>`` (a ``failed`` run for the statistics: it counts in ``frac_failed``, not in
``frac_ok``) and its metrics are emptied. The check reads one summary.json and stats one file
per run; the trace is not read (``sweep --resume`` verifies it through, and reruns it).
"""

from __future__ import annotations

from pathlib import Path

from mmctl._io import UnsafeFileError, check_regular
from mmctl.status import classify, has_results
from mmctl.study.resume import read_summary, summary_problem
from mmctl.study.stats import metric_columns

STALE = "stale"  # the first word of the status of a row the disk no longer backs


def run_problem(run_dir: Path, status: str) -> str:
    """Why the folder of a run whose summary.csv status is ``status`` no longer holds that
    run ("" when it does)."""
    if not run_dir.is_dir():
        return "its folder is missing"
    summary = read_summary(run_dir)
    why = summary_problem(summary)
    if why:
        return why
    if classify(str(summary["status"])) != classify(status):
        return f"summary.json says {summary['status']}"
    try:
        check_regular(run_dir / "traces.h5", 1 << 40)
    except UnsafeFileError as exc:
        return "traces.h5 is missing" if exc.problem == "missing" else f"traces.h5 is {exc.reason}"
    return ""


def check_rows(rows: list[dict], base: Path) -> list[tuple[str, str]]:
    """Mark the rows of summary.csv whose run folder (``base / row["dir"]``) no longer holds
    their result as stale (see the module's docstring), in place.

    Parameters
    ----------
    rows
        summary.csv's rows (cells as text).
    base
        The sweep folder (a row's ``dir`` may be absolute: merged folders).

    Returns
    -------
    list of (str, str)
        Per stale run: its name and ``why (summary.csv said STATUS)``.
    """
    if not rows:
        return []
    columns = list(rows[0])
    notes: list[tuple[str, str]] = []
    cells = stale_cells([tuple(r.get(c, "") for c in columns) for r in rows], columns, base,
                        notes)
    if notes:
        for r, row in zip(rows, cells, strict=True):
            r.update(zip(columns, row, strict=True))
    return notes


def stale_cells(rows: list[tuple[str, ...]], columns: list[str], base: Path,
                notes: list[tuple[str, str]]) -> list[tuple[str, ...]]:
    """:func:`check_rows` for the cells of some columns of summary.csv (``columns``, which
    hold ``name``, ``dir`` and ``status``): a stale run's status becomes ``stale: <why>`` and
    its metric cells empty; (name, why) of each is appended to ``notes``.

    Parameters
    ----------
    rows
        Each row's cells of ``columns``.
    columns
        The columns read (:func:`mmctl.study.table.load_columns`).
    base
        The sweep folder.
    notes
        Where the stale runs are listed.

    Returns
    -------
    list of tuple of str
        The rows, the stale ones rewritten.
    """
    if not {"dir", "status"} <= set(columns):
        return rows
    at_dir, at_status = columns.index("dir"), columns.index("status")
    at_name = columns.index("name") if "name" in columns else at_dir
    blank = [i for i, c in enumerate(columns) if c in set(metric_columns(columns))]
    text = [i for i, c in enumerate(columns) if c in ("why", "warnings")]
    for k, row in enumerate(rows):
        status = row[at_status]
        if not has_results(status):
            continue
        why = run_problem(base / row[at_dir], status)
        if not why:
            continue
        notes.append((row[at_name] or row[at_dir], f"{why} (summary.csv said {status})"))
        cells = list(row)
        cells[at_status] = f"{STALE}: {why}"
        for i in blank + text:
            cells[i] = ""
        rows[k] = tuple(cells)
    return rows
