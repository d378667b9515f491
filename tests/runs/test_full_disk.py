"""A full disk (a real tmpfs): a run ends with exit 3, one line and a marked partial trace (no
h5py noise); a sweep writes one line per failed run."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import pytest
import yaml
from conftest import (
    MMCTL,
    PAPER_CONFIG,
    SLOW,
    mounted_tmpfs,
    one_line,
    summary_rows,
)

SHORT = ["--set", "simulation.duration=60"]


@pytest.fixture
def small_disk(tmp_path):
    with mounted_tmpfs(tmp_path / "disk", "3m") as mnt:
        yield mnt


def test_full_disk_during_a_run_is_exit_3_one_line_and_a_marked_partial(tmpfs):
    out = tmpfs / "r"
    cmd = [*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--set", "simulation.record_every=1",
           "--out", str(out)]
    # the estimated trace does not fit: refused before anything is built (exit 2, the keys)
    res = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 2 and "simulation.duration" in res.stderr, res.stderr
    assert not out.exists()
    # forced, the disk fills while the trace is written: exit 3, one line, a marked partial
    res = subprocess.run([*cmd, "--force"], capture_output=True, text=True, check=False,
                         timeout=300)
    assert res.returncode == 3, res.stderr
    line = one_line(res.stderr)
    assert line.startswith("mmctl: system error:") and "No space left on device" in line
    assert not (out / "traces.h5").exists()
    with h5py.File(out / "traces.h5.partial", "r") as f:
        assert not f.attrs["complete"]
        assert f.attrs["status"].startswith("failed: ") and "ENOSPC" in f.attrs["status"]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "No space left" in s["error"]
    assert not list(out.glob("*.tmp*"))


def test_h5py_errors_while_collecting_a_full_disk_file_are_not_printed(tmp_path):
    """The disk can fill between the writer's free-space check and an HDF5 write; h5py then
    raises again while its objects are collected ("Exception ignored ..."): mmctl's
    unraisable hook drops those (the failure is already one line), and nothing else."""
    script = tmp_path / "u.py"
    script.write_text("""
import sys
from mmctl.errors import quiet_h5py_unraisable
class FileID:
    def __del__(self):
        raise OSError(28, "No space left on device")
FileID.__del__.__module__ = "h5py._objects"
class Other:
    def __del__(self):
        raise ValueError("not h5py")
quiet_h5py_unraisable()
FileID()
Other()
""")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    assert "No space left" not in res.stderr
    assert "not h5py" in res.stderr  # other unraisable errors are still shown


def test_full_disk_during_a_sweep_is_one_line_per_failed_run(tmp_path, small_disk):
    cfg = tmp_path / "big.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "simulation": {**SLOW["simulation"], "record_every": 1}}))
    out = small_disk / "s"
    cmd = [*MMCTL, "sweep", str(cfg), "-p", "mpc.Np=2,3,4,5", "--out", str(out), "--no-plots",
           "--workers", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    # a storage error is the system's fault: exit 3, as for run (was 1)
    assert res.returncode == 3, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and "Exception ignored" not in res.stderr
    failed = [r for r in summary_rows(out) if r["status"].startswith("failed")]
    # a run fails on the full disk while writing, or is refused before it starts because its
    # estimated trace no longer fits the free disk (which of the two depends on the order in
    # which the workers fill it): both are one-line failures of that run only
    assert failed and all("No space left" in r["status"] or "flush" in r["status"]
                          or "free disk" in r["status"] for r in failed)
    assert len([ln for ln in res.stderr.splitlines() if "failed" in ln]) == len(failed)
    subprocess.run(["mount", "-o", "remount,size=60m", str(small_disk)], check=True)
    res = subprocess.run([*cmd, "--resume", "--retry-failed"], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert all(r["status"] == "ok" for r in summary_rows(out)) and len(summary_rows(out)) == 4
