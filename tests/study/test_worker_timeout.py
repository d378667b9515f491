"""Issue 20, item 4: bounded waits. A sweep worker that is stopped (SIGSTOP) or hangs is found by
its heartbeat, killed after ``--worker-timeout`` seconds, and its run fails as "worker timed
out" in summary.csv and in its folder; the sweep goes on. ``mmctl run`` has no helper process
left to wait for (the figures are drawn in its own process): it starts no child but git, whose
calls are bounded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import PAPER_CONFIG, SLOW, TINY, summary_rows, wait_for
from typer.testing import CliRunner

from mmctl.cli import app

PY = [sys.executable, "-m", "mmctl"]
runner = CliRunner()


def _worker_pids(out: Path) -> list[int]:
    logs = out / ".logs"
    return [int(p.stem.split("-")[1]) for p in logs.glob("worker-*.log")] if logs.is_dir() else []


def test_a_stopped_worker_times_out_and_the_sweep_goes_on(tmp_path):
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump(SLOW))  # about 2 s a run: long enough to be stopped in it
    out = tmp_path / "s"
    proc = subprocess.Popen([*PY, "sweep", str(cfg), "-p", "mpc.Np=2,3", "--no-plots", "--out",
                             str(out), "--worker-timeout", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    stopped = None
    try:
        wait_for(lambda: _worker_pids(out) and list(out.glob("0000-*/traces.h5.partial")),
                 timeout=120, what="the first run writing its trace in a worker")
        stopped = _worker_pids(out)[0]
        os.kill(stopped, signal.SIGSTOP)
        t0 = time.monotonic()
        stdout, stderr = proc.communicate(timeout=120)
        waited = time.monotonic() - t0
    finally:
        proc.kill()
        if stopped is not None and _alive(stopped):  # never leave a stopped process behind
            os.kill(stopped, signal.SIGKILL)
    assert proc.returncode == 1, stdout + stderr
    rows = summary_rows(out)
    assert rows[0]["status"].startswith("failed: worker timed out: no heartbeat for"), rows[0]
    assert "it was stopped (SIGSTOP)" in rows[0]["status"] and "killed" in rows[0]["status"]
    assert rows[1]["status"] == "ok"  # the sweep went on, in a new worker
    on_disk = json.loads((out / rows[0]["dir"] / "summary.json").read_text())
    assert on_disk["status"] == "failed" and "worker timed out" in on_disk["error"]
    assert "[1/2] failed mpc.Np=2: failed: worker timed out" in stderr, stderr
    assert not _alive(stopped)  # killed, not left stopped
    assert waited < 60  # the timeout (2 s) plus the second run, not forever


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not yet reaped) is dead too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_resumed_timed_out_run_is_kept_as_failed_and_retried_on_request(tmp_path):
    """What the timeout wrote is an ordinary failed run: --resume keeps it, --retry-failed
    reruns it (a worker killed by the heartbeat check, simulated by its record)."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    args = ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--no-plots", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    d = out / summary_rows(out)[0]["dir"]
    for p in d.iterdir():
        p.unlink()
    (d / "summary.json").write_text(json.dumps({"status": "failed", "error": "worker timed out: "
                                                "no heartbeat for 120 s (...); killed"}))
    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 1 and summary_rows(out)[0]["status"].startswith("failed: worker timed")
    res = runner.invoke(app, [*args, "--resume", "--retry-failed"])
    assert res.exit_code == 0, res.output
    assert [r["status"] for r in summary_rows(out)] == ["ok", "ok"]


def test_the_worker_timeout_default_is_one_number():
    from mmctl.cli.study import WORKER_TIMEOUT as CLI_DEFAULT
    from mmctl.study.executors import WORKER_TIMEOUT

    assert CLI_DEFAULT == WORKER_TIMEOUT == 120.0


def test_worker_timeout_is_checked(tmp_path):
    res = runner.invoke(app, ["sweep", str(PAPER_CONFIG), "-p", "mpc.Np=2", "--out",
                              str(tmp_path / "s"), "--worker-timeout", "0"])
    assert res.exit_code == 2 and "--worker-timeout" in res.stderr and not (tmp_path / "s").exists()


@pytest.mark.slow
def test_run_cannot_hang_on_a_stopped_child(tmp_path):
    """The only child ``mmctl run`` starts is git (the provenance's commit), with a timeout: a
    git that stops itself (SIGSTOP) costs at most that timeout, and the figures are drawn in the
    run's own process (no helper to wait for)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    git = bin_dir / "git"
    git.write_text("#!/bin/sh\nkill -STOP $$\n")
    git.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k != "MMCTL_GIT_COMMIT"}
    env["PATH"] = f"{bin_dir}:{env['PATH']}"
    out = tmp_path / "r"
    proc = subprocess.Popen([*PY, "run", str(PAPER_CONFIG), "--set", "simulation.duration=60",
                             "--out", str(out)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, stdout + stderr
    assert {p.name for p in out.glob("fig*.png")} >= {"fig1.png", "fig2.png", "fig3.png", "fig4.png"}
    assert json.loads((out / "summary.json").read_text())["provenance"].get("git_commit") is None
