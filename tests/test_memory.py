"""Traces stream to HDF5: ten times the duration does not grow the peak memory (< 20 %)."""

from __future__ import annotations

import subprocess
import sys

import h5py
from conftest import PAPER_CONFIG

PROBE = """
import resource, sys
from mmctl.cli import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    assert e.code in (0, None), e.code
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def peak_kib(tmp_path, duration):
    out = tmp_path / f"run{duration:g}"
    res = subprocess.run(
        [sys.executable, "-c", PROBE, "run", str(PAPER_CONFIG), "--out", str(out), "--no-plots",
         "--set", f"simulation.duration={duration}", "--set", "simulation.record_every=1"],
        capture_output=True, text=True, check=True)
    with h5py.File(out / "traces.h5") as f:
        rows = f["t"].shape[0]
    return int(res.stdout.strip().splitlines()[-1]), rows


def test_ten_times_the_duration_keeps_peak_memory(tmp_path):
    short, rows_short = peak_kib(tmp_path, 60.0)
    long, rows_long = peak_kib(tmp_path, 600.0)
    assert rows_long == 10 * rows_short == 600_000  # every fine step recorded
    # 600k rows x 20 doubles would be ~100 MB if they were held in memory
    assert long < 1.2 * short, (short, long)
