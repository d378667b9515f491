"""The run table ``mmctl summarize`` prints of a sweep's summary.csv rows: which columns (a
compact default, ``--columns`` or ``--all``) and in which order the rows go (``--sort``).

Pure functions over the rows (no I/O, no printing); :func:`mmctl.api.sweep_rows` and
:func:`mmctl.study.table.load_columns` read them, :func:`table_lines` draws them.
"""

from __future__ import annotations

import textwrap
from collections.abc import Iterable, Iterator, Sequence

from mmctl.errors import ConfigError
from mmctl.study.stats import SWEEP_KEY, swept_keys

#: the columns of the compact table after name, status and why: the metrics a reader looks at
#: first (those summary.csv has: the regulation metrics of docs/status.md among them), then
#: the swept keys
KEY_METRICS = ("ise", "final_to_initial", "settling_time", "max_state_violation",
               "max_abs_s")


def summary_columns(header: Sequence[str], columns: Sequence[str] | None = None,
                    all_: bool = False, option: str = "--columns") -> list[str]:
    """The columns of the run table of a summary.csv with ``header``.

    Parameters
    ----------
    header : sequence of str
        summary.csv's columns.
    columns : sequence of str, optional
        The columns asked for (``--columns a,b``): those, each once, in that order.
    all_ : bool
        Every column but ``dir`` (``--all``), when ``columns`` is None.
    option : str
        The option named in the error.

    Returns
    -------
    list of str
        ``columns``; with ``all_`` every column but ``dir``; by default a compact table:
        ``sweep`` (merged folders), ``name``, ``status``, ``why`` (when summary.csv has them),
        the :data:`KEY_METRICS` it has, the swept keys.

    Raises
    ------
    ConfigError
        On ``option`` for a column summary.csv does not have.
    """
    if columns is not None:
        for c in columns:
            if c not in header:
                raise ConfigError(option, f"columns of summary.csv ({', '.join(header)})", c)
        return list(dict.fromkeys(columns))
    if all_:
        return [c for c in header if c != "dir"]
    keys = swept_keys(header)
    lead = [c for c in (SWEEP_KEY, "name", "status", "why") if c in header]
    metrics = [m for m in KEY_METRICS if m in header]
    return list(dict.fromkeys([*lead, *metrics, *(k for k in keys if k != SWEEP_KEY)]))


def sort_cells(rows: Sequence[tuple[str, ...]], at: int) -> list[tuple[str, ...]]:
    """The rows (tuples of cells, as :func:`mmctl.study.table.load_columns` reads them)
    sorted by the cell at index ``at`` (``--sort``): numbers by value first, then the other
    cells as text; stable."""

    def key(r: tuple[str, ...]) -> tuple:
        try:
            return (0, float(r[at]), "")
        except ValueError:
            return (1, 0.0, r[at])

    return sorted(rows, key=key)


def changed_at(rows: Sequence[tuple[str, ...]], columns: Sequence[str],
               keep: Sequence[str] = ("name",)) -> list[int]:
    """The indices of the ``columns`` whose cells differ between rows (``--only-changed``),
    and of ``keep`` (kept whatever their cells), in order."""
    return [i for i, c in enumerate(columns) if c in keep or len({r[i] for r in rows}) > 1]


FOLD = 120  # a cell wider than this many characters folds onto several lines


def column_widths(columns: Sequence[str], rows: Sequence[Sequence[str]],
                  width: int | None = None) -> list[int]:
    """The widths of the columns of :func:`table_lines`: each the longest of its header and
    cells, at most :data:`FOLD`; with ``width`` (a terminal's), the widest ones narrowed
    until a line fits in it (not below 4 characters, nor below a column's own width when
    that is less)."""
    widths = [len(c) for c in columns]
    for r in rows:
        for i, cell in enumerate(r):
            if len(cell) > widths[i]:
                widths[i] = len(cell)
    widths = [min(w, FOLD) for w in widths]
    if width is not None:
        floor = [min(w, 4) for w in widths]
        while sum(widths) + 3 * len(widths) + 1 > width:
            i = max(range(len(widths)), key=lambda j: widths[j] - floor[j])
            if widths[i] <= floor[i]:
                break
            widths[i] -= 1
    return widths


def table_lines(columns: Sequence[str], rows: Iterable[Sequence[str]],
                widths: Sequence[int]) -> Iterator[str]:
    """The run table as lines of text, one row at a time (rich's ``HEAVY_HEAD`` box, as a
    ``rich.table.Table`` draws it): the header, then every row; a cell wider than its
    column is wrapped at spaces and folded (a long word is cut). Memory does not grow with
    the rows, and the time is linear in them.

    Parameters
    ----------
    columns : sequence of str
        The header.
    rows : iterable of sequences of str
        The cells, as many per row as ``columns``.
    widths : sequence of int
        The width of each column (:func:`column_widths`).

    Yields
    ------
    str
        One line of the table (without its newline).
    """

    def rule(left: str, fill: str, mid: str, right: str) -> str:
        return left + mid.join(fill * (w + 2) for w in widths) + right

    def lines(cells: Sequence[str], bar: str) -> Iterator[str]:
        if all(len(c) <= w for c, w in zip(cells, widths, strict=True)):  # one line
            yield bar + bar.join(f" {c:<{w}} " for c, w in zip(cells, widths, strict=True)) + bar
            return
        parts = [[c] if len(c) <= w else (textwrap.wrap(c, w) or [""])
                 for c, w in zip(cells, widths, strict=True)]
        for k in range(max(len(p) for p in parts)):
            yield bar + bar.join(f" {p[k] if k < len(p) else '':<{w}} "
                                 for p, w in zip(parts, widths, strict=True)) + bar

    yield rule("┏", "━", "┳", "┓")
    yield from lines(columns, "┃")
    yield rule("┡", "━", "╇", "┩")
    for r in rows:
        yield from lines(r, "│")
    yield rule("└", "─", "┴", "┘")
