"""Traces stream to HDF5: ten times the duration does not grow the peak memory (< 20 %)."""


from __future__ import annotations

import os
import subprocess
import sys

import h5py
from conftest import PAPER_CONFIG


def peak_kib(tmp_path, duration):
    """Peak RSS (KiB) of one real ``mmctl run`` (wait4's account of the child) and its rows."""
    out = tmp_path / f"run{duration:g}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmctl", "run", str(PAPER_CONFIG), "--out", str(out), "--no-plots",
         "--set", f"simulation.duration={duration}", "--set", "simulation.record_every=1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    with h5py.File(out / "traces.h5") as f:
        rows = f["t"].shape[0]
    return usage.ru_maxrss, rows


def test_ten_times_the_duration_keeps_peak_memory(tmp_path):
    short, rows_short = peak_kib(tmp_path, 60.0)
    long, rows_long = peak_kib(tmp_path, 600.0)
    assert rows_long == 10 * rows_short == 600_000  # every fine step recorded
    # 600k rows x 20 doubles would be ~100 MB if they were held in memory
    assert long < 1.2 * short, (short, long)
