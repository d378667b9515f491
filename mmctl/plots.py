"""Figures in the style of the paper's Fig. 1-4, drawn from a :class:`~mmctl.trace.Trace`.

Every figure function returns a matplotlib Figure and writes nothing. The module does not
choose a backend (a notebook keeps its own); the CLI and sweep workers use Agg."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from mmctl.trace import Trace

if TYPE_CHECKING:  # pragma: no cover
    from mmctl.study.ensemble import Ensemble

FIGURES = (1, 2, 3, 4, 5)  # 5: levels and flows, only for the nonlinear plant
DPI = 130  # of the saved figures
WIDTH = 8.0  # inches: every figure of a run is this wide
# columns of the min/max envelope: one per pixel of the saved figure's width (an axes is
# narrower, so a column is at most one pixel); a signal with at most RAW_ROWS samples is
# drawn as it is
COLUMNS = int(WIDTH * DPI)
RAW_ROWS = 4 * COLUMNS


class Envelope:
    """Per-pixel min/max envelope of sampled signals, built block by block in O(columns).

    The time span [t0, t1] is cut into ``columns`` equal columns; for each column and each
    component it keeps the min, the max, the first and the last value and the times of the
    first and last sample. :meth:`points` draws a line through (first time, min or max) and
    (last time, max or min) of every column (min first when the signal rises across the
    column): at the figure's resolution this is the signal itself, a chattering one
    included, with at most 2 points per column."""

    def __init__(self, t0: float, t1: float, width: int, columns: int = COLUMNS) -> None:
        self.t0, self.columns = float(t0), int(columns)
        self.scale = self.columns / (t1 - t0) if t1 > t0 else 0.0
        C = self.columns
        self.count = np.zeros(C, dtype=np.int64)
        self.t_first, self.t_last = np.full(C, np.nan), np.full(C, np.nan)
        self.y_first, self.y_last = np.full((C, width), np.nan), np.full((C, width), np.nan)
        self.lo, self.hi = np.full((C, width), np.inf), np.full((C, width), -np.inf)

    def add(self, t: np.ndarray, y: np.ndarray) -> None:
        """Add a block of samples (times increasing, after those already added)."""
        if not len(t):
            return
        y = np.asarray(y, dtype=float).reshape(len(t), -1)
        col = np.clip(((t - self.t0) * self.scale).astype(np.int64), 0, self.columns - 1)
        starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
        ends = np.r_[starts[1:], len(t)] - 1
        cols = col[starts]
        new = self.count[cols] == 0
        self.t_first[cols[new]] = t[starts[new]]
        self.y_first[cols[new]] = y[starts[new]]
        self.t_last[cols] = t[ends]
        self.y_last[cols] = y[ends]
        self.lo[cols] = np.minimum(self.lo[cols], np.minimum.reduceat(y, starts, axis=0))
        self.hi[cols] = np.maximum(self.hi[cols], np.maximum.reduceat(y, starts, axis=0))
        self.count[cols] += ends - starts + 1

    def points(self) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(x, y, (lo, hi)): x of 2 points per filled column, y of shape (len(x), width) the
        line through them, lo and hi the column's min and max at both points (the band that
        a chattering signal fills)."""
        used = self.count > 0
        rising = self.y_first[used] <= self.y_last[used]
        lo, hi = self.lo[used], self.hi[used]
        a, b = np.where(rising, lo, hi), np.where(rising, hi, lo)
        x = np.column_stack([self.t_first[used], self.t_last[used]]).ravel()
        y = np.stack([a, b], axis=1).reshape(len(x), lo.shape[1])
        return x, y, (np.repeat(lo, 2, axis=0), np.repeat(hi, 2, axis=0))


def _series(trace: Trace, signals: dict, keys: tuple[str, ...]) -> tuple[bool, dict]:
    """name -> (t, y 2-D) of each signal, ``signals`` mapping a name to a function of a block
    of the fine-step ``keys`` (a dict, from :meth:`Trace.chunks`). A short trace gives its
    samples (raw = True), a long one the envelopes (raw = False), read block by block."""
    span = trace.time_span()
    if trace.rows <= RAW_ROWS or span is None:
        blocks = list(trace.chunks("t", *keys)) or [
            {k: np.zeros((0, *trace.shape(k)[1:])) for k in ("t", *keys)}]
        out = {}
        for name, fn in signals.items():
            ys = [np.asarray(fn(b), dtype=float) for b in blocks]
            y = np.concatenate([v.reshape(len(v), -1) for v in ys])
            out[name] = (np.concatenate([b["t"] for b in blocks]), y, None)
        return True, out
    envs: dict[str, Envelope] = {}
    for b in trace.chunks("t", *keys):
        for name, fn in signals.items():
            y = np.asarray(fn(b), dtype=float)
            y = y.reshape(len(y), -1)
            if name not in envs:
                envs[name] = Envelope(*span, y.shape[1])
            envs[name].add(b["t"], y)
    return False, {name: env.points() for name, env in envs.items()}


def _rows_series(t: np.ndarray, y: np.ndarray) -> tuple:
    """An in-memory series (mpc rows): (t, y, None) when short, else its envelope."""
    y = np.asarray(y, dtype=float).reshape(len(t), -1)
    if len(t) <= RAW_ROWS:
        return t, y, None
    env = Envelope(t[0], t[-1], y.shape[1])
    env.add(t, y)
    return env.points()


def _line(ax, series: tuple, i: int, *args, step: bool = False, **kw):
    """Component ``i`` of a series: its samples as a line (a step, post, with ``step``), or
    its envelope: the line through the min/max pairs and the band between them filled in the
    line's colour (what a chattering signal fills when every sample is drawn)."""
    t, y, band = series
    if band is None:
        if step:
            return ax.step(t, y[:, i], *args, where="post", **kw)
        return ax.plot(t, y[:, i], *args, **kw)
    lines = ax.plot(t, y[:, i], *args, **kw)
    ax.fill_between(t, band[0][:, i], band[1][:, i], color=lines[0].get_color(),
                    alpha=kw.get("alpha", 1.0), lw=0, zorder=lines[0].get_zorder())
    return lines


# Labels are plain Unicode (subscripts, superscripts, Greek) rather than mathtext: parsing the
# 30 mathtext strings of a run's figures (and building the parser) cost about 0.3 s per run.
_SUBSCRIPT = str.maketrans("0123456789aehklmnopstx", "₀₁₂₃₄₅₆₇₈₉ₐₑₕₖₗₘₙₒₚₛₜₓ")
_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")


def sub(base: str, index: object) -> str:
    """``base`` with ``index`` as a subscript (digits and a few letters; ``,`` stays)."""
    return base + str(index).translate(_SUBSCRIPT)


def _pow10(value: float, pos: int | None = None) -> str:
    """Tick label of a log axis: 10 with a superscript exponent at the powers of ten."""
    if value <= 0 or not np.isfinite(value):
        return ""
    e = np.log10(value)
    if abs(e - round(e)) > 1e-9:
        return f"{value:g}"
    return "10" + str(round(e)).translate(_SUPERSCRIPT)


def _log_y(ax, **kw) -> None:
    """Log scale on y with :func:`_pow10` tick labels (no mathtext)."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log", **kw)
    ax.yaxis.set_major_formatter(FuncFormatter(_pow10))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _subplots(*args, figsize: tuple[float, float], **kw):
    """A Figure and its axes. Outside IPython the Figure is not registered with pyplot: no
    pyplot import (about 0.2 s) on the way to a saved file, nothing to close. In IPython and
    Jupyter it is pyplot's, so that a notebook shows it at the end of the cell as usual."""
    if "IPython" in sys.modules:
        import matplotlib.pyplot as plt

        return plt.subplots(*args, figsize=figsize, **kw)
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


def _release(fig: Figure) -> None:
    """Forget a saved figure (pyplot's, in IPython: else it would be shown and kept)."""
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close(fig)


def _savefig(fig: Figure, p: Path, fmt: str) -> None:
    # fast zlib level for PNG: a quarter of the encoding time, files about 1.5 times larger
    fig.savefig(p, dpi=DPI, **({"pil_kwargs": {"compress_level": 1}} if fmt == "png" else {}))


def _layout(fig: Figure, left: float = 0.9, right: float = 0.2, top: float = 0.35,
            bottom: float = 0.5, gap: float = 0.25) -> None:
    """Fixed margins and gaps between stacked panels in inches (instead of tight_layout,
    which costs a draw per figure): room for tick labels of up to 6 characters, the y label,
    the title and the x label."""
    w, h = fig.get_size_inches()
    k = len([ax for ax in fig.axes if ax.get_subplotspec() is not None])
    axh = max((h - top - bottom - (k - 1) * gap) / max(k, 1), 0.1)
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h,
                        bottom=bottom / h, hspace=gap / axh)


def _bounds(trace: Trace, key: str) -> np.ndarray | None:
    b = trace.attrs.get(key)
    return None if b is None else np.asarray(b, dtype=float)


def _disturbance_exprs(trace: Trace) -> list[str]:
    """The configured phi(t) expressions, for the zoom of fig1; none when phi is not a function
    of t alone (it uses the state, or noise is added: only the recorded phi says what ran)."""
    import yaml

    from mmctl.core.disturbance import parse_expression
    from mmctl.errors import ExpressionError

    try:
        cfg = yaml.safe_load(trace.attrs.get("config", "")) or {}
        dist = cfg.get("disturbance") or {}
        exprs = list(dist.get("expr") or [])
        if dist.get("noise") or any(parse_expression(e, trace.shape("x")[1]).uses_state
                                    for e in exprs):
            return []
        return exprs
    except (yaml.YAMLError, ExpressionError, AttributeError, IndexError):
        return []


def _alpha_rows(block: dict) -> np.ndarray:
    return block["alpha"].astype(int) - 1


def fig1(trace: Trace) -> Figure:
    """State x(t) with the active model's state box (dashed red) and the disturbance phi(t)."""
    n = trace.shape("x")[1]
    lo, hi = _bounds(trace, "x_lower"), _bounds(trace, "x_upper")
    panels = n if n <= 6 else 1
    signals = {"x": lambda b: b["x"], "phi": lambda b: b["phi"]}
    if panels > 1 and lo is not None and hi is not None:
        signals["lo"] = lambda b: lo[_alpha_rows(b)]
        signals["hi"] = lambda b: hi[_alpha_rows(b)]
    _, ser = _series(trace, signals, ("x", "phi", "alpha"))
    fig, axes = _subplots(panels + 1, 1, figsize=(WIDTH, 1.6 * (panels + 1) + 0.6), sharex=True)
    for i in range(n):
        ax = axes[i if panels > 1 else 0]
        _line(ax, ser["x"], i, lw=1.2, label=sub("x", i + 1))
        if "lo" in ser:
            for name in ("lo", "hi"):
                tb, b, _ = ser[name]  # piecewise constant: the line through min/max pairs
                if np.all(np.isfinite(b[:, i])):
                    ax.plot(tb, b[:, i], "r--", lw=0.9)
        if panels > 1:
            ax.set_ylabel(sub("x", i + 1))
    if panels == 1:
        axes[0].legend(ncol=4, fontsize="small")
    axes[0].set_title("Fig. 1: state (dashed red: constraints of the active model)", y=1.0)
    ax = axes[-1]
    phi = ser["phi"][1]
    for j in range(phi.shape[1]):
        _line(ax, ser["phi"], j, lw=0.6, label=sub("φ", f"m,{j + 1}"))
    ax.set_ylabel(sub("φ", "m"))
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper left", fontsize="small")
    exprs = _disturbance_exprs(trace)
    span = trace.time_span()
    if exprs and span and span[1] - span[0] > 40.0:
        # the recorded phi is sampled every record_every fine steps and aliases a fast
        # disturbance; the zoom evaluates the configured expressions on a fine grid instead
        from mmctl.core.disturbance import Disturbance

        # (in axes of its own below the panels: an inset would hide part of the record)
        tf = np.linspace(span[0], span[0] + 2.0, 2001)
        phf = Disturbance(exprs, phi.shape[1])(tf)
        w, h = fig.get_size_inches()
        zoom, room = 1.1, 0.95  # inches: the zoom's axes, the room above them (the phi
        # panel's tick labels and x label, the zoom's title)
        fig.set_size_inches(w, h + zoom + room)
        _layout(fig, bottom=0.5 + zoom + room)
        H = h + zoom + room
        ins = fig.add_axes((0.9 / w, 0.5 / H, 1 - 1.1 / w, zoom / H))
        for j in range(phf.shape[1]):
            ins.plot(tf, phf[:, j], lw=0.8)
        ins.set_title("φₘ over the first 2 s, from the config (the record above is sampled every "
                      "record_every fine steps)", fontsize="small", y=1.0)
        ins.set_ylabel(sub("φ", "m"))
        ins.set_xlabel("t [s]")
        return fig
    _layout(fig)
    return fig


def fig2(trace: Trace) -> Figure:
    """MPC input u0(t) with its box U0 (dashed red) and the sliding variable s(t)."""
    m = trace.shape("u0")[1]
    lo = np.asarray(trace.mpc_attrs.get("u0_lower", np.full(m, np.nan)), dtype=float)
    hi = np.asarray(trace.mpc_attrs.get("u0_upper", np.full(m, np.nan)), dtype=float)
    _, ser = _series(trace, {"u0": lambda b: b["u0"], "s": lambda b: b["s"]}, ("u0", "s"))
    fig, axes = _subplots(m + 1, 1, figsize=(WIDTH, 1.8 * (m + 1) + 0.6), sharex=True)
    for j in range(m):
        ax = axes[j]
        _line(ax, ser["u0"], j, step=True, lw=1.2)
        for b in (lo[j], hi[j]):
            if np.isfinite(b):
                ax.axhline(b, color="r", ls="--", lw=0.9)
        ax.set_ylabel(sub("u", f"0,{j + 1}"))
    axes[0].set_title("Fig. 2: MPC input (dashed red: U₀) and sliding variable", y=1.0)
    ax = axes[-1]
    for j in range(ser["s"][1].shape[1]):
        _line(ax, ser["s"], j, lw=0.6, label=sub("s", j + 1))
    # s is of the order of the fine step: ticks as mantissas and a 1e-k offset above the axis
    # (labels such as -0.00025 do not fit the left margin and clip the axis label)
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    ax.set_ylabel("s")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize="small")
    _layout(fig)
    return fig


def fig3(trace: Trace) -> Figure:
    """Cost J(t_k) of the applied plan (mu°-weighted) and each model's cost."""
    tk, J, Jm = trace.mpc["t"], trace.mpc["J"], trace.mpc["J_models"]
    fig, ax = _subplots(figsize=(WIDTH, 3.4))
    series = _rows_series(tk, Jm)
    for a in range(series[1].shape[1]):
        _line(ax, series, a, step=True, lw=0.8, alpha=0.6, label=sub("J", a + 1))
    _line(ax, _rows_series(tk, J), 0, step=True, color="k", lw=1.6, label="J(μ°)")
    if np.all(J > 0):
        _log_y(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J")
    ax.set_title("Fig. 3: min-max cost", y=1.0)
    ax.legend(fontsize="small", ncol=3)
    _layout(fig)
    return fig


def fig4(trace: Trace) -> Figure:
    """Optimal weights mu°(t_k) and the active model alpha(t)."""
    tk, mu = trace.mpc["t"], trace.mpc["mu"]
    N = mu.shape[1]
    fig, (ax1, ax2) = _subplots(2, 1, figsize=(WIDTH, 4.6), sharex=True)
    series = _rows_series(tk, mu)
    for a in range(N):
        _line(ax1, series, a, step=True, lw=1.2, label=sub("μ", a + 1))
    ax1.set_ylim(-0.05, 1.05)
    ax1.set_ylabel("μ°")
    ax1.legend(fontsize="small", ncol=min(N, 8))
    ax1.set_title("Fig. 4: optimal parameter μ and active model α", y=1.0)
    _, ser = _series(trace, {"alpha": lambda b: b["alpha"]}, ("alpha",))
    _line(ax2, ser["alpha"], 0, step=True, color="k", lw=1.2)
    ax2.set_yticks(range(1, N + 1))
    ax2.set_ylim(0.5, N + 0.5)
    ax2.set_ylabel("α")
    ax2.set_xlabel("t [s]")
    _layout(fig)
    return fig


def fig5(trace: Trace) -> Figure:
    """Nonlinear plant: levels h(t) (dotted: reference levels) and saturated pump flows q(t)
    (dashed red: the pump limits), in physical units."""
    unit = trace.plant_attrs.get("flow_unit", "")
    href = trace.plant_attrs.get("h_ref")
    qmax = trace.plant_attrs.get("q_max")
    _, ser = _series(trace, {"h": lambda b: b["h"], "q": lambda b: b["q"]}, ("h", "q"))
    fig, (ax1, ax2) = _subplots(2, 1, figsize=(WIDTH, 5.2), sharex=True)
    for i in range(ser["h"][1].shape[1]):
        (line,) = _line(ax1, ser["h"], i, lw=1.2, label=sub("h", i + 1))
        if href is not None:
            ax1.axhline(float(np.asarray(href)[i]), color=line.get_color(), ls=":", lw=0.9)
    ax1.set_ylabel("level [m]")
    ax1.legend(fontsize="small", ncol=4)
    ax1.set_title("Fig. 5: nonlinear plant, levels (dotted: reference) and pump flows", y=1.0)
    nq = ser["q"][1].shape[1]
    for j in range(nq):
        _line(ax2, ser["q"], j, lw=0.6, label=sub("q", 'ab'[j] if nq == 2 else j + 1))
    if qmax is not None:
        for b in np.asarray(qmax, dtype=float):
            ax2.axhline(b, color="r", ls="--", lw=0.9)
    ax2.axhline(0.0, color="r", ls="--", lw=0.9)
    ax2.set_ylabel(f"flow [{unit}]")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize="small", ncol=2)
    _layout(fig)
    return fig


_DRAW = {1: fig1, 2: fig2, 3: fig3, 4: fig4, 5: fig5}


def save_figures(trace: Trace, out: str | Path, figures=FIGURES, formats=("png",)) -> list[Path]:
    """Draw the requested figures and save them as ``out/fig{k}.{fmt}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k in figures:
        if k == 5 and not trace.nonlinear:
            continue
        fig = _DRAW[k](trace)
        for fmt in formats:
            p = out / f"fig{k}.{fmt}"
            _savefig(fig, p, fmt)
            written.append(p)
        _release(fig)
    return written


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
    ``ok`` runs (the title counts the others)."""
    from matplotlib.lines import Line2D

    from mmctl.status import classify as status_class

    def num(v: str | None) -> float:
        try:
            return float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return float("nan")

    shown = [r for r in rows if not ok_only or r.get("status") == "ok"]
    groups: dict[str, list[dict]] = {}
    for r in shown:
        groups.setdefault(r.get(hue, "") if hue else "", []).append(r)
    fig, ax = _subplots(figsize=(7, 4))
    numeric_x = all(np.isfinite(num(r[x])) for r in shown)
    cats = sorted({r[x] for r in shown}, key=lambda v: (num(v), v)) if not numeric_x else None
    from matplotlib import rcParams

    colors = rcParams["axes.prop_cycle"].by_key()["color"]
    counts: dict[str, int] = {}
    missing: dict[str, int] = {}
    for k, (label, rs) in enumerate(sorted(groups.items())):
        c = colors[k % len(colors)]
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
        _log_y(ax)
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


def _same_box(a: tuple, b: tuple) -> bool:
    """Whether two (lower, upper) boxes are the same (None, NaN and values compared as such)."""
    for x, y in zip(a, b, strict=True):
        if (x is None) != (y is None):
            return False
        if x is not None and not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
            return False
    return True


def ensemble_plot(ens: Ensemble) -> Figure:
    """The bands of an ensemble (:func:`mmctl.study.ensemble.read_ensemble`): per group the median
    (line) and the 5-95 % band over the runs (filled) of ||x(t)|| (log scale), of each u0
    component (dashed: each group's own U0, one red line when they are all the same) and
    of max_i |s_i(t)| (log scale), on the common grid."""
    m = ens.m
    panels = m + 2
    fig, axes = _subplots(panels, 1, figsize=(WIDTH, 1.6 * panels + 0.9), sharex=True)
    t = ens.t
    from matplotlib import rcParams

    colors = rcParams["axes.prop_cycle"].by_key()["color"]
    xu = f" [{ens.state_unit}]" if ens.state_unit and " " not in ens.state_unit else ""
    uu = f" [{ens.input_unit}]" if ens.input_unit and " " not in ens.input_unit else ""
    for k, g in enumerate(ens.groups):
        c = colors[k % len(colors)]
        label = f"{g.label} ({g.runs} run{'s' * (g.runs != 1)})"
        series = [(axes[0], g.norm_x, None), *((axes[1 + j], g.u0[:, :, j], "post") for j in range(m)),
                  (axes[-1], g.s, None)]
        for i, (ax, q, step) in enumerate(series):
            ax.fill_between(t, q[0], q[2], color=c, alpha=0.22, lw=0, step=step)
            ax.plot(t, q[1], color=c, lw=1.3, drawstyle="steps-post" if step else "default",
                    label=label if i == 0 else None)
    for ax, key in ((axes[0], "norm_x"), (axes[-1], "s")):
        # log scale when the positive values span more than two decades (a zero, such as
        # s(0) = 0, is left out of a log axis)
        data = np.concatenate([np.ravel(getattr(g, key)) for g in ens.groups])
        data = data[np.isfinite(data) & (data > 0)]
        if data.size and data.max() > 100 * data.min():
            _log_y(ax, nonpositive="mask")
    # each group's own U0 (with the ISM off, U0 is U): one red line when every group has the
    # same box, else a line in each group's colour
    boxes = [(g.u0_lower, g.u0_upper) for g in ens.groups]
    same = all(_same_box(b, boxes[0]) for b in boxes)
    for j in range(m):
        for k, (lower, upper) in enumerate(boxes[:1] if same else boxes):
            for b in (lower, upper):
                if b is not None and j < len(b) and np.isfinite(b[j]):
                    axes[1 + j].axhline(b[j], color="r" if same else colors[k % len(colors)],
                                        ls="--", lw=0.9 if same else 1.1)
        axes[1 + j].set_ylabel(sub("u", f"0,{j + 1}") + uu)
    axes[0].set_ylabel(f"‖x‖{xu}")
    axes[-1].set_ylabel("maxᵢ |sᵢ|")
    axes[-1].set_xlabel("t [s]")
    runs = ens.runs
    for ax in axes:
        ax.grid(alpha=0.25, lw=0.5)
    # the legend above the panels (group labels can be long): its rows widen the top margin
    labels = [f"{g.label} ({g.runs} run{'s' * (g.runs != 1)})" for g in ens.groups]
    longest = max(map(len, labels), default=0)
    ncol = 3 if longest <= 28 else 2 if longest <= 45 else 1
    ncol = max(min(ncol, len(labels)), 1)
    legend_rows = -(-len(labels) // ncol)
    w, h = fig.get_size_inches()
    top = 0.45 + 0.2 * legend_rows
    fig.set_size_inches(w, h + 0.2 * legend_rows)
    _layout(fig, top=top)
    h = fig.get_size_inches()[1]
    box = "dashed red: U₀" if same else "dashed: each group's U₀"
    fig.suptitle(f"Ensemble of {runs} run{'s' * (runs != 1)}: median (line) and 5-95 % band over "
                 f"the runs ({box})", y=1 - 0.08 / h, va="top", fontsize="large")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="upper center", ncol=ncol,
               fontsize="small", frameon=False, bbox_to_anchor=(0.5, 1 - 0.36 / h))
    return fig


_SIGNAL_LABELS = {
    "x": ("x", "", "state x (deviation)"),
    "u0": ("u", "0,", "MPC input u₀"),
    "u": ("u", "", "total input u = u₀ + u₁ (MPC plus ISM term; recorded steps)"),
    "s": ("s", "", "sliding variable s"),
    "h": ("h", "", "levels h [m]"),
    "q": ("q", "", "pump flows q"),
}


def _overlay_axes(axes, traces: list[Trace], labels: list[str], key: str) -> None:
    """Draw signal ``key`` of every trace, one component per axis."""
    sym, prefix, _ = _SIGNAL_LABELS[key]
    peaks: list[list[float]] = [[] for _ in axes]
    for tr, label in zip(traces, labels, strict=True):
        if key not in tr.data:
            continue
        y = tr[key]
        for i in range(min(len(axes), y.shape[1])):
            if key == "u0":
                axes[i].step(tr["t"], y[:, i], where="post", lw=1.1, label=label)
            else:
                axes[i].plot(tr["t"], y[:, i], lw=0.6 if key in ("u", "s") else 1.1, label=label)
            finite = np.abs(y[:, i][np.isfinite(y[:, i])])
            peaks[i].append(float(finite.max()) if finite.size else float("nan"))
    for i, ax in enumerate(axes):
        # component i of the total input u = u0 + u1 (u1: the ISM term, not a component)
        ax.set_ylabel(sub("u", f"0,{i + 1}") + " + " + sub("u", f"1,{i + 1}") if key == "u"
                      else sub(sym, f"{prefix}{i + 1}"))
        _robust_y(ax, peaks[i])


def robust_linthresh(peaks: list[float], ratio: float = 100.0) -> float | None:
    """The linear range of a symlog axis for runs whose peaks |y| are ``peaks``, or None when
    a linear axis shows them all: the peaks sorted, the largest gap between two consecutive
    ones above ``ratio`` (a diverging run beside bounded ones) gives the peak below it."""
    p = np.sort([v for v in peaks if np.isfinite(v) and v > 0])
    if len(p) < 2:
        return None
    gaps = p[1:] / p[:-1]
    k = int(np.argmax(gaps))
    return float(p[k]) if gaps[k] > ratio else None


def _symlog_label(value: float, pos: int | None = None) -> str:
    if value == 0:
        return "0"
    text = _pow10(abs(value))
    return ("−" + text if value < 0 else text) if text else ""


def _robust_y(ax, peaks: list[float]) -> None:
    """A symlog y axis, linear within the bounded runs' range, when one run's peak is more
    than 100 times the others' (:func:`robust_linthresh`): a diverging run would otherwise
    flatten the rest to a line at 0."""
    lin = robust_linthresh(peaks)
    if lin is None:
        return
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("symlog", linthresh=lin, linscale=1.0)
    ax.yaxis.set_major_formatter(FuncFormatter(_symlog_label))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.text(0.995, 0.03, f"symlog: linear within ±{lin:.3g}", transform=ax.transAxes,
            ha="right", va="bottom", fontsize="x-small", color="0.35",
            bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 1.0})


def _legend_columns(labels: list[str]) -> int:
    """Up to three columns for short labels, one for long ones (they would overflow)."""
    return min(len(labels), 3) if max(map(len, labels)) <= 20 else 1


def overlay_plot(traces: list[Trace], labels: list[str], key: str) -> Figure:
    """One signal of several runs overlaid: x, u0, u, s, h, q (a panel per component) or J."""
    if key == "J":
        fig, ax = _subplots(figsize=(8, 3.6))
        positive = True
        for tr, label in zip(traces, labels, strict=True):
            J = tr.mpc["J"]
            positive &= bool(np.all(J > 0))
            ax.step(tr.mpc["t"], J, where="post", lw=1.1, label=label)
        if positive:
            _log_y(ax)
        ax.set_ylabel("J")
        ax.set_xlabel("t [s]")
        ax.set_title("cost J(t_k) of the applied plan")
        ax.legend(fontsize="small", ncol=_legend_columns(labels))
        fig.tight_layout()
        return fig
    k = max(tr[key].shape[1] for tr in traces if key in tr.data)
    fig, axes = _subplots(k, 1, figsize=(8, 1.5 * k + 1.0), sharex=True, squeeze=False)
    axes = axes[:, 0]
    _overlay_axes(axes, traces, labels, key)
    if key == "h":
        for tr in traces[:1]:
            ref = tr.plant_attrs.get("h_ref")
            if ref is not None:
                for i, ax in enumerate(axes):
                    ax.axhline(float(np.asarray(ref)[i]), color="0.5", ls=":", lw=0.9)
    axes[0].legend(fontsize="small", ncol=_legend_columns(labels))
    axes[0].set_title(_SIGNAL_LABELS[key][2])
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def compare_plot(traces: list[Trace], labels: list[str]) -> Figure:
    """Overlay the states and inputs u0 of several runs."""
    n = traces[0]["x"].shape[1]
    m = traces[0]["u0"].shape[1]
    fig, axes = _subplots(n + m, 1, figsize=(8, 1.5 * (n + m) + 0.8), sharex=True)
    _overlay_axes(axes[:n], traces, labels, "x")
    _overlay_axes(axes[n:], traces, labels, "u0")
    axes[0].legend(fontsize="small", ncol=min(len(labels), 4))
    axes[0].set_title("comparison of runs")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def save(fig: Figure, path: Path, formats=("png",)) -> list[Path]:
    out = []
    for fmt in formats:
        p = Path(path)
        p = p.with_name(f"{p.name}.{fmt}")
        _savefig(fig, p, fmt)
        out.append(p)
    _release(fig)
    return out
