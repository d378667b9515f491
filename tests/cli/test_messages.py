"""Issue 20 item 15: messages and categories. Each is one line with the right category and
exit code: the input's fault exit 2 naming what to change, the system's exit 3 (a storage
error), never a misleading key (``simulation.duration`` for ``--out /proc/x``) or number
(``exponent 64 exceeds 64``).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import PAPER_CONFIG, mounted_tmpfs

from mmctl.core.disturbance import MAX_DEPTH

MMCTL = [sys.executable, "-m", "mmctl"]
SHORT = ["--set", "simulation.duration=60"]


def cli(*args: str, cwd=None) -> tuple[int, str]:
    res = subprocess.run([*MMCTL, *args], capture_output=True, text=True, timeout=300,
                         check=False, cwd=cwd)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("warning")]
    assert "Traceback" not in res.stderr, res.stderr
    assert len(lines) == 1, res.stderr
    return res.returncode, lines[0]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_out_in_proc_is_a_storage_error_naming_out_not_the_duration(tmp_path):
    code, line = cli("run", str(PAPER_CONFIG), *SHORT, "--out", "/proc/mmctl-x", "--no-plots")
    assert code == 3 and line.startswith("mmctl: system error: --out:"), line
    assert "simulation.duration" not in line and "/proc" in line


def test_a_dangling_symlink_out_is_exit_2_naming_the_link(tmp_path):
    link = tmp_path / "dl"
    link.symlink_to(tmp_path / "nowhere" / "dir")
    code, line = cli("run", str(PAPER_CONFIG), *SHORT, "--out", str(link), "--no-plots")
    assert code == 2 and line.startswith("mmctl: run error: --out:"), line
    assert "symbolic link" in line and "File exists" not in line
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("command", [["run", "--no-plots"], ["sweep", "-p", "mpc.Np=2"]])
def test_a_300_character_out_name_is_exit_2_with_the_limit(tmp_path, command):
    out = tmp_path / ("a" * 300)
    code, line = cli(command[0], str(PAPER_CONFIG), *SHORT, *command[1:], "--out", str(out))
    assert code == 2 and line.startswith("mmctl: run error: --out:"), line
    assert "255" in line and "300" in line


def test_an_exponent_just_above_the_limit_shows_its_own_value():
    code, line = cli("validate", str(PAPER_CONFIG), "--set",
                     'disturbance.expr=["t**64.0000001","0"]')
    assert code == 2 and "exponent 64.0000001 is beyond the limit |exponent| <= 64" in line, line


def test_a_flat_sum_that_is_too_long_is_not_called_nested():
    flat = "+".join(["t"] * (MAX_DEPTH + 2))
    code, line = cli("validate", str(PAPER_CONFIG), "--set", f'disturbance.expr=["{flat}","0"]')
    assert code == 2 and "nested" not in line, line
    assert f"deeper than {MAX_DEPTH} levels" in line and "a + b + c" in line


def test_a_sweep_on_a_disk_that_fills_exits_3_with_a_storage_line(tmp_path):
    """2 MB: the first run (~1.2 MB of trace) fits, the next ones find the disk full: they
    fail as the system's fault (StorageError, not ConfigError simulation.duration) and the
    sweep exits 3."""
    with mounted_tmpfs(tmp_path / "tmpfs", "2m") as d:
        res = subprocess.run([*MMCTL, "sweep", str(PAPER_CONFIG), *SHORT, "-p", "mpc.Np=2,3,4",
                              "--no-plots", "--out", str(d / "s")], capture_output=True,
                             text=True, timeout=300, check=False)
        assert res.returncode == 3, res.stdout + res.stderr
        assert "Traceback" not in res.stderr
        last = res.stderr.strip().splitlines()[-1]
        assert last.startswith("mmctl: system error:") and "storage error" in last, last
        assert "ConfigError" not in res.stdout + res.stderr
        csv = (d / "s" / "summary.csv").read_text()
        assert "No space left" in csv and "simulation.duration" not in csv
