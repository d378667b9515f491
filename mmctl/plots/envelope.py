"""Signals of a trace of any length drawn in bounded memory: a short trace as its samples, a
long one as a per-pixel min/max envelope built block by block."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from mmctl.plots._common import COLUMNS, RAW_ROWS

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

    from mmctl.trace import Trace

# a drawable series: (t, y 2-D, None) of the samples, or (x, y, (lo, hi)) of an envelope
Series = tuple[np.ndarray, np.ndarray, "tuple[np.ndarray, np.ndarray] | None"]


class Envelope:
    """Per-pixel min/max envelope of sampled signals, built block by block in O(columns).

    The time span [t0, t1] is cut into ``columns`` equal columns; for each column and each
    component it keeps the min, the max, the first and the last value and the times of the
    first and last sample. :meth:`points` draws a line through (first time, min or max) and
    (last time, max or min) of every column (min first when the signal rises across the
    column): at the figure's resolution this is the signal itself, a chattering one
    included, with at most 2 points per column.

    Parameters
    ----------
    t0, t1 : float
        The time span the columns cut.
    width : int
        Components of the signal.
    columns : int
        Columns of the span (default: one per pixel of a saved figure's width).
    """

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


def trace_series(trace: Trace, signals: dict[str, Callable[[dict], np.ndarray]],
                 keys: tuple[str, ...]) -> tuple[bool, dict[str, Series]]:
    """The series of signals computed from a trace's fine-step records.

    Parameters
    ----------
    trace : Trace
        The trace (lazy or in memory).
    signals : dict
        name -> a function of a block of the fine-step ``keys`` (a dict, from
        :meth:`Trace.chunks`) giving that signal's values.
    keys : tuple of str
        The trace's datasets the functions read (``t`` is read too).

    Returns
    -------
    raw : bool
        True when the trace is short (at most ``RAW_ROWS`` rows) and the series are its
        samples; False for the envelopes of a long one, read block by block.
    series : dict
        name -> its :data:`Series`.
    """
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


def rows_series(t: np.ndarray, y: np.ndarray) -> Series:
    """An in-memory series (mpc rows): (t, y, None) when short, else its envelope."""
    y = np.asarray(y, dtype=float).reshape(len(t), -1)
    if len(t) <= RAW_ROWS:
        return t, y, None
    env = Envelope(t[0], t[-1], y.shape[1])
    env.add(t, y)
    return env.points()


def plot_series(ax: Axes, series: Series, i: int, *args, step: bool = False, **kw):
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
