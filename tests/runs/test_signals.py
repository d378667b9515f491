"""Signals: SIGINT / SIGTERM stop a run cleanly with a marked partial trace (also while the
figures are drawn), SIGKILL leaves no file named traces.h5; a sweep stops between chunks on a
signal, a killed worker fails only its run, worker processes die with a killed sweep. Real
processes and signals; every wait is on a condition, never a fixed sleep."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import yaml
from conftest import (
    MMCTL,
    PAPER_CONFIG,
    TINY,
    one_line,
    slow_sweep,
    summary_rows,
    wait_for,
)

from mmctl.runs.directory import run_is_complete


def _start_run(tmp_path, duration=400.0):
    d = json.loads(json.dumps(TINY))
    d["simulation"].update(duration=duration, step=0.001, record_every=1)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mmctl", "run", str(cfg), "--out", str(out),
                             "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    partial = out / "traces.h5.partial"
    while time.time() < deadline and not (partial.exists() and partial.stat().st_size > 200_000):
        time.sleep(0.02)
    assert partial.exists(), proc.communicate()
    return proc, out


SHORT = ["--set", "simulation.duration=60"]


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


def summaries(out: Path) -> dict[str, str]:
    res = {}
    for p in out.glob("*/summary.json"):
        try:
            res[p.parent.name] = json.loads(p.read_text())["status"]
        except (OSError, ValueError, KeyError):
            pass
    return res


def busy_workers(pid: int) -> dict[int, str]:
    """Pool workers of sweep ``pid`` (its children, read from /proc) that hold a partial
    trace open: {pid: run folder}."""
    found = {}
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return found
    for c in map(int, children):
        try:
            for fd in Path(f"/proc/{c}/fd").iterdir():
                target = os.readlink(fd)
                if target.endswith("traces.h5.partial"):
                    found[c] = Path(target).parent.name
        except OSError:
            pass
    return found


def assert_csv_agrees_with_disk(out: Path) -> None:
    on_disk = summaries(out)
    for r in summary_rows(out):
        s = on_disk.get(r["dir"])
        if r["status"] == "ok":
            assert s == "ok" and (out / r["dir"] / "traces.h5").is_file(), r
        elif r["status"] == "not run":
            assert s in (None, "interrupted"), r
        elif r["status"].startswith("failed"):
            assert s == "failed", r


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_sigterm_stop_cleanly_with_a_marked_partial_trace(tmp_path, sig, code):
    proc, out = _start_run(tmp_path)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err and "partial trace" in err
    assert not (out / "traces.h5").exists()
    with h5py.File(out / "traces.h5.partial") as f:
        assert f.attrs["complete"] == False  # noqa: E712 - numpy bool
        assert str(f.attrs["status"]).startswith("interrupted")
        assert f["t"].shape[0] > 0
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"


def test_sigkill_leaves_no_file_named_traces_h5(tmp_path):
    proc, out = _start_run(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "traces.h5").exists()
    assert (out / "traces.h5.partial").exists()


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


def test_worker_processes_die_with_a_killed_sweep(tmp_path):
    cmd, out = slow_sweep(tmp_path, "2,3", duration=60.0)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("*/traces.h5.partial"))) < 2:
        time.sleep(0.05)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert children
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)
    alive = [c for c in children if os.path.exists(f"/proc/{c}") and
             "zombie" not in open(f"/proc/{c}/status").read().lower()]
    assert not alive
    assert not list(out.glob("*/traces.h5"))  # nothing incomplete carries the final name


def test_kill9_of_one_worker_fails_only_its_run(tmp_path):
    cmd, out = slow_sweep(tmp_path, "2,3,4,5,6")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: "ok" in summaries(out).values(), what="a completed run")
        victim, run = next(iter(wait_for(lambda: busy_workers(proc.pid), what="a busy worker").items()))
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=240)  # it always ends
    finally:
        proc.kill()
    assert proc.returncode == 1, stdout + stderr
    assert "Traceback" not in stderr
    by_dir = {r["dir"]: r["status"] for r in summary_rows(out)}
    assert by_dir[run] == "failed: worker died (killed by SIGKILL)"
    assert [d for d, s in by_dir.items() if s != "ok"] == [run]  # the others all ran, ok
    assert_csv_agrees_with_disk(out)


@pytest.mark.parametrize(("sig", "code", "group"), [(signal.SIGTERM, 143, False),
                                                    (signal.SIGINT, 130, True)])
def test_signal_stops_the_sweep_between_chunks(tmp_path, sig, code, group):
    cmd, out = slow_sweep(tmp_path, "2,3,4,5,6,7", duration=600.0)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        running = wait_for(lambda: len(busy_workers(proc.pid)) == 2 and busy_workers(proc.pid),
                           what="two running runs")
        t0 = time.monotonic()
        (os.killpg if group else os.kill)(proc.pid, sig)  # Ctrl-C signals the whole group
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert time.monotonic() - t0 < 30  # a long run stops between chunks, not at its end
    assert proc.returncode == code, stdout + stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr
    lines = [ln for ln in stderr.strip().splitlines() if not ln.startswith("[")]  # progress
    assert len(lines) == 1 and f"stopped by {sig.name}" in lines[0] and "--resume" in lines[0]
    started = {p.name for p in out.iterdir() if p.name[0].isdigit()}
    assert started == set(running.values())  # no run started after the signal
    assert [r["status"] for r in summary_rows(out)] == ["not run"] * 6
    for d in started:
        assert json.loads((out / d / "summary.json").read_text())["status"] == "interrupted"
        with h5py.File(out / d / "traces.h5.partial") as f:
            assert not f.attrs["complete"]
    assert_csv_agrees_with_disk(out)
