"""A metric of a sweep's summary.csv against a swept key (``mmctl plot SWEEP --x --metric``),
every run drawn with its status marked."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmctl.plots._common import colors, log_y, subplots
from mmctl.status import classify as status_class

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

# how metric_plot marks a run of each status class (mmctl.status.classify)
STATUS_MARKERS = {"ok": ("o", True), "degraded": ("D", False), "diverged": ("X", True),
                  "failed": ("v", False), "not_run": ("v", False)}


def metric_plot(rows: list[dict], x: str, metric: str, hue: str | None = None,
                ok_only: bool = False) -> Figure:
    """A metric of summary.csv against a swept key, one line per value of ``hue``.

    Every run is drawn, the runs that are not ``ok`` too (they show where a method breaks):
    the marker says the status (filled circle ``ok``, open diamond ``degraded``, cross
    ``diverged``, open triangle at the bottom edge ``failed`` / ``not run``), with a legend
    entry per status and its count; a run without a value of ``metric`` (a failed run, an
    empty cell) is drawn at the bottom edge with its status's marker. ``ok_only``: only the
    ``ok`` runs (the title counts the others).

    Parameters
    ----------
    rows : list of dict
        summary.csv's rows (strings, as read; an empty or non-numeric cell has no value).
    x : str
        The swept key on the x axis (numeric, or categories in sorted order).
    metric : str
        The column on the y axis (log scale when positive and spanning more than 100 times).
    hue : str, optional
        A column whose values get a line each.
    ok_only : bool
        Draw only the ``ok`` runs.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (nothing saved).
    """
    from matplotlib.lines import Line2D  # lazy: matplotlib on the first figure (_common)

    def num(v: str | None) -> float:
        try:
            return float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return float("nan")

    shown = [r for r in rows if not ok_only or r.get("status") == "ok"]
    groups: dict[str, list[dict]] = {}
    for r in shown:
        groups.setdefault(r.get(hue, "") if hue else "", []).append(r)
    fig, ax = subplots(figsize=(7, 4))
    numeric_x = all(np.isfinite(num(r[x])) for r in shown)
    cats = sorted({r[x] for r in shown}, key=lambda v: (num(v), v)) if not numeric_x else None
    palette = colors()
    counts: dict[str, int] = {}
    missing: dict[str, int] = {}
    for k, (label, rs) in enumerate(sorted(groups.items())):
        c = palette[k % len(palette)]
        rs = sorted(rs, key=lambda r: (num(r[x]), r[x]))
        xs = np.array([num(r[x]) for r in rs] if numeric_x else [cats.index(r[x]) for r in rs],
                      dtype=float)
        ys = np.array([num(r.get(metric)) for r in rs])
        classes = [status_class(r.get("status", "")) for r in rs]
        has = np.isfinite(ys)
        ax.plot(xs[has], ys[has], "-", color=c, lw=1.2, label=f"{hue} = {label}" if hue else None)
        for cls, (marker, filled) in STATUS_MARKERS.items():
            sel = np.array([cl == cls for cl in classes], dtype=bool)
            if not sel.any():
                continue
            counts[cls] = counts.get(cls, 0) + int(sel.sum())
            kw = dict(marker=marker, ls="none", ms=7 if cls != "ok" else 5, mew=1.4,
                      mec=c, mfc=c if filled else "none", zorder=3)
            ax.plot(xs[sel & has], ys[sel & has], **kw)
            if (sel & ~has).any():  # no value: on the bottom edge (x in data, y in axes)
                missing[cls] = missing.get(cls, 0) + int((sel & ~has).sum())
                ax.plot(xs[sel & ~has], np.full(int((sel & ~has).sum()), 0.02), clip_on=False,
                        transform=ax.get_xaxis_transform(), **kw)
    if cats is not None:
        ax.set_xticks(range(len(cats)), cats)
    ys = [v for r in shown if np.isfinite(v := num(r.get(metric)))]
    if ys and all(y > 0 for y in ys) and max(ys) / min(ys) > 100:
        log_y(ax)
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    hidden = len(rows) - len(shown)
    ax.set_title(f"{metric} against {x}" + (f" ({hidden} runs not ok, not shown)" if hidden else ""))
    handles, labels = ax.get_legend_handles_labels()
    if set(counts) - {"ok"}:  # a legend entry per status (markers in the neutral colour)
        for cls, (marker, filled) in STATUS_MARKERS.items():
            if cls not in counts:
                continue
            n = counts[cls]
            handles.append(Line2D([], [], marker=marker, ls="none", ms=7, mew=1.4, color="0.25",
                                  mfc="0.25" if filled else "none"))
            k = missing.get(cls, 0)
            note = "" if not k else "; no value: on the bottom edge" if k == n else \
                f"; {k} without a value: on the bottom edge"
            labels.append(f"{cls.replace('_', ' ')} ({n}{note})")
    if handles:
        ax.legend(handles, labels, fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig

