"""The trace size is estimated before a run (within a factor 1.5 of the file) and a trace beyond
the cap or the free disk is refused, naming the keys, unless forced."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import PAPER_CONFIG, ROOT

from mmctl.config import TRACE_KEYS, load
from mmctl.errors import ConfigError, StorageError
from mmctl.runs.directory import check_trace_size

PAPER = PAPER_CONFIG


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
    # (a StorageError, exit 3); beyond the whole filesystem it is the config's
    with pytest.raises(StorageError, match="No space left for the run"):
        check_trace_size(cfg, tmp_path / "new" / "run")
    check_trace_size(cfg, tmp_path / "new" / "run", force=True)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**5, 0, 10**5))
    with pytest.raises(ConfigError, match="within the whole filesystem"):
        check_trace_size(cfg, tmp_path / "new" / "run")
