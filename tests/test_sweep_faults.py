"""Sweeps under faults (issue 12): a killed worker, signals, damaged runs on --resume, corrupt
sweep files, a full disk, a failed Dask start, the run-count cap. Real processes and signals;
every wait is on a condition (a file, a process state), never a fixed sleep."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import yaml
from conftest import SLOW, TINY, mounted_tmpfs, summary_rows, wait_for

PY = [sys.executable, "-m", "mmctl"]



def summaries(out: Path) -> dict[str, str]:
    res = {}
    for p in out.glob("*/summary.json"):
        try:
            res[p.parent.name] = json.loads(p.read_text())["status"]
        except (OSError, ValueError, KeyError):
            pass
    return res


def slow_cmd(tmp_path: Path, values: str, duration: float = 20.0) -> tuple[list[str], Path]:
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "simulation": {**SLOW["simulation"], "duration": duration}}))
    out = tmp_path / "s"
    return [*PY, "sweep", str(cfg), "-p", f"mpc.Np={values}", "--out", str(out), "--no-plots",
            "--workers", "2"], out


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


# ---------------------------------------------------------------------------- item 3
def test_kill9_of_one_worker_fails_only_its_run(tmp_path):
    cmd, out = slow_cmd(tmp_path, "2,3,4,5,6")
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


# ---------------------------------------------------------------------------- item 6
@pytest.mark.parametrize(("sig", "code", "group"), [(signal.SIGTERM, 143, False),
                                                    (signal.SIGINT, 130, True)])
def test_signal_stops_the_sweep_between_chunks(tmp_path, sig, code, group):
    cmd, out = slow_cmd(tmp_path, "2,3,4,5,6,7", duration=600.0)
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


# ---------------------------------------------------------------------------- item 4 (and 12)
@pytest.fixture
def done_sweep(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    cmd = [*PY, "sweep", str(cfg), "-p", "mpc.Np=2,3,4,5,6,7", "--out", str(out), "--no-plots",
           "--workers", "2"]
    subprocess.run(cmd, check=True, capture_output=True)
    return cmd, out, cfg


def test_resume_verifies_every_run_it_would_skip(done_sweep):
    cmd, out, cfg = done_sweep
    before = {r["dir"]: r for r in summary_rows(out)}
    d = sorted(before)
    trace = out / d[0] / "traces.h5"  # truncated
    data = trace.read_bytes()
    trace.write_bytes(data[: len(data) // 2])
    (out / d[1] / "summary.json").write_text('{"status": "ok"}')  # hand-written
    (out / d[2] / "summary.json").write_text("[1, 2]")  # not a mapping
    with h5py.File(out / d[3] / "traces.h5", "a") as f:  # not complete
        f.attrs["complete"] = False
    # a run of another config in the folder (what --overwrite leaves)
    other = out.parent / "other"
    subprocess.run([*PY, "run", str(cfg), "--set", "mpc.Np=9", "--out", str(other), "--no-plots"],
                   check=True, capture_output=True)
    shutil.rmtree(out / d[4])
    shutil.copytree(other, out / d[4])
    intact = out / d[5] / "traces.h5"
    stamp = (intact.stat().st_ino, intact.stat().st_mtime_ns)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "5 run now, 1 already done; 5 damaged, rerun" in res.stdout
    assert res.stderr.count("was damaged") == 5 and "Traceback" not in res.stderr
    assert (intact.stat().st_ino, intact.stat().st_mtime_ns) == stamp
    after = {r["dir"]: r for r in summary_rows(out)}
    assert {k: v["ise"] for k, v in after.items()} == {k: v["ise"] for k, v in before.items()}
    for name in d:
        cfg_np = yaml.safe_load((out / name / "config.yaml").read_text())["mpc"]["Np"]
        assert str(cfg_np) == after[name]["mpc.Np"]
    # a config.yaml that no longer matches its trace
    p = out / d[5] / "config.yaml"
    p.write_text(p.read_text().replace("duration: 2.0", "duration: 3.0"))
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "1 damaged, rerun" in res.stdout, res.stdout + res.stderr


@pytest.mark.parametrize("content", [b"- 1\n", b"\xff\xfe not utf-8", b"a: [", b"fingerprint: 3\n"])
def test_corrupt_sweep_yaml_on_resume_is_one_line(done_sweep, content):
    cmd, out, _ = done_sweep
    (out / "sweep.yaml").write_bytes(content)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "sweep.yaml" in res.stderr


@pytest.mark.parametrize("content", [b"run_id,name,status\nabc,x\n", b"run_id,name,status\n\xff,x,ok\n",
                                     b"", b"- 1\n"])
def test_corrupt_summary_csv(done_sweep, content):
    cmd, out, _ = done_sweep
    (out / "summary.csv").write_bytes(content)
    res = subprocess.run([*PY, "summarize", str(out)], capture_output=True, text=True, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "summary.csv" in res.stderr
    # --resume rebuilds it from the run folders
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "0 run now, 6 already done" in res.stdout, res.stdout + res.stderr
    assert len(summary_rows(out)) == 6 and all(r["status"] == "ok" for r in summary_rows(out))


# ---------------------------------------------------------------------------- item 13
@pytest.fixture
def small_disk(tmp_path):
    with mounted_tmpfs(tmp_path / "disk", "3m") as mnt:
        yield mnt


def test_full_disk_during_a_sweep_is_one_line_per_failed_run(tmp_path, small_disk):
    cfg = tmp_path / "big.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "simulation": {**SLOW["simulation"], "record_every": 1}}))
    out = small_disk / "s"
    cmd = [*PY, "sweep", str(cfg), "-p", "mpc.Np=2,3,4,5", "--out", str(out), "--no-plots",
           "--workers", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    # a storage error is the system's fault: exit 3, as for run (issue 20 item 15; was 1)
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


# ---------------------------------------------------------------------------- item 17
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_failed_dask_start_leaves_nothing_then_the_retry_runs(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    args = ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots",
            "--executor", "dask", "--workers", "2"]
    env = {**os.environ, "MMCTL_DASK_TIMEOUT": "2"}
    res = subprocess.run([*PY, *args, "--scheduler", f"tcp://127.0.0.1:{_free_port()}"],
                         capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 2 and "Dask scheduler" in res.stderr, res.stdout + res.stderr
    assert not out.exists()
    no_dask = ("import sys; sys.modules['dask'] = None; sys.modules['dask.distributed'] = None; "
               "from mmctl.cli import main; sys.argv = ['mmctl', *sys.argv[1:]]; main()")
    out.mkdir()  # an empty folder given by the user stays as it was
    res = subprocess.run([sys.executable, "-c", no_dask, *args], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 2 and "mmctl[dask]" in res.stderr, res.stdout + res.stderr
    assert out.is_dir() and not any(out.iterdir())
    res = subprocess.run([*PY, *args], capture_output=True, text=True, check=False)  # a real LocalCluster
    assert res.returncode == 0, res.stdout + res.stderr
    assert [r["status"] for r in summary_rows(out)] == ["ok", "ok"]


# ---------------------------------------------------------------------------- item 7 (run count)
def test_run_count_cap_is_checked_before_the_grid_is_built(tmp_path):
    t0 = time.monotonic()
    res = subprocess.run([*PY, "sweep", "configs/four_tank.yaml", "-p", "seed=range(100000)", "-p",
                          "mpc.Np=range(1,1000)", "--dry-run"], capture_output=True, text=True,
                         check=False, timeout=60, cwd=Path(__file__).parents[1])
    assert res.returncode == 2 and "at most 100000 runs" in res.stderr and "99900000" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    for text in ("range(10000000000000)", "range(0, 1, 1e-300)", "linspace(0, 1, 10000000000)",
                 "range(" + "9" * 5000 + ")"):
        res = subprocess.run([*PY, "sweep", "configs/four_tank.yaml", "-p", f"seed={text}", "--dry-run"],
                             capture_output=True, text=True, check=False, timeout=60,
                             cwd=Path(__file__).parents[1])
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert time.monotonic() - t0 < 30


def test_atomic_write_that_fails_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    """sweep.yaml, summary.csv and compare.md are written to NAME.tmp and renamed: a rename that
    fails (here onto a folder) raises and leaves neither a temporary file nor a changed target."""
    from mmctl._io import write_text
    from mmctl.study.table import write_csv

    target = tmp_path / "summary.csv"
    target.mkdir()
    with pytest.raises(OSError):
        write_text(target, "a,b\n")
    with pytest.raises(OSError):
        write_csv(target, [{"a": 1, "b": 2}])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv"] and target.is_dir()
    good = tmp_path / "t.csv"
    write_csv(good, [{"a": 1.5, "b": float("nan")}, {"a": None, "b": "x,y"}])
    assert good.read_bytes() == b'a,b\r\n1.5,\r\n,"x,y"\r\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv", "t.csv"]
