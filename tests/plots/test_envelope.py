"""Figures of long traces: a per-pixel min/max envelope built from chunks, read in blocks only;
a format-1 trace still plots."""

from __future__ import annotations

import numpy as np
from conftest import DATA

from mmctl import plots
from mmctl.trace import read_trace

V1 = DATA / "trace_v1.h5"


def test_envelope_is_the_per_column_min_and_max_whatever_the_blocks():
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 100_001)
    y = np.column_stack([np.sin(t) + 0.3 * np.sign(np.sin(400 * t)), rng.normal(size=t.size)])
    one = plots.Envelope(t[0], t[-1], 2, columns=500)
    one.add(t, y)
    blocks = plots.Envelope(t[0], t[-1], 2, columns=500)
    for i in range(0, t.size, 7919):  # blocks that cut columns
        blocks.add(t[i:i + 7919], y[i:i + 7919])
    col = np.clip((t / 10.0 * 500).astype(int), 0, 499)
    for env in (one, blocks):
        assert env.count.sum() == t.size
        for c in (0, 17, 250, 499):
            assert np.allclose(env.lo[c], y[col == c].min(axis=0))
            assert np.allclose(env.hi[c], y[col == c].max(axis=0))
    x1, y1, (lo1, hi1) = one.points()
    x2, y2, _ = blocks.points()
    assert x1.size == 2 * 500 and np.array_equal(x1, x2) and np.array_equal(y1, y2)
    assert np.all(np.diff(x1) >= 0) and np.all(lo1 <= y1) and np.all(y1 <= hi1)


def test_chunks_from_the_file_and_from_memory_agree(long_trace):
    lazy, eager = read_trace(long_trace, lazy=True), read_trace(long_trace)
    assert lazy.rows == eager.rows == 60_000 > plots.RAW_ROWS
    assert lazy.shape("x") == eager["x"].shape and lazy.time_span() == eager.time_span()
    got = list(lazy.chunks("t", "x", "alpha", rows=7000))
    assert len(got) == 9 and all(len(b["t"]) <= 7000 for b in got)
    for k in ("t", "x", "alpha"):
        assert np.array_equal(np.concatenate([b[k] for b in got]), eager[k])
        assert np.array_equal(np.concatenate([b[k] for b in eager.chunks(k, rows=7000)]), eager[k])
    assert not lazy.data.cache  # nothing read whole
    assert np.array_equal(lazy["x"], eager["x"])  # a signal still reads on access


def test_figures_of_a_long_trace_read_it_in_blocks_only(long_trace, tmp_path):
    tr = read_trace(long_trace, lazy=True)
    written = plots.save_figures(tr, tmp_path)
    assert [p.name for p in written] == ["fig1.png", "fig2.png", "fig3.png", "fig4.png"]
    assert not tr.data.cache  # no whole signal was loaded
    # the in-memory trace draws the same figures with the same functions
    fig = plots.fig1(read_trace(long_trace))
    lines = [ln for ln in fig.axes[0].lines]
    assert len(lines[0].get_xdata()) <= 2 * plots.COLUMNS  # the envelope, not 60000 points
    assert [ln.get_linestyle() for ln in lines[1:3]] == ["--", "--"]
    assert all(ln.get_color() == "r" for ln in lines[1:3])


def test_a_format_1_trace_still_plots(tmp_path):
    written = plots.save_figures(read_trace(V1, lazy=True), tmp_path)
    assert len(written) == 4 and all(p.stat().st_size > 0 for p in written)
