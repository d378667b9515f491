"""The run table ``mmctl summarize`` prints of a sweep's summary.csv rows: which columns (a
compact default, ``--columns`` or ``--all``) and in which order the rows go (``--sort``).

Pure functions over the rows (no I/O, no printing); :func:`mmctl.api.sweep_rows` reads them.
"""

from __future__ import annotations

from collections.abc import Sequence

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


def sort_rows(rows: Sequence[dict], column: str) -> list[dict]:
    """The rows sorted by one column: numbers by value first, then the other cells as text.

    Parameters
    ----------
    rows : sequence of dict
        summary.csv rows (cells as text).
    column : str
        A column every row has.

    Returns
    -------
    list of dict
        The rows, sorted (stably).
    """

    def key(r: dict) -> tuple:
        try:
            return (0, float(r[column]), "")
        except ValueError:
            return (1, 0.0, r[column])

    return sorted(rows, key=key)


def changed_columns(rows: Sequence[dict], columns: Sequence[str],
                    keep: Sequence[str] = ("name",)) -> list[str]:
    """The ``columns`` whose cells differ between rows (``--only-changed``), and ``keep``.

    Parameters
    ----------
    rows : sequence of dict
        summary.csv rows.
    columns : sequence of str
        The columns to filter, in order.
    keep : sequence of str
        Columns kept whatever their cells.

    Returns
    -------
    list of str
        The kept columns, in the order of ``columns``.
    """
    return [c for c in columns if c in keep or len({r[c] for r in rows}) > 1]
