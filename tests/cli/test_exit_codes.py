"""Exit codes and error categories: a permission failure is a system error, a corrupt trace a
trace error, a closed pipe ends quietly with exit 0."""

from __future__ import annotations

import os
import subprocess

import pytest
from conftest import MMCTL, PAPER_CONFIG, one_line
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


def test_a_permission_failure_at_mkdir_is_a_system_error(tmp_path, small_paper):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.geteuid() == 0:  # root ignores modes: a read-only bind mount instead
            res = subprocess.run(["mount", "--bind", "-o", "ro", str(locked), str(locked)],
                                 capture_output=True, check=False)
            if res.returncode != 0:
                pytest.skip("root and no read-only bind mount: no permission failure to provoke")
        try:
            res = runner.invoke(app, ["run", str(small_paper), "--out", str(locked / "r"),
                                      "--no-plots"])
        finally:
            if os.geteuid() == 0:
                subprocess.run(["umount", str(locked)], check=False)
    finally:
        locked.chmod(0o700)
    assert res.exit_code == 3, res.output
    line = one_line(res.output)
    assert line.startswith("mmctl: system error: cannot create the run directory")


@pytest.mark.parametrize("content", [b"not hdf5", b"\x89HDF\r\n\x1a\n" + b"\0" * 100, None])
def test_a_corrupt_or_unreadable_trace_is_a_trace_error(tmp_path, content):
    p = tmp_path / "traces.h5"
    if content is None:  # a directory where the file should be
        p.mkdir()
        (p / "traces.h5").mkdir()
    else:
        p.write_bytes(content)
    res = runner.invoke(app, ["plot", str(p)])
    assert res.exit_code == 2
    assert one_line(res.output).startswith("mmctl: trace error: ")


@pytest.mark.parametrize("args", [["info", str(PAPER_CONFIG)],
                                  ["sweep", str(PAPER_CONFIG), "-p", "mpc.Np=2,3,4", "--dry-run"]])
def test_a_closed_pipe_ends_quietly_with_exit_0(args):
    proc = subprocess.Popen([*MMCTL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line (as `| head -0`)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert err == ""
