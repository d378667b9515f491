"""Statistics of an ensemble: the rows of a sweep's summary.csv grouped by the swept keys other
than ``seed`` (``mmctl summarize SWEEP --stats``).

Per group and metric (a metric column of summary.csv):

* ``count``: the runs of the group that have results (status ``ok``, ``degraded`` or
  ``diverged``) and a number in that cell (an empty cell, a non-finite value or a metric that
  does not apply, such as ``sliding_mode_lost_at`` of a run that never lost it, is left out);
* ``mean``; ``std``, the sample standard deviation (``ddof = 1``; empty for a count below 2);
  ``min``, ``max``; ``q05``, ``q50``, ``q95``, the 5/50/95 % quantiles by numpy's default
  (``linear``) method: ``numpy.quantile(values, [0.05, 0.5, 0.95])``;
* ``runs`` (every run of the group) and the fractions of them ``frac_ok``, ``frac_degraded``,
  ``frac_diverged``, ``frac_failed`` (a failed run or an invalid config) and ``frac_not_run``
  (an interrupted sweep), which sum to 1: the statuses count every run.

Pure functions over the rows (no I/O, nothing of mmctl imported): :func:`mmctl.api.stats`
reads summary.csv and writes stats.csv and stats.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence, Set
from dataclasses import dataclass, field

import numpy as np

from mmctl.errors import ConfigError
from mmctl.status import STATUS_CLASSES, has_results
from mmctl.status import classify as status_class

SEED_KEY = "seed"  # the config key an ensemble (--seeds) sweeps
QUANTILES = (0.05, 0.5, 0.95)
STAT_COLUMNS = ("count", "mean", "std", "min", "q05", "q50", "q95", "max")
FIXED = ("run_id", "name", "dir")  # summary.csv's first columns; the swept keys follow them
SWEEP_KEY = "sweep"  # the column naming each run's sweep folder when several are merged


SWEPT_PREFIX = "swept:"  # the column of a swept key named as one of a table's own columns


def swept_column(key: str, taken: Set[str]) -> str:
    """The column of swept key ``key`` in a table whose own columns are ``taken``: the key
    itself, or ``swept:KEY`` when a column of that name is the table's own (a swept config
    key ``name`` must not take over summary.csv's run-name column)."""
    col = key
    while col in taken:
        col = SWEPT_PREFIX + col
    return col


def swept_keys(header: Sequence[str]) -> list[str]:
    """The swept-key columns of summary.csv: those between ``dir`` and ``status``."""
    cols = list(header)
    start = cols.index("dir") + 1 if "dir" in cols else 0
    stop = cols.index("status") if "status" in cols else len(cols)
    return [c for c in cols[start:stop] if c not in FIXED]


def metric_columns(header: Sequence[str]) -> list[str]:
    """The metric columns of summary.csv: those after ``status``, but ``warnings`` and
    ``why`` (text)."""
    cols = list(header)
    start = cols.index("status") + 1 if "status" in cols else len(cols)
    return [c for c in cols[start:] if c not in ("warnings", "why")]


def default_by(keys: Sequence[str]) -> list[str]:
    """The grouping keys of an ensemble: every swept key but ``seed`` (and but ``sweep``, the
    folder of merged sweeps: :func:`merge_rows`)."""
    return [k for k in keys if k not in (SEED_KEY, SWEEP_KEY)]


def merge_rows(tables: Sequence[tuple[str, Sequence[dict]]]) -> list[dict]:
    """The rows of several summary.csv tables (``(label, rows)`` per sweep folder) as one
    table: a column ``sweep`` (the label) after ``dir``, so that it is a swept key
    (``--by sweep``), then the union of the swept keys, ``status`` and the union of the other
    columns, each in order of first appearance; a cell a table lacks is empty."""
    heads = [list(rows[0]) if rows else [] for _, rows in tables]
    swept = list(dict.fromkeys(k for h in heads for k in swept_keys(h) if k != SWEEP_KEY))
    rest = list(dict.fromkeys(k for h in heads for k in h[h.index("status") + 1 if "status" in h
                                                          else len(h):]))
    cols = [*FIXED, SWEEP_KEY, *swept, "status", *rest]
    out = []
    for label, rows in tables:
        for r in rows:
            out.append({c: (label if c == SWEEP_KEY else str(r.get(c, ""))) for c in cols})
    return out


def check_by(by: Sequence[str] | str | None, keys: Sequence[str], option: str = "--by") -> list[str]:
    """``by`` (a list of keys, or their comma-separated text) checked against the swept
    ``keys``; None gives :func:`default_by`.

    Raises
    ------
    ConfigError
        On ``option`` for a key that is not a swept key of the sweep.
    """
    if by is None:
        return default_by(keys)
    items = [t.strip() for t in by.split(",")] if isinstance(by, str) else [str(t) for t in by]
    items = [t for t in items if t]
    for k in items:
        if k not in keys:
            swept = ", ".join(keys) or "none"
            raise ConfigError(option, f"swept keys of the sweep (swept: {swept})", k)
    return list(dict.fromkeys(items))


@dataclass
class Group:
    """The runs of an ensemble that share the values of the grouping keys.

    Attributes
    ----------
    label
        ``key=value,...`` of the grouping keys (``all runs`` when there are none).
    values
        key -> value, as written in summary.csv.
    rows
        The summary.csv rows of the group, in the order of summary.csv.
    """

    label: str
    values: dict[str, str]
    rows: list[dict] = field(default_factory=list)


def group_rows(rows: Sequence[dict], by: Sequence[str]) -> list[Group]:
    """The rows grouped by the values of the keys ``by``, groups in order of first appearance."""
    groups: dict[tuple, Group] = {}
    for r in rows:
        vals = tuple(r.get(k, "") for k in by)
        if vals not in groups:
            label = ",".join(f"{k}={v}" for k, v in zip(by, vals, strict=True)) or "all runs"
            groups[vals] = Group(label, dict(zip(by, vals, strict=True)))
        groups[vals].rows.append(r)
    return list(groups.values())


def _number(cell: object) -> float | None:
    try:
        v = float(cell)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def describe(values: Sequence[float]) -> dict[str, float]:
    """count, mean, std (ddof = 1), min, q05, q50, q95 (numpy's linear quantiles), max of the
    numbers ``values`` (NaN where undefined: an empty set, std of one value)."""
    a = np.asarray(values, dtype=float)
    nan = float("nan")
    if a.size == 0:
        return {"count": 0, **dict.fromkeys(STAT_COLUMNS[1:], nan)}
    q = np.quantile(a, QUANTILES)
    return {"count": int(a.size), "mean": float(a.mean()),
            "std": float(a.std(ddof=1)) if a.size > 1 else nan, "min": float(a.min()),
            "q05": float(q[0]), "q50": float(q[1]), "q95": float(q[2]), "max": float(a.max())}


def status_fractions(rows: Sequence[dict]) -> dict[str, float]:
    """``runs`` and the fraction of them in each status class (:data:`STATUS_CLASSES`)."""
    classes = [status_class(r.get("status", "")) for r in rows]
    n = len(classes)
    out: dict[str, float] = {"runs": n}
    for c in STATUS_CLASSES:
        out[f"frac_{c}"] = classes.count(c) / n if n else float("nan")
    return out


def ensemble_stats(rows: Sequence[dict], by: Sequence[str] | str | None = None,
                   metrics: Sequence[str] | None = None) -> list[dict]:
    """The statistics table of stats.csv: one row per group and metric.

    Parameters
    ----------
    rows
        summary.csv's rows (mappings column -> cell text, as :func:`mmctl.study.table.load_rows`
        reads them).
    by
        The grouping keys (default: every swept key but ``seed``); each must be a swept key.
    metrics
        The metric columns (default: every metric column of summary.csv).

    Returns
    -------
    list of dict
        ``group`` (the group's label), one column per grouping key (``swept:KEY`` for a key
        named as a column of this table), ``metric``, ``runs``, the
        status fractions and :data:`STAT_COLUMNS`, in the order of the groups (first
        appearance in summary.csv) and of the metrics.
    """
    header = list(rows[0]) if rows else []
    keys = check_by(by, swept_keys(header))
    metrics = metric_columns(header) if metrics is None else list(metrics)
    own = {"group", "metric", "runs", *(f"frac_{c}" for c in STATUS_CLASSES), *STAT_COLUMNS}
    cols = {k: swept_column(k, own) for k in keys}  # a key named "count" is no statistic
    out = []
    for g in group_rows(rows, keys):
        fractions = status_fractions(g.rows)
        done = [r for r in g.rows if has_results(r.get("status", ""))]
        values_of = {cols[k]: v for k, v in g.values.items()}
        for m in metrics:
            values = [v for r in done if (v := _number(r.get(m))) is not None]
            out.append({"group": g.label, **values_of, "metric": m, **fractions,
                        **describe(values)})
    return out


def _fmt(v: object) -> str:
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(v) else f"{float(v):.4g}"
    return str(v)


def stats_markdown(stats: Sequence[dict], title: str = "Ensemble statistics") -> str:
    """stats.md: per group a line of status fractions and a table of the metric statistics."""
    lines = [f"# {title}", "",
             "Per group (the runs that share every swept key but `seed`): the statuses of all "
             "runs, and the statistics of each metric over the runs with results (ok, degraded, "
             "diverged) that have a number for it (`count`). std: sample standard deviation "
             "(ddof = 1); 5 %, median, 95 %: numpy's default (linear) quantiles.", ""]
    groups: dict[str, list[dict]] = {}
    for r in stats:
        groups.setdefault(r["group"], []).append(r)
    for label, rs in groups.items():
        f = rs[0]
        lines.append(f"## {label}")
        lines.append("")
        parts = ", ".join(f"{c.replace('_', ' ')} {100 * f[f'frac_{c}']:.1f} %" for c in STATUS_CLASSES)
        lines.append(f"{f['runs']} runs: {parts}")
        lines.append("")
        lines.append("| metric | count | mean | std | min | 5 % | median | 95 % | max |")
        lines.append("|---|" + "---:|" * 8)
        for r in rs:
            lines.append("| " + " | ".join([r["metric"], *(_fmt(r[c]) for c in STAT_COLUMNS)]) + " |")
        lines.append("")
    return "\n".join(lines)
