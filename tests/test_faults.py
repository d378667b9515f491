"""Faults of issue 12 (round two) owned by the run layer: --overwrite swaps only at the commit,
a full disk (a real tmpfs), signals while the figures are drawn, the commit point, huge
integers and seeds, special files, exit codes and error categories, SIGPIPE."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import yaml
from conftest import PAPER_CONFIG, mounted_tmpfs, short_paper, wait_for
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.runs.directory import run_is_complete

runner = CliRunner()
BIG = "1" * 5000  # beyond Python's 4300-digit int-string limit
SHORT = ["--set", "simulation.duration=60"]
MMCTL = [sys.executable, "-m", "mmctl"]


@pytest.fixture
def small_paper(tmp_path, paper_raw):
    p = tmp_path / "small.yaml"
    p.write_text(yaml.safe_dump(short_paper(paper_raw, 45.0, 0.005)))
    return p



@pytest.fixture
def tmpfs(tmp_path):
    """A real 2 MB tmpfs (skipped with the reason where mounting is refused)."""
    with mounted_tmpfs(tmp_path / "tmpfs", "2m") as d:
        yield d


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


# ---------------------------------------------------------------------- 2: a full disk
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


# ---------------------------------------------------------------------- 1: --overwrite
def test_overwrite_keeps_the_previous_run_when_the_new_one_fails_after_its_design(tmpfs):
    good = tmpfs / "good"
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--no-plots", "--out",
                          str(good)], capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 0, res.stderr
    before = {p.name: p.read_bytes() for p in good.iterdir()}
    # the new run is designed, then the disk fills while its trace is written
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--set",
                          "simulation.record_every=1", "--out", str(good), "--overwrite",
                          "--force"],
                         capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 3, res.stderr
    assert "the previous run in" in one_line(res.stderr)
    assert {p.name: p.read_bytes() for p in good.iterdir()} == before
    assert sorted(p.name for p in tmpfs.iterdir()) == ["good"]  # no staging folder left
    assert run_is_complete(good)
    # the reproduction of the issue: a seed numpy refuses is now a config error, nothing lost
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--out", str(good),
                          "--overwrite", "--set", "seed=18446744073709551616"],
                         capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 2 and "seed" in one_line(res.stderr)
    assert {p.name: p.read_bytes() for p in good.iterdir()} == before


def test_overwrite_replaces_the_run_once_the_new_one_ended(tmp_path, small_paper):
    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    ino = (out / "traces.h5").stat().st_ino
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots",
                              "--overwrite", "--set", "seed=7"])
    assert res.exit_code == 0, res.output
    assert (out / "traces.h5").stat().st_ino != ino and run_is_complete(out)
    assert "seed: 7" in (out / "config.yaml").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r", small_paper.name]


def test_overwrite_removes_the_staging_folders_a_killed_overwrite_left(tmp_path, small_paper):
    """kill -9 during --overwrite leaves .r.mmctl-new-PID beside r; the next --overwrite of r
    removes it, but never the staging folder of a run still writing (it holds its flock)."""
    import fcntl

    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    stale = [tmp_path / ".r.mmctl-new-999999", tmp_path / ".r.mmctl-old-999998"]
    for d in stale:
        d.mkdir()
        (d / "traces.h5.partial").write_bytes(b"half a run")
    live = tmp_path / ".r.mmctl-new-999997"
    live.mkdir()
    other = tmp_path / ".rr.mmctl-new-999996"  # another run's name: not touched
    other.mkdir()
    fd = os.open(live, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots",
                                  "--overwrite"])
    finally:
        os.close(fd)
    assert res.exit_code == 0, res.output
    assert not any(d.exists() for d in stale)
    assert live.is_dir() and other.is_dir() and run_is_complete(out)


def test_overwrite_of_a_symlink_is_a_clean_refusal(tmp_path, small_paper):
    real = tmp_path / "real"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(real), "--no-plots"]).exit_code == 0
    link = tmp_path / "link"
    link.symlink_to(real)
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(link), "--no-plots",
                              "--overwrite"])
    assert res.exit_code == 2, res.output
    assert "symbolic link" in one_line(res.output) and run_is_complete(real)


# ---------------------------------------------------------------------- 14: exit codes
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


def test_huge_Ts_is_a_config_error_naming_mpc_Ts():
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG), "--set", "mpc.Ts=1e300"])
    assert res.exit_code == 2
    assert "mmctl: config error: mpc.Ts:" in res.output and "internal error" not in res.output


def test_the_yaml_merge_key_is_refused_by_name(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PAPER_CONFIG.read_text() + "\nextra: &a {x: 1}\nmore:\n  <<: *a\n")
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2 and "merge key <<" in one_line(res.output)


# ---------------------------------------------------------------------- 10, 11: numbers
@pytest.mark.parametrize("where", ["set", "file", "p", "range", "sweep_file", "index"])
def test_integers_beyond_the_int_limit_are_config_errors(tmp_path, where):
    cfg = str(PAPER_CONFIG)
    if where == "set":
        args = ["validate", cfg, "--set", f"seed={BIG}"]
    elif where == "file":
        p = tmp_path / "c.yaml"
        raw = yaml.safe_load(PAPER_CONFIG.read_text())
        raw.pop("seed", None)
        p.write_text(yaml.safe_dump(raw) + f"seed: {BIG}\n")
        args = ["validate", str(p)]
    elif where == "p":
        args = ["sweep", cfg, "-p", f"seed=1,{BIG}", "--dry-run"]
    elif where == "range":
        args = ["sweep", cfg, "-p", f"seed=range({BIG})", "--dry-run"]
    elif where == "sweep_file":
        p = tmp_path / "s.yaml"
        p.write_text(f"grid:\n  seed: [1, {BIG}]\n")
        args = ["sweep", cfg, "--sweep-file", str(p), "--dry-run"]
    else:
        args = ["validate", cfg, "--set", f"mpc.x_bounds.{BIG}.upper=1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert one_line(res.output).startswith("mmctl: config error:")


@pytest.mark.parametrize("seed", ["18446744073709551616", "-9223372036854775809", "-1"])
def test_seeds_numpy_refuses_are_found_by_validate(seed):
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG), "--set", f"seed={seed}"])
    assert res.exit_code == 2
    assert "mmctl: config error: seed:" in res.output


def test_the_largest_seed_runs(tmp_path, small_paper):
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(tmp_path / "r"), "--no-plots",
                              "--set", f"seed={2**64 - 1}"])
    assert res.exit_code == 0, res.output


# ---------------------------------------------------------------------- 8: special files
@pytest.mark.parametrize("kind", ["dev_zero", "fifo", "directory", "too_large"])
@pytest.mark.parametrize("command", ["validate", "sweep_file"])
def test_special_or_huge_files_are_refused_before_reading(tmp_path, kind, command):
    if kind == "dev_zero":
        p = Path("/dev/zero")
    elif kind == "fifo":
        p = tmp_path / "fifo"
        os.mkfifo(p)
    elif kind == "directory":
        p = tmp_path
    else:
        p = tmp_path / "big.yaml"
        with p.open("wb") as fh:
            fh.truncate(10 * 1024 * 1024 + 1)
    args = (["validate", str(p)] if command == "validate" else
            ["sweep", str(PAPER_CONFIG), "--sweep-file", str(p), "--dry-run"])
    # a subprocess with a timeout: a FIFO that were opened would hang forever
    res = subprocess.run([*MMCTL, *args], capture_output=True, text=True, check=False, timeout=60)
    assert res.returncode == 2, res.stderr
    line = one_line(res.stderr)
    assert line.startswith("mmctl: config error:") and "regular YAML file of at most 10 MB" in line


# ---------------------------------------------------------------------- 16: SIGPIPE
@pytest.mark.parametrize("args", [["info", str(PAPER_CONFIG)],
                                  ["sweep", str(PAPER_CONFIG), "-p", "mpc.Np=2,3,4", "--dry-run"]])
def test_a_closed_pipe_ends_quietly_with_exit_0(args):
    proc = subprocess.Popen([*MMCTL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line (as `| head -0`)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert err == ""


# ---------------------------------------------------------------------- 5, 15: signals
def _slow_figures_run(tmp_path) -> tuple[list[str], Path, Path]:
    """A run whose figures block until a marker file appears, announcing when they start."""
    started, out = tmp_path / "figures-started", tmp_path / "r"
    script = tmp_path / "run.py"
    script.write_text(f"""
import sys, time
from pathlib import Path
import mmctl.plots as plots
def save_figures(*a, **k):
    Path({str(started)!r}).write_text("x")
    while True:
        time.sleep(0.01)
plots.save_figures = save_figures
sys.argv = ["mmctl", *sys.argv[1:]]
from mmctl.cli import main
main()
""")
    cmd = [sys.executable, str(script), "run", str(PAPER_CONFIG), *SHORT, "--out", str(out)]
    return cmd, out, started


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_while_the_figures_are_drawn_keeps_the_complete_run(tmp_path, sig, code):
    cmd, out, started = _slow_figures_run(tmp_path)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(started.exists, what="the figures to start")
        s = json.loads((out / "summary.json").read_text())  # written BEFORE the figures
        assert s["status"] == "ok" and "plot_error" in s
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    assert proc.returncode == code, err
    line = one_line(err)
    assert f"stopped by {sig.name}" in line and "the run is complete" in line
    assert "partial" not in line
    assert run_is_complete(out)
    s = json.loads((out / "summary.json").read_text())  # and updated after them
    assert s["status"] == "ok" and s["plot_error"] == f"interrupted by {sig.name} while drawing the figures"
    assert "no_figures" in [w["code"] for w in s["warnings"]]
    with h5py.File(out / "traces.h5", "r") as f:
        assert f.attrs["complete"] and f.attrs["status"] == "complete"


def test_sigkill_while_the_figures_are_drawn_leaves_a_complete_run_with_a_summary(tmp_path):
    cmd, out, started = _slow_figures_run(tmp_path)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(started.exists, what="the figures to start")
        proc.kill()
        proc.wait(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["plot_error"].startswith("figures not drawn")
    assert run_is_complete(out)


def test_sigint_during_the_simulation_marks_the_trace_with_the_signal(tmp_path):
    slow = yaml.safe_load(PAPER_CONFIG.read_text())
    slow["simulation"]["record_every"] = 1
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump(slow))
    out = tmp_path / "r"
    proc = subprocess.Popen([*MMCTL, "run", str(cfg), "--out", str(out), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def has_rows():
            try:
                with h5py.File(out / "traces.h5.partial", "r", locking=False) as f:
                    return f["t"].shape[0] > 0
            except (OSError, KeyError):
                return False
        wait_for(has_rows, what="the first rows of the trace")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    assert proc.returncode == 130, err
    assert "partial trace is kept" in one_line(err)
    with h5py.File(out / "traces.h5.partial", "r") as f:
        assert f.attrs["status"] == "interrupted: SIGINT" and not f.attrs["complete"]


# ---------------------------------------------------------------------- 9: the commit point
def test_the_commit_point_is_the_rename_of_the_trace(tmp_path, small_paper):
    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    assert run_is_complete(out)
    (out / "traces.h5").rename(out / "traces.h5.partial")  # killed just before the rename
    assert not run_is_complete(out)
    (out / "traces.h5.partial").rename(out / "traces.h5")
    (out / "summary.json").write_text("[1, 2]")
    assert not run_is_complete(out)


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
