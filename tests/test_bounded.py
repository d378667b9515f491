"""Bounded resources: figures from chunks through a per-pixel min/max envelope, the trace size
estimated and refused before a run, caps on mpc.Np and n N Np (issue 12, item 7)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mmctl import plots
from mmctl.config import MAX_HORIZON, TRACE_KEYS, load
from mmctl.config import resolved as config_mod  # where Config checks the caps
from mmctl.errors import ConfigError, StorageError
from mmctl.runs.directory import check_trace_size
from mmctl.trace import read_trace

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "four_tank.yaml"
V1 = ROOT / "tests" / "data" / "trace_v1.h5"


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


def _long_trace(tmp_path) -> Path:
    from mmctl.runs.pipeline import run

    cfg = load(PAPER, ["simulation.duration=60", "simulation.record_every=1"])
    run(cfg, tmp_path / "r", plots=False)
    return tmp_path / "r" / "traces.h5"


@pytest.fixture(scope="module")
def long_trace(tmp_path_factory) -> Path:
    return _long_trace(tmp_path_factory.mktemp("bounded"))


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


def test_the_trace_estimate_is_within_a_factor_1_5_of_the_file(long_trace):
    cfg = load(PAPER, ["simulation.duration=60", "simulation.record_every=1"])
    ratio = cfg.trace_bytes() / os.path.getsize(long_trace)
    assert 1 / 1.5 <= ratio <= 1.5, ratio
    paper = load(PAPER)  # the default record_every, 1200 s: 2.15 MB estimated, 2.18 MB file
    assert 1.5e6 < paper.trace_bytes() < 3.2e6


def test_a_trace_beyond_the_cap_is_refused_naming_the_keys_unless_forced(tmp_path):
    cfg = load(PAPER, ["simulation.duration=200000", "simulation.record_every=1"])
    with pytest.raises(ConfigError) as e:
        check_trace_size(cfg, tmp_path / "r")
    assert TRACE_KEYS in str(e.value) and "--force" in str(e.value)
    assert check_trace_size(cfg, tmp_path / "r", force=True) == cfg.trace_bytes()
    r = subprocess.run([sys.executable, "-m", "mmctl", "run", str(PAPER), "--out", str(tmp_path / "c"),
                        "--set", "simulation.duration=200000", "--set", "simulation.record_every=1"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2 and "simulation.record_every" in r.stderr
    assert not (tmp_path / "c").exists()


def test_a_trace_beyond_the_free_disk_is_refused(tmp_path, monkeypatch):
    import shutil

    cfg = load(PAPER)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 10**5, 10**5))
    # it would fit the filesystem, not its free space: the disk is full, the system's state
    # (a StorageError, exit 3: issue 20 item 15); beyond the whole filesystem it is the config's
    with pytest.raises(StorageError, match="No space left for the run"):
        check_trace_size(cfg, tmp_path / "new" / "run")
    check_trace_size(cfg, tmp_path / "new" / "run", force=True)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**5, 0, 10**5))
    with pytest.raises(ConfigError, match="within the whole filesystem"):
        check_trace_size(cfg, tmp_path / "new" / "run")


def test_np_is_capped():
    assert MAX_HORIZON == 200
    with pytest.raises(ConfigError, match=r"mpc\.Np"):
        load(PAPER, [f"mpc.Np={MAX_HORIZON + 1}"])


def test_n_N_Np_is_capped(monkeypatch):
    monkeypatch.setattr(config_mod, "MAX_PREDICTION_ROWS", 95)  # the paper: 4 * 4 * 6 = 96
    with pytest.raises(ConfigError, match=r"mpc.Np.*n \* N \* mpc.Np <= 95"):
        load(PAPER)
    monkeypatch.setattr(config_mod, "MAX_PREDICTION_ROWS", 96)
    load(PAPER)
